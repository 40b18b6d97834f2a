"""Functions on sparse tensors: the convolution autograd Function, conversions, unions, pooling.

Weights of every convolution are stored (K, Cin, Cout), K running over kernel offsets with x slowest
and z fastest (:func:`occmodel.sparse.kmap.kernel_offsets`); the modules in ``nn`` convert them to the
layout of torch.nn.functional.conv3d / conv_transpose3d with ``dense_weight()``.

Determinism: inside one kernel offset every output row receives at most one input row (and every input
row feeds at most one output row), so each ``index_add_`` writes distinct rows and the offsets are
accumulated in a fixed order; results do not depend on the thread count (see tests).
"""

from __future__ import annotations

import torch

from .backend import get_backend
from .kmap import CoordIndex, KernelMap, as_stride
from .tensor import INDEX_PAD, SparseTensor

__all__ = [
    "sparse_conv",
    "subm_conv3d",
    "conv3d",
    "generative_conv_transpose3d",
    "conv_transpose3d",
    "from_dense",
    "add",
    "cat",
    "broadcast_mul",
    "global_avg_pool",
    "prune",
    "target_lookup",
]


# --- the kernel ---------------------------------------------------------------------------------
def _conv_forward(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    ident = kmap.identity
    if ident is not None:
        out = feats @ weight[ident]
    else:
        out = feats.new_zeros((kmap.n_out, weight.shape[2]))
    for k, p in enumerate(kmap.pairs):
        if p is None or k == ident:
            continue
        in_idx, out_idx = p
        out.index_add_(0, out_idx, feats.index_select(0, in_idx) @ weight[k])
    return out


class _SparseConvFn(torch.autograd.Function):
    """gather -> matmul -> scatter-add per kernel offset. Saves only feats and weight (the gathered
    rows are recomputed in backward, which keeps memory at O(N*C) instead of O(pairs*C))."""

    @staticmethod
    def forward(ctx, feats, weight, kmap):
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        return _conv_forward(feats, weight, kmap)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        need_f, need_w = ctx.needs_input_grad[:2]
        grad_out = grad_out.contiguous()
        ident = kmap.identity
        gf = gw = None
        if need_f:
            gf = grad_out @ weight[ident].T if ident is not None else feats.new_zeros(feats.shape)
        if need_w:
            gw = torch.zeros_like(weight)
            if ident is not None:
                gw[ident] = feats.T @ grad_out
        for k, p in enumerate(kmap.pairs):
            if p is None or k == ident:
                continue
            in_idx, out_idx = p
            g = grad_out.index_select(0, out_idx)
            if need_f:
                gf.index_add_(0, in_idx, g @ weight[k].T)
            if need_w:
                gw[k] = feats.index_select(0, in_idx).T @ g
        return gf, gw, None


def sparse_conv(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """(n_in,Cin) x (K,Cin,Cout) over a kernel map -> (n_out,Cout)."""
    if weight.dim() != 3 or weight.shape[0] != kmap.kernel_volume or weight.shape[1] != feats.shape[1]:
        raise ValueError(
            f"weight must be (K={kmap.kernel_volume}, Cin={feats.shape[1]}, Cout), got {tuple(weight.shape)}"
        )
    if kmap.kind == "children":
        # each output has exactly one parent: one matmul makes all K children of every input
        k_vol, cin, cout = weight.shape
        w = weight.permute(1, 0, 2).reshape(cin, k_vol * cout)
        return (feats @ w).reshape(-1, cout)
    return _SparseConvFn.apply(feats, weight, kmap)


# --- convolutions on SparseTensors --------------------------------------------------------------
def _add_bias(out: torch.Tensor, bias):
    return out if bias is None else out + bias


def subm_conv3d(x: SparseTensor, weight, bias=None, kernel_size=3) -> SparseTensor:
    """Submanifold conv: output sites = input sites, odd kernel centred on each site."""
    kernel = as_stride(kernel_size, "kernel_size")
    if any(k % 2 == 0 for k in kernel):
        raise ValueError(f"submanifold kernels must be odd on every axis, got {kernel}")
    n = len(x)
    if kernel == (1, 1, 1):
        kmap = KernelMap("pairs", n, n, 1, [None], identity=0)
    else:
        cache = x.cache
        pad = tuple(max(p, k // 2) for p, k in zip(INDEX_PAD, kernel))
        kmap = cache.get(
            "subm",
            (cache.key_of(x.coords), x.stride, kernel),
            lambda: get_backend().build_kmap("subm", index=cache.index(x.coords, x.stride, pad), kernel=kernel)[1],
        )
    return x.replace(_add_bias(get_backend().conv(x.feats, weight, kmap, n), bias))


def conv3d(x: SparseTensor, weight, bias=None, stride=2) -> SparseTensor:
    """Strided conv with kernel == stride (non-overlapping): output site floor(c / S) * S, S = x.stride * stride."""
    st = as_stride(stride)
    cache = x.cache
    out_coords, kmap = cache.get(
        "down",
        (cache.key_of(x.coords), x.stride, st),
        lambda: get_backend().build_kmap("down", coords=x.coords, in_stride=x.stride, conv_stride=st),
    )
    out = _add_bias(get_backend().conv(x.feats, weight, kmap, kmap.n_out), bias)
    return x.derive(out_coords, out, tuple(a * b for a, b in zip(x.stride, st)))


def _finer_stride(in_stride, st) -> tuple[int, int, int]:
    if any(a % b for a, b in zip(in_stride, st)):
        raise ValueError(f"cannot upsample tensor stride {in_stride} by {st}: the stride must divide it on every axis")
    return tuple(a // b for a, b in zip(in_stride, st))


def generative_conv_transpose3d(x: SparseTensor, weight, bias=None, stride=2) -> SparseTensor:
    """Transposed conv (kernel == stride) creating ALL children of every input site.

    Output row i*K + k is child k (offset order x slowest) of input row i."""
    st = as_stride(stride)
    out_stride = _finer_stride(x.stride, st)
    cache = x.cache
    out_coords, kmap = cache.get(
        "generative",
        (cache.key_of(x.coords), x.stride, st),
        lambda: get_backend().build_kmap("generative", coords=x.coords, out_stride=out_stride, conv_stride=st),
    )
    out = _add_bias(get_backend().conv(x.feats, weight, kmap, kmap.n_out), bias)
    return x.derive(out_coords, out, out_stride)


def conv_transpose3d(x: SparseTensor, target, weight, bias=None, stride=2) -> SparseTensor:
    """Transposed conv (kernel == stride) onto an existing finer coordinate set ``target``
    (SparseTensor or (M,4) coords at stride x.stride / stride); targets without a parent get 0 (+ bias)."""
    st = as_stride(stride)
    out_stride = _finer_stride(x.stride, st)
    if isinstance(target, SparseTensor):
        if target.stride != out_stride:
            raise ValueError(f"target has stride {target.stride} but this layer outputs stride {out_stride}")
        tcoords = target.coords
    else:
        tcoords = torch.as_tensor(target, device=x.coords.device)
        if tcoords.dim() != 2 or tcoords.shape[1] != 4 or tcoords.dtype != torch.long:
            raise ValueError(f"target coords must be (M,4) torch.long, got {tuple(tcoords.shape)} {tcoords.dtype}")
        s = torch.tensor(out_stride, device=tcoords.device)
        if tcoords.shape[0] and bool((tcoords[:, 1:] % s != 0).any()):
            raise ValueError(f"target coords must be multiples of the output stride {out_stride}")
    cache = x.cache
    kmap = cache.get(
        "transpose",
        (cache.key_of(x.coords), cache.key_of(tcoords), x.stride, st),
        lambda: get_backend().build_kmap(
            "transpose",
            index=cache.index(x.coords, x.stride),
            target=tcoords,
            in_stride=x.stride,
            out_stride=out_stride,
            conv_stride=st,
        )[1],
    )
    out = _add_bias(get_backend().conv(x.feats, weight, kmap, kmap.n_out), bias)
    return x.derive(tcoords, out, out_stride)


# --- conversions --------------------------------------------------------------------------------
def from_dense(dense: torch.Tensor, mask=None, stride=(1, 1, 1), cache=None) -> SparseTensor:
    """(B,C,X,Y,Z) dense -> SparseTensor of the cells where ``mask`` (B,X,Y,Z) is True
    (default: any channel nonzero). Cell (i,j,k) becomes coords (i,j,k) * stride."""
    if dense.dim() != 5:
        raise ValueError(f"dense must be (B,C,X,Y,Z), got shape {tuple(dense.shape)}")
    if mask is None:
        mask = (dense != 0).any(1)
    elif mask.shape != dense.shape[:1] + dense.shape[2:]:
        raise ValueError(f"mask must be (B,X,Y,Z) = {tuple(dense.shape[:1] + dense.shape[2:])}, got {tuple(mask.shape)}")
    mask = mask.bool()
    idx = mask.nonzero()
    feats = dense.permute(0, 2, 3, 4, 1)[mask]
    st = as_stride(stride)
    coords = idx.clone()
    coords[:, 1:] *= torch.tensor(st, device=idx.device)
    return SparseTensor(coords, feats, st, cache, batch_size=dense.shape[0], _trusted=True)


# --- coordinate-set algebra ---------------------------------------------------------------------
def _same_stride(a: SparseTensor, b: SparseTensor, op: str):
    if a.stride != b.stride:
        raise ValueError(f"{op}: tensor strides differ ({a.stride} vs {b.stride})")


def add(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Sum over the UNION of both coordinate sets (a missing site counts as 0).

    Output rows: a's rows in a's order, then b's sites that a lacks. When b's set is inside a's, the
    output shares a's coordinates (and their cached kernel maps)."""
    _same_stride(a, b, "add")
    if a.feats.shape[1] != b.feats.shape[1]:
        raise ValueError(f"add: channel counts differ ({a.feats.shape[1]} vs {b.feats.shape[1]})")
    if a.coords is b.coords:
        return a.replace(a.feats + b.feats)
    cache = a.cache

    def build():
        rows = cache.index(a.coords, a.stride).query_coords(b.coords)
        new = rows < 0
        n_new = int(new.sum())
        if n_new == 0:
            return a.coords, rows
        idx_b = rows.clone()
        idx_b[new] = len(a) + torch.arange(n_new, device=rows.device)
        return torch.cat([a.coords, b.coords[new]]), idx_b

    coords, idx_b = cache.get("union", (cache.key_of(a.coords), cache.key_of(b.coords), a.stride), build)
    base = a.feats
    if coords.shape[0] > len(a):
        base = torch.cat([base, base.new_zeros((coords.shape[0] - len(a), base.shape[1]))])
    out = base.index_add(0, idx_b, b.feats.to(base.dtype))
    if coords is a.coords:
        return a.replace(out)
    bs = a._batch_size if a._batch_size is not None else b._batch_size
    return SparseTensor(coords, out, a.stride, cache, bs, _trusted=True)


def cat(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Feature concatenation [a | b] on a's rows; both must hold the same coordinate set (any order)."""
    _same_stride(a, b, "cat")
    if a.coords is b.coords:
        return a.replace(torch.cat([a.feats, b.feats], 1))
    if len(a) != len(b):
        raise ValueError(f"cat: coordinate sets differ ({len(a)} vs {len(b)} sites); use add() for a union")
    cache = a.cache
    rows = cache.get(
        "align",
        (cache.key_of(a.coords), cache.key_of(b.coords), a.stride),
        lambda: cache.index(b.coords, b.stride).query_coords(a.coords),
    )
    if len(a) and bool((rows < 0).any()):
        raise ValueError("cat: coordinate sets differ; use add() for a union")
    return a.replace(torch.cat([a.feats, b.feats.index_select(0, rows)], 1))


def prune(x: SparseTensor, keep: torch.Tensor) -> SparseTensor:
    """Rows where ``keep`` (N,) bool is True; gradients flow to the kept rows."""
    keep = torch.as_tensor(keep, device=x.coords.device)
    if keep.dtype != torch.bool or keep.shape != (len(x),):
        raise ValueError(f"keep must be a bool tensor of shape ({len(x)},), got {keep.dtype} {tuple(keep.shape)}")
    if bool(keep.all()):
        return x.replace(x.feats)
    idx = keep.nonzero().squeeze(1)
    return x.derive(x.coords.index_select(0, idx), x.feats.index_select(0, idx), x.stride)


def target_lookup(x: SparseTensor, target_coords: torch.Tensor) -> torch.Tensor:
    """(N,) bool: which rows of x exist in ``target_coords`` (M,4, finest-grid units) coarsened to
    x.stride by floor division per axis (duplicates after coarsening are fine)."""
    t = torch.as_tensor(target_coords, device=x.coords.device)
    if t.dim() != 2 or t.shape[1] != 4:
        raise ValueError(f"target_coords must be (M,4) [batch, x, y, z], got shape {tuple(t.shape)}")
    if len(x) == 0 or t.shape[0] == 0:
        return torch.zeros(len(x), dtype=torch.bool, device=x.coords.device)
    s = torch.tensor(x.stride, device=t.device)
    tc = torch.cat([t[:, :1], (t[:, 1:].long() // s) * s], 1)
    return CoordIndex(tc, x.stride, check_duplicates=False).query_coords(x.coords) >= 0


# --- pooling ------------------------------------------------------------------------------------
def global_avg_pool(x: SparseTensor) -> torch.Tensor:
    """(B,C) per-sample mean of the features (0 for a sample without sites)."""
    b = x.coords[:, 0]
    bs = x.batch_size
    sums = x.feats.new_zeros((bs, x.feats.shape[1])).index_add(0, b, x.feats)
    counts = torch.bincount(b, minlength=bs).clamp_(min=1).to(x.feats.dtype)
    return sums / counts[:, None]


def broadcast_mul(x: SparseTensor, s: torch.Tensor) -> SparseTensor:
    """Multiply each site's features by its sample's row of ``s`` (B,C)."""
    if s.dim() != 2 or s.shape[1] != x.feats.shape[1]:
        raise ValueError(f"broadcast_mul: expected (B,{x.feats.shape[1]}) scales, got {tuple(s.shape)}")
    return x.replace(x.feats * s.index_select(0, x.coords[:, 0]))
