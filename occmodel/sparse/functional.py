"""Functions on sparse tensors: convolutions, conversions, unions, pooling.

Layering (as in torchsparse): ``nn`` modules call these functions; these handle coordinates, the
kernel-map cache and biases, and reach arithmetic only through the backend
(:mod:`occmodel.sparse.backend`: typed kernel-map builders + differentiable kernels).

Weights of every convolution are stored (K, Cin, Cout), K running over kernel offsets with x slowest
and z fastest (:func:`occmodel.sparse.backend.kmap.kernel_offsets`); the modules in ``nn`` convert them to the
layout of torch.nn.functional.conv3d / conv_transpose3d with ``dense_weight()``.

Determinism: inside one kernel offset every output row receives at most one input row (and every input
row feeds at most one output row), so no write lands twice on a row and the offsets are accumulated in
a fixed order; results do not depend on the thread count (see tests).
"""

from __future__ import annotations

import torch

from .backend import get_backend
from .backend.kmap import as_stride, building
from .tensor import INDEX_PAD, SparseTensor

__all__ = [
    "subm_conv3d",
    "conv3d",
    "generative_conv_transpose3d",
    "conv_transpose3d",
    "from_dense",
    "add",
    "cat",
    "dilate",
    "broadcast_mul",
    "global_avg_pool",
    "prune",
    "target_lookup",
]


# --- convolutions on SparseTensors --------------------------------------------------------------
def _add_bias(out: torch.Tensor, bias):
    return get_backend().add_bias(out, bias)


def _check_weight(x: SparseTensor, weight: torch.Tensor, k_vol: int) -> None:
    if weight.dim() != 3 or weight.shape[0] != k_vol or weight.shape[1] != x.feats.shape[1]:
        raise ValueError(f"weight must be (K={k_vol}, Cin={x.feats.shape[1]}, Cout), got {tuple(weight.shape)}")


def subm_conv3d(x: SparseTensor, weight, bias=None, kernel_size=3) -> SparseTensor:
    """Submanifold conv: output sites = input sites, odd kernel centred on each site."""
    kernel = as_stride(kernel_size, "kernel_size")
    if any(k % 2 == 0 for k in kernel):
        raise ValueError(f"submanifold kernels must be odd on every axis, got {kernel}")
    _check_weight(x, weight, kernel[0] * kernel[1] * kernel[2])
    if kernel == (1, 1, 1):  # no neighbours: one matmul
        return x.replace(_add_bias(get_backend().pointwise(x.feats, weight[0]), bias))
    be, cache = get_backend(), x.cache
    pad = tuple(max(p, k // 2) for p, k in zip(INDEX_PAD, kernel))
    kmap = cache.get(
        "subm",
        (cache.key_of(x.coords), x.stride, kernel),
        lambda: be.subm_map(cache.index(x.coords, x.stride, pad), kernel),
    )
    return x.replace(_add_bias(be.subm_conv(x.feats, weight, kmap), bias))


def conv3d(x: SparseTensor, weight, bias=None, stride=2) -> SparseTensor:
    """Strided conv with kernel == stride (non-overlapping): output site floor(c / S) * S, S = x.stride * stride.

    The map is also cached as the map of the transposed conv from the output back onto ``x``'s sites."""
    st = as_stride(stride)
    _check_weight(x, weight, st[0] * st[1] * st[2])
    be, cache = get_backend(), x.cache
    key = (cache.key_of(x.coords), x.stride, st)

    def build():
        out_coords, kmap = be.down_map(x.coords, x.stride, st, INDEX_PAD)
        out_stride = _coarser(x.stride, st)
        cache.put("transpose", (cache.key_of(out_coords), cache.key_of(x.coords), out_stride, st), kmap)
        if kmap.coarse_index is not None:  # the next submanifold conv's index, found on the way
            cache.put("index", (cache.key_of(out_coords), out_stride, INDEX_PAD), kmap.coarse_index)
        return out_coords, kmap

    out_coords, kmap = cache.get("down", key, build)
    out = _add_bias(be.down_conv(x.feats, weight, kmap), bias)
    return x.derive(out_coords, out, _coarser(x.stride, st))


def _coarser(in_stride, st) -> tuple[int, int, int]:
    return tuple(a * b for a, b in zip(in_stride, st))


def _finer_stride(in_stride, st) -> tuple[int, int, int]:
    if any(a % b for a, b in zip(in_stride, st)):
        raise ValueError(f"cannot upsample tensor stride {in_stride} by {st}: the stride must divide it on every axis")
    return tuple(a // b for a, b in zip(in_stride, st))


def generative_conv_transpose3d(x: SparseTensor, weight, bias=None, stride=2) -> SparseTensor:
    """Transposed conv (kernel == stride) creating ALL children of every input site.

    Output row i*K + k is child k (offset order x slowest) of input row i."""
    st = as_stride(stride)
    out_stride = _finer_stride(x.stride, st)
    _check_weight(x, weight, st[0] * st[1] * st[2])
    be, cache = get_backend(), x.cache
    out_coords, kmap = cache.get(
        "generative",
        (cache.key_of(x.coords), x.stride, st),
        lambda: be.generative_map(x.coords, out_stride, st),
    )
    out = _add_bias(be.up_conv(x.feats, weight, kmap), bias)
    return x.derive(out_coords, out, out_stride)


def conv_transpose3d(x: SparseTensor, target, weight, bias=None, stride=2) -> SparseTensor:
    """Transposed conv (kernel == stride) onto an existing finer coordinate set ``target``
    (SparseTensor or (M,4) coords at stride x.stride / stride); targets without a parent get 0 (+ bias).
    When ``x``'s sites came from downsampling ``target``'s, that cached map is reused."""
    st = as_stride(stride)
    out_stride = _finer_stride(x.stride, st)
    _check_weight(x, weight, st[0] * st[1] * st[2])
    if isinstance(target, SparseTensor):
        if target.stride != out_stride:
            raise ValueError(f"target has stride {target.stride} but this layer outputs stride {out_stride}")
        tcoords = target.coords
    else:
        tcoords = torch.as_tensor(target, device=x.coords.device)
        if tcoords.dim() != 2 or tcoords.shape[1] != 4 or tcoords.dtype != torch.long:
            raise ValueError(f"target coords must be (M,4) torch.long, got {tuple(tcoords.shape)} {tcoords.dtype}")
        s = torch.tensor(out_stride, device=tcoords.device)
        with building():
            bad = tcoords.shape[0] and bool((tcoords[:, 1:] % s != 0).any())
        if bad:
            raise ValueError(f"target coords must be multiples of the output stride {out_stride}")
    be, cache = get_backend(), x.cache
    kmap = cache.get(
        "transpose",
        (cache.key_of(x.coords), cache.key_of(tcoords), x.stride, st),
        lambda: be.transpose_map(cache.index(x.coords, x.stride), tcoords, x.stride, out_stride, st),
    )
    out = _add_bias(be.up_conv(x.feats, weight, kmap), bias)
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
        coords, idx_b, index = get_backend().union(a.coords, b.coords, a.stride, INDEX_PAD)
        if index is not None:  # the next submanifold conv on the union needs exactly this index
            cache.put("index", (cache.key_of(coords), a.stride, INDEX_PAD), index)
        return coords, idx_b

    coords, idx_b = cache.get("union", (cache.key_of(a.coords), cache.key_of(b.coords), a.stride), build)
    out = get_backend().union_feats(a.feats, b.feats, idx_b, coords.shape[0])
    if coords is a.coords:
        return a.replace(out)
    bs = a._batch_size if a._batch_size is not None else b._batch_size
    return SparseTensor(coords, out, a.stride, cache, bs, _trusted=True)


def dilate(x: SparseTensor, bounds=None) -> SparseTensor:
    """``x`` plus every 3x3x3 neighbour site (at x's stride) with zero features; ``bounds`` (X,Y,Z) in
    finest-grid units keeps the new sites inside [0, bounds). x's rows come first, in x's order."""
    cache = x.cache

    def build():
        coords, index = get_backend().dilate(x.coords, x.stride, bounds, INDEX_PAD)
        if index is not None:  # the dilated set's own submanifold conv needs exactly this index
            cache.put("index", (cache.key_of(coords), x.stride, INDEX_PAD), index)
        return coords, coords.shape[0] - len(x)

    coords, n_new = cache.get("dilate", (cache.key_of(x.coords), x.stride, None if bounds is None else tuple(bounds)), build)
    if n_new == 0:
        return x.replace(x.feats)
    feats = torch.cat([x.feats, x.feats.new_zeros((n_new, x.feats.shape[1]))])
    return x.derive(coords, feats, x.stride)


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
    with building():
        differ = len(a) and bool((rows < 0).any())
    if differ:
        raise ValueError("cat: coordinate sets differ; use add() for a union")
    return a.replace(torch.cat([a.feats, b.feats.index_select(0, rows)], 1))


def prune(x: SparseTensor, keep: torch.Tensor) -> SparseTensor:
    """Rows where ``keep`` (N,) bool is True; gradients flow to the kept rows."""
    keep = torch.as_tensor(keep, device=x.coords.device)
    if keep.dtype != torch.bool or keep.shape != (len(x),):
        raise ValueError(f"keep must be a bool tensor of shape ({len(x)},), got {keep.dtype} {tuple(keep.shape)}")
    with building():  # the number of kept rows sizes the new coordinate set: a host read
        if bool(keep.all()):
            return x.replace(x.feats)
        idx = keep.nonzero().squeeze(1)
        coords = x.coords.index_select(0, idx)
    return x.derive(coords, x.feats.index_select(0, idx), x.stride)


def target_lookup(x: SparseTensor, target_coords: torch.Tensor) -> torch.Tensor:
    """(N,) bool: which rows of x exist in ``target_coords`` (M,4, finest-grid units) coarsened to
    x.stride by floor division per axis (duplicates after coarsening are fine)."""
    t = torch.as_tensor(target_coords, device=x.coords.device)
    if t.dim() != 2 or t.shape[1] != 4:
        raise ValueError(f"target_coords must be (M,4) [batch, x, y, z], got shape {tuple(t.shape)}")
    if len(x) == 0 or t.shape[0] == 0:
        return torch.zeros(len(x), dtype=torch.bool, device=x.coords.device)
    return get_backend().contains(t, x.stride, x.coords)


# --- pooling ------------------------------------------------------------------------------------
def global_avg_pool(x: SparseTensor) -> torch.Tensor:
    """(B,C) per-sample mean of the features (0 for a sample without sites).

    Deterministic on CPU and CUDA, and independent of the rows' order when B > 1: each sample's rows are
    summed in key order by one plain reduction (no scatter-add, whose CUDA atomics land in any order)."""
    bs = x.batch_size
    if bs == 1:  # one sample: a plain mean (the site count is known on the host)
        if not len(x):
            return x.feats.new_zeros((1, x.feats.shape[1]))
        return get_backend().mean(x.feats)
    be, cache = get_backend(), x.cache
    # once per coordinate set: its rows by sample in key order, and 1 / sites per sample
    seg = cache.get("segments", (cache.key_of(x.coords), x.stride, bs),
                    lambda: be.batch_segments(cache.index(x.coords, x.stride), x.coords[:, 0], bs))
    return be.segment_means(x.feats, seg)


def broadcast_mul(x: SparseTensor, s: torch.Tensor) -> SparseTensor:
    """Multiply each site's features by its sample's row of ``s`` (B,C)."""
    if s.dim() != 2 or s.shape[1] != x.feats.shape[1]:
        raise ValueError(f"broadcast_mul: expected (B,{x.feats.shape[1]}) scales, got {tuple(s.shape)}")
    return x.replace(get_backend().scale_rows(x.feats, s, x.coords[:, 0]))
