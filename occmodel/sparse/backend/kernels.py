"""The arithmetic of the backends: gather-GEMMs over neighbour tables, their weight-gradient
correlations, the one-GEMM child pick of kernel == stride maps, and the row-wise kernels that both
backends share (a (C,) row broadcast over (N, C) features; per-sample sums for pooling)."""

from __future__ import annotations

import torch
import torch.nn.functional as TF

from .buffers import gather, padded
from .plans import ByOffset, Plan


def as_dtype(x: torch.Tensor, dt: torch.dtype) -> torch.Tensor:
    return x if x.dtype == dt else x.to(dt)


def stacked(w: torch.Tensor, plan: Plan) -> torch.Tensor:
    """(Kd * Cin, Cout) weights of the GEMM's offsets."""
    if plan.dense_ks is not None:
        w = w.index_select(0, plan.dense_ks)
    return w.reshape(-1, w.shape[2])


def gather_gemm(x: torch.Tensor, plan: Plan, w: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """out[r] = sum_k x[table[r, k]] @ w[k]  ((rows, Cout); missing neighbours add nothing)."""
    cin, cout = x.shape[1], w.shape[2]
    reuse = plan.chunk_bytes > 0
    out = None if plan.identity is None else x.mm(w[plan.identity])
    if plan.kd:
        xp = padded(x, reuse)
        wd = stacked(w, plan)
        chunks = plan.chunks(cin * x.element_size())
        if len(chunks) == 1 and out is None:
            out = xp.index_select(0, plan.index).view(plan.rows, plan.kd * cin).mm(wd)
        else:
            if out is None:
                out = torch.empty((plan.rows, cout), dtype=x.dtype, device=x.device)
                for s, e, idx in chunks:
                    torch.mm(gather(xp, idx, e - s, True), wd, out=out[s:e])
            else:
                for s, e, idx in chunks:
                    out[s:e].addmm_(gather(xp, idx, e - s, True), wd)
    elif out is None:
        out = torch.zeros((plan.rows, cout), dtype=out_dtype, device=x.device)
    out = as_dtype(out, out_dtype)
    if plan.pairs:
        xp = xp if plan.kd else padded(x, reuse)
        for pr in plan.pairs:
            wk = w.index_select(0, pr.ks)
            for src, dst, length in pr.pieces:
                y = torch.bmm(gather(xp, src, len(pr.ks), reuse).view(-1, length, cin), wk).view(-1, cout)
                out.index_add_(0, dst, as_dtype(y, out_dtype))
    return out


def corr(plan: Plan, u: torch.Tensor, v: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """(K, Cu, Cv) with [k] = sum_r u[table[r, k]]^T v[r]: the weight gradient of a gather-GEMM."""
    cu, cv = u.shape[1], v.shape[1]
    reuse = plan.chunk_bytes > 0
    g = torch.zeros((plan.k_vol, cu, cv), dtype=out_dtype, device=u.device)
    if plan.kd:
        up = padded(u, reuse)
        acc = None
        for s, e, idx in plan.chunks(cu * u.element_size()):
            part = gather(up, idx, e - s, reuse).T.mm(v[s:e])
            acc = part if acc is None else acc.add_(part)
        acc = as_dtype(acc.view(plan.kd, cu, cv), out_dtype)
        if plan.dense_ks is None:
            g = acc
        else:
            g.index_copy_(0, plan.dense_ks, acc)
    if plan.pairs:
        up = padded(u, reuse)
        for pr in plan.pairs:
            acc = None
            for src, dst, length in pr.pieces:
                us = gather(up, src, len(pr.ks), reuse).view(-1, length, cu)  # padding gathers zero rows
                part = torch.bmm(us.transpose(1, 2), gather(v, dst, len(pr.ks), reuse, 1).view(-1, length, cv))
                acc = part if acc is None else acc.add_(part)
            g.index_copy_(0, pr.ks, as_dtype(acc, out_dtype))
    if plan.identity is not None:
        g[plan.identity] = as_dtype(u.T.mm(v), out_dtype)
    return g


def pick(x: torch.Tensor, w: torch.Tensor, slot: torch.Tensor | None, complete: bool,
         out_dtype: torch.dtype) -> torch.Tensor:
    """out[i] = x[p] @ w[k] for slot[i] = p * K + k (zero where slot[i] = -1): one GEMM against all K
    weights side by side, then one row pick. ``slot`` None: every child, in order (a reshape)."""
    k_vol, cin, cout = w.shape
    y = x.mm(w.permute(1, 0, 2).reshape(cin, k_vol * cout)).view(-1, cout)
    if slot is not None:
        if not complete:
            y = TF.pad(y, (0, 0, 0, 1))
        y = y.index_select(0, slot)
    return y if y.dtype == out_dtype else y.to(out_dtype)


def up_grouped(x: torch.Tensor, bo: ByOffset, w: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """out[i] = x[p] @ w[k] for fine row i with parent p through offset k (zero without a parent)."""
    k_vol, cin, cout = w.shape
    y = torch.bmm(padded(x).index_select(0, bo.src).view(k_vol, bo.longest, cin), w)
    return as_dtype(y.view(-1, cout).index_select(0, bo.pos), out_dtype)


def up(x: torch.Tensor, w: torch.Tensor, slot: torch.Tensor, grouped: "ByOffset | None",
       out_dtype: torch.dtype) -> torch.Tensor:
    return pick(x, w, slot, False, out_dtype) if grouped is None else up_grouped(x, grouped, w, out_dtype)




# bf16 / fp16 broadcasts over rows of few channels run ~10x slower than over wide rows on CPU (measured
# with torch 2.13: (30000, 16) bf16 + (16,) 0.97 ms, the same viewed as (1875, 256) + bias x 16 0.09 ms)
WIDE_ROW = 256


def rows_op(out: torch.Tensor, row: torch.Tensor, op) -> torch.Tensor:
    """``op(out, row)`` in place for a (C,) ``row`` broadcast over ``out``'s (N, C) rows; in half
    precision on CPU over ``out`` viewed as wide rows (``row`` repeated), the last rows on their own."""
    n, c = out.shape
    r = WIDE_ROW // c if c < WIDE_ROW and out.device.type == "cpu" and out.dtype in (torch.bfloat16, torch.float16) else 1
    main = n - n % r
    if r <= 1 or main == 0 or not out.is_contiguous():
        return op(out, row)
    op(out[:main].view(-1, c * r), row.repeat(r))
    if main < n:
        op(out[main:], row)
    return out


def segment_sums(feats: torch.Tensor, order: torch.Tensor | None, bounds: list, dtype: torch.dtype) -> torch.Tensor:
    """(S, C) sums in ``dtype`` of the segments ``bounds`` [(start, end)] of ``feats`` rows taken in ``order``
    (None: as they are). Each segment is one plain reduction, which torch computes in a fixed order on CPU
    and CUDA alike (a scatter-add would accumulate in whatever order the atomics land); an empty segment
    sums to 0. The gather backward adds each row's gradient once (``order`` is a permutation), so it is
    deterministic too."""
    if not bounds:
        return feats.new_zeros((0, feats.shape[1]), dtype=dtype)
    rows = feats if order is None else feats.index_select(0, order)
    return torch.stack([rows[s:e].sum(0, dtype=dtype) for s, e in bounds])
