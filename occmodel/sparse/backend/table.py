"""The default backend: gather + GEMM over the output-stationary neighbour tables.

For a table (R, K) the offsets that at least ``fill`` of the R output rows use are gathered side by
side ("im2col": (rows, Kd * Cin)) and multiplied by the stacked weights (Kd * Cin, Cout) in one GEMM
per chunk of rows; a missing neighbour reads a zero row put before the input's rows (row 0 of the
padded input, so that the gather index is the table + 1: -1 becomes 0 with one add, where mapping -1
to a row after the input took an int64 division that cost ~5 % of the 360 network). The remaining, sparsely filled
offsets run as pairs: gather, matmul, ``index_add_`` into the output (each offset writes distinct
rows). Why both: a GEMM over an offset that few rows use multiplies mostly zeros, a pair list per
offset costs a handful of dispatches and a scatter. Small maps (rows x input channels under
``split_elems``) go into one GEMM whole: there the cost is dispatch overhead, not arithmetic.

Backward passes reuse the same two primitives, no scatter beyond the pairs' (the old loop scattered
every offset in both passes):
- submanifold: the table is symmetric, so the input gradient is the same gather-GEMM with flipped,
  transposed weights; weight gradient = gathered columns^T @ output gradient, chunk by chunk;
- kernel == stride maps: every fine row has one parent, so "coarse -> fine" is one GEMM against all K
  weights side by side followed by one row pick (``slot``), and "fine -> coarse" is a gather-GEMM over
  the ``children`` table. Downsampling uses the second forward and the first backward; its transposed
  conv the other way round; the generative conv is the pick with every child present (a reshape).

The plan of a map (which offsets go into the GEMM, the padded gather index, the pair lists) is built
once per map and backend settings and cached on the map; on CPU it reads the per-offset counts back
to the host once (inside kernel-map building). The CUDA settings use every offset in one GEMM, so a
CUDA plan needs no host read at all.

bf16: ``TableSettings(dtype=torch.bfloat16)``, or ``torch.autocast(device, dtype=torch.bfloat16)``
around the forward, runs gathers and GEMMs in bf16 (fp32 accumulation inside each GEMM) and returns
the input's dtype.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import torch
import torch.nn.functional as TF

from .. import kmap as _km
from . import MapBuilders


@dataclass(frozen=True)
class TableSettings:
    """fill: an offset used by at least this share of a map's output rows goes into the GEMM; None: on
        maps of at least ``model_rows`` rows the share comes from a cost model by channel count
        (:func:`pair_fill`: a GEMM row costs ``gather_cost`` x Cin + Cin x Cout multiply-add equivalents,
        a pair that plus ``scatter_cost`` x Cout for its ``index_add_``), on smaller maps it is 0.5;
    pair_macs: ... and so does a less filled offset whose empty rows would cost the GEMM fewer than
        this many multiply-adds (rows without a neighbour x Cin x Cout): not worth the pairs' dispatches
        (``model_pair_macs``: the same for the cost model's saving, in its units);
        the other offsets run as pairs, in batched matmuls of similar-length groups;
    split_elems: maps with output rows x input channels beyond this are chunked (and the submanifold
        centre is a plain matmul); smaller ones run as one GEMM;
    chunk_bytes: size of the gathered columns per GEMM chunk (rows x offsets x Cin); 0 = one GEMM;
    drop_empty: leave out offsets that no row uses (costs one host read of the counts per map);
    bucket_rows: on split submanifold maps, the rows that share one exact neighbour pattern (which of
        the K offsets they have) form a bucket of their own when there are at least this many of them:
        one GEMM over exactly those offsets, no empty slot gathered or multiplied; the other rows run
        the fill / pairs plan above (0: no buckets);
    bucket_share: ... only when the buckets hold at least this share of the rows (otherwise the
        extra pass that puts the rows back in order costs more than the buckets save);
    up_pick: the transposed conv onto a target set computes all K children of every coarse row in one
        GEMM and picks the rows that exist (no host read); otherwise its fine rows run grouped by offset,
        padded to the longest group, in one bmm, where that multiplies under ``up_waste`` of the pick's rows;
    dtype: compute dtype of gathers and GEMMs (None: the input's; torch.bfloat16 for bf16)."""

    fill: float | None = None
    pair_macs: int = 1 << 23
    model_rows: int = 10_000
    model_pair_macs: int = 1 << 18
    gather_cost: float = 40.0
    scatter_cost: float = 120.0
    split_elems: int = 1 << 18
    chunk_bytes: int = 1 << 21
    drop_empty: bool = True
    bucket_rows: int = 0
    bucket_share: float = 0.3
    up_pick: bool = False
    up_waste: float = 0.8
    dtype: torch.dtype | None = None


# Measured on the 2-core machine (BENCHMARKS.md, "Sparse engine"): 2 MB of gathered columns per GEMM
# stay in cache (larger chunks were up to 2x slower: fresh memory per chunk); at 16 channels pairs beat
# GEMM columns only below ~30 % fill (their index_add_ costs more than the multiply-adds), at 128-256
# channels up to ~60-70 % (gather_cost 40 and scatter_cost 120 fit the per-layer timings of the 360
# network); below ~10k rows (model_rows) the pairs' extra dispatches cost more than they save, and they
# would break the op budget of the front model (tests/test_sparse_ops.py), so the plain rule applies.
CPU_SETTINGS = TableSettings()
# GPUs: launches dominate at these sizes, so one GEMM over all K offsets and no host read.
CUDA_SETTINGS = TableSettings(fill=0.0, pair_macs=1 << 62, split_elems=1 << 62, chunk_bytes=0, drop_empty=False,
                              bucket_rows=0, up_pick=True)


@dataclass(eq=False)
class _Plan:
    rows: int  # output rows of the table
    src: int  # rows of the tensor the table indexes (its padded copy has the zero row first, then these)
    k_vol: int
    dense_ks: torch.Tensor | None  # offsets in the GEMM, None = all K in order
    kd: int
    index: torch.Tensor | None  # (rows * kd,) padded gather index, row-major
    chunk_bytes: int
    pairs: list  # [_Pairs]: the sparsely filled offsets, in groups of similar length
    identity: int | None = None  # offset computed as one plain matmul (its column is arange)

    def chunks(self, row_bytes: int):
        """[(start, end, gather index of rows start..end)] for columns of ``row_bytes`` per offset and row."""
        step = self.rows if self.chunk_bytes <= 0 else max(1, self.chunk_bytes // max(1, self.kd * row_bytes))
        if step >= self.rows:
            return [(0, self.rows, self.index)]
        return [(s, min(self.rows, s + step), self.index[s * self.kd:min(self.rows, s + step) * self.kd])
                for s in range(0, self.rows, step)]


@dataclass(eq=False)
class _Pairs:
    """The pairs of S sparsely filled offsets of similar length, padded to the longest one: (S * longest,)
    gather rows of the padded input (padding reads its zero row 0) and output rows (padding adds that zero to row 0, which
    leaves it as it is), so that all S run as one gather, one batched matmul and one ``index_add_``."""

    ks: torch.Tensor  # (S,) offsets
    longest: int
    # [(src, dst, length)]: pieces of `length` pairs per offset (large maps: a few MB per piece; fresh
    # allocations beyond that cost page faults), src/dst (S * length,) rows of the padded input (its
    # zero row 0 where padded) and output rows (0 where padded)
    pieces: list


def _group_pairs(table: torch.Tensor, groups: list, counts: list, piece_bytes: int, row_bytes: int) -> list:
    """[_Pairs] of every group of sparse offsets (each group a sorted list), found in one pass over
    the table: one ``nonzero`` for all of them (plan building runs once per map and forward pass)."""
    dev = table.device
    ks = [k for g in groups for k in g]
    sub = table.T.index_select(0, _km.const(tuple(ks), dev))  # (S, rows): offset by offset
    # (offset's position in ks, row) of every pair, sorted by offset, then row; a 2-D nonzero gives both
    # without an int64 division of the flat positions (2x cheaper)
    mask = sub >= 0
    which, pair_rows = mask.nonzero().unbind(1)
    values = sub.masked_select(mask).add_(1)  # the pairs' rows of the padded input, in the same order
    # padded position of each pair: its group's block, its offset's row in it, its rank among the offset's pairs
    base, start, blocks, b0, c0 = [], [], [], 0, 0
    for g in groups:
        longest = max(counts[k] for k in g)
        for i, k in enumerate(g):
            base.append(b0 + i * longest)
            start.append(c0)
            c0 += counts[k]
        blocks.append((b0, len(g), longest))
        b0 += len(g) * longest
    pos = torch.arange(which.shape[0], device=dev).add_(_km.const(tuple(b - c for b, c in zip(base, start)), dev)[which])
    src_rows = torch.zeros((b0,), dtype=torch.long, device=dev).index_copy_(0, pos, values)
    dst_rows = torch.zeros((b0,), dtype=torch.long, device=dev).index_copy_(0, pos, pair_rows)
    out = []
    for g, (b, s, longest) in zip(groups, blocks):
        if len(groups) == 1:
            sv, dv = src_rows, dst_rows
        else:
            sv, dv = src_rows[b:b + s * longest], dst_rows[b:b + s * longest]
        step = longest if piece_bytes <= 0 else max(1, piece_bytes // (s * row_bytes))
        if step >= longest:
            pieces = [(sv, dv, longest)]
        else:
            sv, dv = sv.view(s, longest), dv.view(s, longest)
            pieces = [(sv[:, a:a + step].reshape(-1), dv[:, a:a + step].reshape(-1), min(step, longest - a))
                      for a in range(0, longest, step)]
        out.append(_Pairs(_km.const(tuple(g), dev), longest, pieces))
    return out


def _counts(table: torch.Tensor) -> list:
    """Neighbours per offset of a (rows, K) table: a ones-row GEMM over the 0/1 mask, 3x faster on CPU than
    an integer column sum (exact: float32 counts whole numbers up to 2^24 rows; beyond, the integer sum)."""
    mask = table >= 0
    if table.shape[0] >= 1 << 24 or table.shape[0] == 0:
        return mask.sum(0).tolist()
    ones = torch.ones((1, table.shape[0]), dtype=torch.float32, device=table.device)
    return [int(c) for c in ones.mm(mask.to(torch.float32)).view(-1).tolist()]


def pair_fill(st: TableSettings, cin: int, cout: int) -> float:
    """The fill below which an offset is cheaper as pairs than as GEMM columns: ``st.fill``, or with
    ``fill=None`` the cost model's ratio of a GEMM row (gather Cin + Cin x Cout multiply-adds) to a pair
    (the same + the scatter-add of Cout), in multiply-add equivalents."""
    if st.fill is not None:
        return st.fill
    gemm = st.gather_cost * cin + cin * cout
    return gemm / (gemm + st.scatter_cost * cout)


def _split(counts: list | None, rows: int, k_vol: int, cin: int, cout: int, st: TableSettings) -> tuple[tuple, tuple]:
    """(GEMM offsets, pair offsets) for a map with these per-offset counts and channels."""
    if counts is None:
        return tuple(range(k_vol)), ()
    model = st.fill is None and rows >= st.model_rows
    f = pair_fill(st, cin, cout) if model else (0.5 if st.fill is None else st.fill)
    if model:  # what pairs would save over GEMM columns (multiply-add equivalents), against their dispatches
        gemm = st.gather_cost * cin + cin * cout
        saved = lambda c: (rows - c) * gemm - c * st.scatter_cost * cout  # noqa: E731
        least = st.model_pair_macs
    else:
        saved = lambda c: (rows - c) * cin * cout  # noqa: E731  (the multiply-adds of the empty rows)
        least = st.pair_macs
    dense = tuple(k for k, c in enumerate(counts) if c and (c >= f * rows or saved(c) < least))
    sparse = tuple(k for k, c in enumerate(counts) if c and k not in dense)
    return dense, sparse


def _make_plan(table: torch.Tensor, src: int, st: TableSettings, dense: tuple, sparse: tuple, counts, split: bool,
               identity: int | None = None, row_bytes: int = 128) -> _Plan:
    """GEMM over the ``dense`` offsets, batched pairs for the ``sparse`` ones; ``split``: chunk the GEMM,
    and ``identity`` (an offset whose column is ``arange``, the submanifold centre) is a plain matmul."""
    rows, k_vol = table.shape
    with _km.building():
        if rows == 0:
            return _Plan(0, src, k_vol, None, 0, None, st.chunk_bytes, [])
        dense = list(dense)
        ident = identity if split and identity in dense else None
        if ident is not None:
            dense.remove(ident)
        # groups whose shortest offset has at least half the pairs of its longest: padding at most doubles
        groups: list = []
        for k in sorted(sparse, key=lambda k: -counts[k]):
            if groups and counts[k] * 2 >= counts[groups[-1][0]]:
                groups[-1].append(k)
            else:
                groups.append([k])
        piece = st.chunk_bytes if split else 0
        pairs = _group_pairs(table, [sorted(g) for g in groups], counts, piece, row_bytes) if groups else []
        kd = len(dense)
        dense_ks = index = None
        if kd:
            if dense != list(range(k_vol)):
                dense_ks = _km.const(tuple(dense), table.device)
                index = table.index_select(1, dense_ks).add_(1)  # a fresh copy: shifted in place
            else:
                index = table + 1
            index = index.reshape(-1)  # rows of the padded input: -1 (no neighbour) -> 0, its zero row
        return _Plan(rows, src, k_vol, dense_ks, kd, index, st.chunk_bytes if split else 0, pairs, ident)


@dataclass(eq=False)
class _Bucket:
    """Rows ``start:end`` of the bucketed order, all with the same neighbour offsets ``ks`` (m of them)."""

    start: int
    end: int
    ks: torch.Tensor  # (m,) offsets
    m: int
    index: torch.Tensor  # ((end - start) * m,) input rows, row-major: no missing neighbour among them

    def chunks(self, row_bytes: int, chunk_bytes: int):
        """[(start, end, gather index)] in the bucketed order, ``chunk_bytes`` of gathered columns each."""
        rows = self.end - self.start
        step = rows if chunk_bytes <= 0 else max(1, chunk_bytes // max(1, self.m * row_bytes))
        return [(self.start + a, self.start + min(rows, a + step), self.index[a * self.m:min(rows, a + step) * self.m])
                for a in range(0, rows, step)]


@dataclass(eq=False)
class _BucketPlan:
    """A submanifold map with its rows sorted by neighbour pattern: exact buckets first, then the rest,
    which runs a :class:`_Plan` of its own over its rows of the table. Results are computed in that order
    and put back with one gather (``inv``); the weight gradient reads the output gradient through ``perm``."""

    rows: int
    k_vol: int
    perm: torch.Tensor  # (rows,) table row at each position of the bucketed order
    inv: torch.Tensor  # (rows,) position of each table row in the bucketed order
    buckets: list  # [_Bucket]
    rest_start: int
    rest: "_Plan | None"  # over table[perm[rest_start:]], None if every row is in a bucket
    chunk_bytes: int


def _bucket_plan(table: torch.Tensor, st: TableSettings, cin: int, cout: int, row_bytes: int) -> "_BucketPlan | None":
    """Bucket the rows of a submanifold table by exact neighbour pattern, or None when too few rows
    share a pattern (see ``TableSettings.bucket_rows`` / ``bucket_share``). Inside kernel-map building."""
    rows, k_vol = table.shape
    if st.bucket_rows <= 0 or k_vol > 62 or rows < st.bucket_rows:
        return None
    dev = table.device
    with _km.building():
        bits = _km.const(tuple(1 << k for k in range(k_vol)), dev)
        key = ((table >= 0).long() * bits).sum(1)
        sorted_key, perm = torch.sort(key, stable=True)
        uniq, inv, counts = torch.unique_consecutive(sorted_key, return_inverse=True, return_counts=True)
        big = counts >= st.bucket_rows
        big_counts = counts[big].tolist()
        if sum(big_counts) < st.bucket_share * rows:
            return None
        patterns = uniq[big].tolist()
        # bucket rows first (pattern by pattern), then every other row, each part in table order
        group = torch.where(big, big.cumsum(0) - 1, len(big_counts))[inv]
        order = perm.index_select(0, torch.sort(group, stable=True)[1])
        buckets, pos = [], 0
        for pattern, count in zip(patterns, big_counts):
            ks = tuple(k for k in range(k_vol) if pattern >> k & 1)
            sub = table.index_select(0, order[pos:pos + count]).index_select(1, _km.const(ks, dev))
            buckets.append(_Bucket(pos, pos + count, _km.const(ks, dev), len(ks), sub.reshape(-1)))
            pos += count
        rest = None
        if pos < rows:
            sub = table.index_select(0, order[pos:])
            sub_counts = (sub >= 0).sum(0).tolist()
            dense, sparse = _split(sub_counts, rows - pos, k_vol, cin, cout, st)
            rest = _make_plan(sub, rows, st, dense, sparse, sub_counts, True, None, row_bytes)
        inv = torch.empty_like(order).index_put_((order,), torch.arange(rows, device=dev))
        return _BucketPlan(rows, k_vol, order, inv, buckets, pos, rest, st.chunk_bytes)


def _bucket_gemm(x: torch.Tensor, bp: _BucketPlan, w: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """:func:`_gather_gemm` of a bucketed map: one GEMM per bucket chunk into the bucketed order, the rest's
    plan, then one gather back into the table's row order."""
    cin, cout = x.shape[1], w.shape[2]
    out = torch.empty((bp.rows, cout), dtype=x.dtype, device=x.device)
    for b in bp.buckets:
        wb = w.index_select(0, b.ks).reshape(-1, cout)
        for s, e, idx in b.chunks(cin * x.element_size(), bp.chunk_bytes):
            torch.mm(_gather(x, idx, e - s, True), wb, out=out[s:e])
    if bp.rest is not None:
        out[bp.rest_start:].copy_(_gather_gemm(x, bp.rest, w, x.dtype))
    return _as(out.index_select(0, bp.inv), out_dtype)


def _bucket_corr(bp: _BucketPlan, u: torch.Tensor, v: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """:func:`_corr` of a bucketed map: (K, Cu, Cv), [k] = sum_r u[table[r, k]]^T v[r]."""
    cu, cv = u.shape[1], v.shape[1]
    vp = v.index_select(0, bp.perm)
    if bp.rest is not None:
        g = _corr(bp.rest, u, vp[bp.rest_start:], u.dtype)
    else:
        g = torch.zeros((bp.k_vol, cu, cv), dtype=u.dtype, device=u.device)
    for b in bp.buckets:
        acc = None
        for s, e, idx in b.chunks(cu * u.element_size(), bp.chunk_bytes):
            part = _gather(u, idx, e - s, True).T.mm(vp[s:e])
            acc = part if acc is None else acc.add_(part)
        g.index_add_(0, b.ks, acc.view(b.m, cu, cv))
    return _as(g, out_dtype)


_ZERO_ROWS: dict = {}
_WORK = threading.local()
# Gathered columns go into a reused per-thread buffer up to this many elements (32 MB of fp32 per
# buffer at most, three buffers per thread and autograd mode; the chunks of large maps need 2 MB, the
# zero-row pad of a 200k x 32 input 26 MB): a fresh allocation per gather costs page faults and cache
# misses that were up to 3x the gather itself on this CPU (BENCHMARKS.md, "Sparse engine").
WORK_MAX_ELEMS = 1 << 23
WORK_MIN_ELEMS = 1 << 16  # below: small allocations are cheap, and the buffer's views cost dispatches


def _gather(x: torch.Tensor, idx: torch.Tensor, rows: int, reuse: bool, slot: int = 0) -> torch.Tensor:
    """``x.index_select(0, idx).view(rows, -1)``; with ``reuse`` (the chunks of split plans) written into
    this thread's reused buffer ``slot`` (valid until the next gather into the same slot)."""
    n = idx.shape[0] * x.shape[1]
    if not reuse or not WORK_MIN_ELEMS <= n <= WORK_MAX_ELEMS:
        return x.index_select(0, idx).view(rows, -1)
    return torch.index_select(x, 0, idx, out=_buffer(slot, n, x).view(idx.shape[0], x.shape[1])).view(rows, -1)


def _buffer(slot, n: int, like: torch.Tensor) -> torch.Tensor:
    """The first ``n`` elements of this thread's reused buffer ``slot`` for ``like``'s dtype and device
    (tensors made in inference mode cannot be written outside it, so each mode has its own)."""
    key = (slot, like.dtype, like.device, torch.is_inference_mode_enabled())
    bufs = getattr(_WORK, "bufs", None)
    if bufs is None:
        bufs = _WORK.bufs = {}
    buf = bufs.get(key)
    if buf is None or buf.numel() < n:
        buf = bufs[key] = torch.empty(max(n, 1 << 19), dtype=like.dtype, device=like.device)
    return buf[:n]


def _padded(x: torch.Tensor, reuse: bool = False) -> torch.Tensor:
    """``x`` after one zero row (row 0: what missing neighbours read; row i + 1 is x's row i); a copy,
    no fill of the whole.
    ``reuse`` (split plans): the copy goes into this thread's reused buffer (a fresh one of this size
    costs page faults: ~1.5 ms of a 17 ms subm forward at 50k voxels), valid until the next such copy."""
    n = (x.shape[0] + 1) * x.shape[1]
    if reuse and WORK_MIN_ELEMS <= n <= WORK_MAX_ELEMS:
        out = _buffer("pad", n, x).view(x.shape[0] + 1, x.shape[1])
        out[0].zero_()
        out[1:].copy_(x)
        return out
    key = (x.shape[1], x.dtype, str(x.device))
    z = _ZERO_ROWS.get(key)
    if z is None:
        z = _ZERO_ROWS[key] = torch.zeros((1, x.shape[1]), dtype=x.dtype, device=x.device)
    return torch.cat([z, x])


def _stacked(w: torch.Tensor, plan: _Plan) -> torch.Tensor:
    """(Kd * Cin, Cout) weights of the GEMM's offsets."""
    if plan.dense_ks is not None:
        w = w.index_select(0, plan.dense_ks)
    return w.reshape(-1, w.shape[2])


def _gather_gemm(x: torch.Tensor, plan: _Plan, w: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """out[r] = sum_k x[table[r, k]] @ w[k]  ((rows, Cout); missing neighbours add nothing)."""
    cin, cout = x.shape[1], w.shape[2]
    reuse = plan.chunk_bytes > 0
    out = None if plan.identity is None else x.mm(w[plan.identity])
    if plan.kd:
        xp = _padded(x, reuse)
        wd = _stacked(w, plan)
        chunks = plan.chunks(cin * x.element_size())
        if len(chunks) == 1 and out is None:
            out = xp.index_select(0, plan.index).view(plan.rows, plan.kd * cin).mm(wd)
        else:
            if out is None:
                out = torch.empty((plan.rows, cout), dtype=x.dtype, device=x.device)
                for s, e, idx in chunks:
                    torch.mm(_gather(xp, idx, e - s, True), wd, out=out[s:e])
            else:
                for s, e, idx in chunks:
                    out[s:e].addmm_(_gather(xp, idx, e - s, True), wd)
    elif out is None:
        out = torch.zeros((plan.rows, cout), dtype=out_dtype, device=x.device)
    out = _as(out, out_dtype)
    if plan.pairs:
        xp = xp if plan.kd else _padded(x, reuse)
        for pr in plan.pairs:
            wk = w.index_select(0, pr.ks)
            for src, dst, length in pr.pieces:
                y = torch.bmm(_gather(xp, src, len(pr.ks), reuse).view(-1, length, cin), wk).view(-1, cout)
                out.index_add_(0, dst, _as(y, out_dtype))
    return out


def _corr(plan: _Plan, u: torch.Tensor, v: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """(K, Cu, Cv) with [k] = sum_r u[table[r, k]]^T v[r]: the weight gradient of a gather-GEMM."""
    cu, cv = u.shape[1], v.shape[1]
    reuse = plan.chunk_bytes > 0
    g = torch.zeros((plan.k_vol, cu, cv), dtype=out_dtype, device=u.device)
    if plan.kd:
        up = _padded(u, reuse)
        acc = None
        for s, e, idx in plan.chunks(cu * u.element_size()):
            part = _gather(up, idx, e - s, reuse).T.mm(v[s:e])
            acc = part if acc is None else acc.add_(part)
        acc = _as(acc.view(plan.kd, cu, cv), out_dtype)
        if plan.dense_ks is None:
            g = acc
        else:
            g.index_copy_(0, plan.dense_ks, acc)
    if plan.pairs:
        up = _padded(u, reuse)
        for pr in plan.pairs:
            acc = None
            for src, dst, length in pr.pieces:
                us = _gather(up, src, len(pr.ks), reuse).view(-1, length, cu)  # padding gathers zero rows
                part = torch.bmm(us.transpose(1, 2), _gather(v, dst, len(pr.ks), reuse, 1).view(-1, length, cv))
                acc = part if acc is None else acc.add_(part)
            g.index_copy_(0, pr.ks, _as(acc, out_dtype))
    if plan.identity is not None:
        g[plan.identity] = _as(u.T.mm(v), out_dtype)
    return g


def _pick(x: torch.Tensor, w: torch.Tensor, slot: torch.Tensor | None, complete: bool,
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


def _apply(x: torch.Tensor, plan, w: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    return (_bucket_gemm if isinstance(plan, _BucketPlan) else _gather_gemm)(x, plan, w, out_dtype)


def _wgrad(plan, u: torch.Tensor, v: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    return (_bucket_corr if isinstance(plan, _BucketPlan) else _corr)(plan, u, v, out_dtype)


class _SubmFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, weight, plan, cdt):
        ctx.save_for_backward(feats, weight)
        ctx.plan, ctx.cdt = plan, cdt
        return _apply(_as(feats, cdt), plan, _as(weight, cdt), feats.dtype)

    @staticmethod
    def backward(ctx, g):
        feats, weight = ctx.saved_tensors
        plan, cdt = ctx.plan, ctx.cdt
        g = g.contiguous()
        gc = _as(g, cdt)
        gf = gw = None
        if ctx.needs_input_grad[0]:
            # symmetric table: input j receives from output o through k exactly when o = table[j, K-1-k]
            gf = _apply(gc, plan, _as(weight, cdt).flip(0).transpose(1, 2), feats.dtype)
        if ctx.needs_input_grad[1]:
            gw = _wgrad(plan, _as(feats, cdt), gc, weight.dtype)
        return gf, gw, None, None


class _DownFn(torch.autograd.Function):
    """fine -> coarse over the children table."""

    @staticmethod
    def forward(ctx, feats, weight, plan, slot, cdt):
        ctx.save_for_backward(feats, weight)
        ctx.plan, ctx.slot, ctx.cdt = plan, slot, cdt
        return _gather_gemm(_as(feats, cdt), plan, _as(weight, cdt), feats.dtype)

    @staticmethod
    def backward(ctx, g):
        feats, weight = ctx.saved_tensors
        gc = _as(g.contiguous(), ctx.cdt)
        gf = gw = None
        if ctx.needs_input_grad[0]:
            gf = _pick(gc, _as(weight, ctx.cdt).transpose(1, 2), ctx.slot, True, feats.dtype)
        if ctx.needs_input_grad[1]:
            gw = _corr(ctx.plan, _as(feats, ctx.cdt), gc, weight.dtype)
        return gf, gw, None, None, None


@dataclass(eq=False)
class _ByOffset:
    """The fine rows of a kernel == stride map grouped by their offset k, padded to ``longest``:
    ``src`` (K * longest,) row of the padded input of each slot (coarse row + 1; 0, the zero row, where padded), ``pos``
    (n_fine,) slot of each fine row (a padded slot, which computes zero, for rows without a parent)."""

    src: torch.Tensor
    pos: torch.Tensor
    longest: int


def _by_offset(kmap: _km.StridedMap, st: TableSettings, macs: int) -> "_ByOffset | None":
    """The grouped plan of a transposed conv onto a target, or None where the one-GEMM pick is better:
    where it would save fewer than ``st.pair_macs`` multiply-adds (``macs`` = Cin x Cout per row), less
    than the ~20 dispatches of building this plan cost."""
    k_vol, n_coarse, n_fine = kmap.kernel_volume, kmap.n_coarse, kmap.n_fine
    if st.up_pick or n_coarse == 0 or n_fine == 0 or (k_vol * n_coarse - n_fine) * macs < st.pair_macs:
        return None  # (the last: even the shortest padding would not save enough to pay for this plan)
    dev = kmap.slot.device
    with _km.building():
        valid = kmap.slot >= 0
        kk = torch.where(valid, kmap.slot.remainder(k_vol), k_vol)  # no parent: a group after the K offsets
        counts = torch.bincount(kk, minlength=k_vol + 1).tolist()
        longest = max(counts[:k_vol]) + 1  # + 1: offset 0 always has a padded slot (rows without a parent)
        if k_vol * longest >= st.up_waste * k_vol * n_coarse or k_vol * (n_coarse - longest) * macs < st.pair_macs:
            return None
        kk_sorted, order = torch.sort(kk, stable=True)
        starts = [0]
        for c in counts[:-1]:
            starts.append(starts[-1] + c)
        rank = torch.arange(n_fine, device=dev) - _km.const(tuple(starts), dev).index_select(0, kk_sorted)
        slot_sorted = torch.where(kk_sorted < k_vol, kk_sorted * longest + rank, longest - 1)
        pos = torch.empty_like(slot_sorted).index_copy_(0, order, slot_sorted)
        rows = valid.nonzero().squeeze(1)
        src = torch.zeros((k_vol * longest,), dtype=torch.long, device=dev).index_copy_(
            0, pos.index_select(0, rows), kmap.slot.index_select(0, rows).div(k_vol, rounding_mode="floor").add_(1))
        return _ByOffset(src, pos, longest)


def _up_grouped(x: torch.Tensor, bo: _ByOffset, w: torch.Tensor, out_dtype: torch.dtype) -> torch.Tensor:
    """out[i] = x[p] @ w[k] for fine row i with parent p through offset k (zero without a parent)."""
    k_vol, cin, cout = w.shape
    y = torch.bmm(_padded(x).index_select(0, bo.src).view(k_vol, bo.longest, cin), w)
    return _as(y.view(-1, cout).index_select(0, bo.pos), out_dtype)


def _up(x: torch.Tensor, w: torch.Tensor, slot: torch.Tensor, grouped: "_ByOffset | None",
        out_dtype: torch.dtype) -> torch.Tensor:
    return _pick(x, w, slot, False, out_dtype) if grouped is None else _up_grouped(x, grouped, w, out_dtype)


class _UpFn(torch.autograd.Function):
    """coarse -> fine through the slots (the transposed conv onto an existing fine set)."""

    @staticmethod
    def forward(ctx, feats, weight, plan, slot, grouped, cdt):
        ctx.save_for_backward(feats, weight)
        ctx.plan, ctx.cdt = plan, cdt
        return _up(_as(feats, cdt), _as(weight, cdt), slot, grouped, feats.dtype)

    @staticmethod
    def backward(ctx, g):
        feats, weight = ctx.saved_tensors
        gc = _as(g.contiguous(), ctx.cdt)
        gf = gw = None
        if ctx.needs_input_grad[0]:
            gf = _gather_gemm(gc, ctx.plan, _as(weight, ctx.cdt).transpose(1, 2), feats.dtype)
        if ctx.needs_input_grad[1]:
            gw = _corr(ctx.plan, gc, _as(feats, ctx.cdt), weight.dtype).transpose(1, 2)
        return gf, gw, None, None, None, None


def _as(x: torch.Tensor, dt: torch.dtype) -> torch.Tensor:
    return x if x.dtype == dt else x.to(dt)


def _needs_grad(*ts) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in ts)


class TableBackend(MapBuilders):
    """Gather-GEMM over neighbour tables; ``cpu`` / ``cuda`` settings apply by the features' device."""

    name = "table"

    def __init__(self, cpu: TableSettings = CPU_SETTINGS, cuda: TableSettings = CUDA_SETTINGS):
        self.cpu, self.cuda = cpu, cuda

    def settings(self, device: torch.device) -> TableSettings:
        return self.cuda if device.type == "cuda" else self.cpu

    def _dtype(self, feats: torch.Tensor, st: TableSettings) -> torch.dtype:
        dev = feats.device.type
        if torch.is_autocast_enabled(dev):
            return torch.get_autocast_dtype(dev)
        return st.dtype or feats.dtype

    def _plan(self, kmap, table: torch.Tensor, src: int, st: TableSettings, cin: int, cout: int,
              identity: int | None = None, bucket: bool = False) -> "_Plan | _BucketPlan":
        """The cached plan of ``kmap`` for these settings and channels (``bucket``: a submanifold map,
        which may run as pattern buckets when it is large enough to split)."""
        rows, k_vol = table.shape
        split = rows * cin >= st.split_elems
        if bucket and split and st.bucket_rows > 0:
            key = (self.name, st, "buckets", cin * cout)
            if key not in kmap.plans:
                kmap.plans[key] = _bucket_plan(table, st, cin, cout, 4 * max(cin, cout))
            if kmap.plans[key] is not None:
                return kmap.plans[key]
        counts = None
        if st.drop_empty or st.fill is None or st.fill > 0:  # per-offset counts: one host read per map, shared by all settings
            counts = kmap.plans.get("counts")
            if counts is None:
                with _km.building():
                    counts = kmap.plans["counts"] = _counts(table)
        dense, sparse = _split(counts, rows, k_vol, cin, cout, st)
        key = (self.name, st, dense, split)
        plan = kmap.plans.get(key)
        if plan is None:
            plan = kmap.plans[key] = _make_plan(table, src, st, dense, sparse, counts, split, identity,
                                                4 * max(cin, cout))
        return plan

    def subm_conv(self, feats, weight, kmap: _km.SubmMap):
        st = self.settings(feats.device)
        plan = self._plan(kmap, kmap.table, kmap.n_in, st, feats.shape[1], weight.shape[2], kmap.center, bucket=True)
        cdt = self._dtype(feats, st)
        with torch.autocast(feats.device.type, enabled=False):
            if _needs_grad(feats, weight):
                return _SubmFn.apply(feats, weight, plan, cdt)
            return _apply(_as(feats, cdt), plan, _as(weight, cdt), feats.dtype)

    def down_conv(self, feats, weight, kmap: _km.StridedMap):
        st = self.settings(feats.device)
        plan = self._plan(kmap, kmap.children, kmap.n_fine, st, feats.shape[1], weight.shape[2])
        cdt = self._dtype(feats, st)
        with torch.autocast(feats.device.type, enabled=False):
            if _needs_grad(feats, weight):
                return _DownFn.apply(feats, weight, plan, kmap.slot, cdt)
            return _gather_gemm(_as(feats, cdt), plan, _as(weight, cdt), feats.dtype)

    def up_conv(self, feats, weight, kmap: _km.StridedMap):
        st = self.settings(feats.device)
        cdt = self._dtype(feats, st)
        with torch.autocast(feats.device.type, enabled=False):
            if kmap.generative:
                # the children fast path: plain autograd ops (the reshape has a cheap backward)
                return _pick(_as(feats, cdt), _as(weight, cdt), None, True, feats.dtype)
            key = (self.name, st, "slot", weight.shape[1] * weight.shape[2])
            if key not in kmap.plans:  # missing parents read the zero row appended after the n_coarse * K rows
                kmap.plans[key] = (torch.where(kmap.slot >= 0, kmap.slot, kmap.n_coarse * kmap.kernel_volume),
                                   _by_offset(kmap, st, weight.shape[1] * weight.shape[2]))
            slot, grouped = kmap.plans[key]
            if _needs_grad(feats, weight):
                plan = self._plan(kmap, kmap.children, kmap.n_fine, st, weight.shape[2], weight.shape[1])
                return _UpFn.apply(feats, weight, plan, slot, grouped, cdt)
            return _up(_as(feats, cdt), _as(weight, cdt), slot, grouped, feats.dtype)

