"""Coordinate indexing and kernel maps.

A *kernel map* lists, per kernel offset, the pairs (input row, output row) that the offset connects.
For every convolution in this package an offset connects each input to at most one output and each
output to at most one input, so the scatter of one offset never writes a row twice: that is what makes
the convolution deterministic with any number of threads.

Coordinates are looked up through :class:`CoordIndex`, which packs (batch, cell) into one int64 key
inside the (padded) bounding box of a coordinate set and then either
- scatters row numbers into a dense lookup table (bounded grids such as 200x200x16: one gather per query), or
- sorts the keys and uses ``searchsorted`` (huge or unbounded boxes, where a table would not fit).
The choice is made by bounding-box volume (:func:`use_lut`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch

# A table costs 8 bytes per cell of the bounding box; beyond this many cells we sort instead.
LUT_MAX_ENTRIES = 1 << 25
# ... and a table much bigger than the set itself wastes time on the fill, so sort then too.
LUT_MAX_PER_POINT = 64
KEY_LIMIT = 1 << 62


def use_lut(volume: int, n: int) -> bool:
    """True when a dense lookup table of ``volume`` cells is the better index for ``n`` points."""
    return volume <= LUT_MAX_ENTRIES and volume <= max(LUT_MAX_PER_POINT * n, 1 << 22)


def as_stride(stride, name: str = "stride") -> tuple[int, int, int]:
    """An int or 3 ints -> a tuple of 3 positive ints."""
    if isinstance(stride, int):
        stride = (stride,) * 3
    stride = tuple(int(s) for s in stride)
    if len(stride) != 3 or any(s < 1 for s in stride):
        raise ValueError(f"{name} must be a positive int or 3 positive ints, got {stride}")
    return stride


def kernel_offsets(kernel: tuple[int, int, int], centered: bool, device) -> torch.Tensor:
    """(K,3) long offsets, x slowest and z fastest (the row-major order of a dense (kx,ky,kz) kernel).

    ``centered``: offsets run -r..r (odd submanifold kernels); otherwise 0..k-1 (strided kernels).
    """
    ranges = [range(-(k // 2), k // 2 + 1) if centered else range(k) for k in kernel]
    return torch.tensor(list(itertools.product(*ranges)), dtype=torch.long, device=device).reshape(-1, 3)


class CoordIndex:
    """Finds rows of one coordinate set (N,4) [batch, x, y, z] at tensor stride ``stride``.

    Cells are ``coords[:, 1:] // stride``. The bounding box is padded by ``pad`` cells per axis so that
    a neighbour ``cell + d`` with ``|d| <= pad`` of a member is still inside the box; its key is then
    simply ``key + delta(d)`` (no bounds test, no wrap-around).
    """

    def __init__(self, coords: torch.Tensor, stride, pad=(0, 0, 0), check_duplicates: bool = True):
        dev = coords.device
        n = coords.shape[0]
        self.n = n
        self.stride_t = torch.tensor(stride, dtype=torch.long, device=dev)
        pad_t = torch.tensor(pad, dtype=torch.long, device=dev)
        cells = coords[:, 1:] // self.stride_t
        b = coords[:, 0]
        if n == 0:
            lo = -pad_t
            hi = pad_t.clone()
            b0, nb = 0, 1
        else:
            lo = cells.min(0).values - pad_t
            hi = cells.max(0).values + pad_t
            b0 = int(b.min())
            nb = int(b.max()) - b0 + 1
        ext = (hi - lo + 1).tolist()
        volume = nb * ext[0] * ext[1] * ext[2]
        if volume >= KEY_LIMIT:
            raise ValueError(
                f"coordinates span a box of {volume} cells, too large to index; keep coordinates within +-2^19 per axis"
            )
        self.lo, self.hi, self.b0, self.nb = lo, hi, b0, nb
        self.mult = torch.tensor([ext[1] * ext[2], ext[2], 1], dtype=torch.long, device=dev)
        self.bmult = ext[0] * ext[1] * ext[2]
        self.volume = volume
        self.keys = self._pack(b, cells)
        rows = torch.arange(n, dtype=torch.long, device=dev)
        self.lut = None
        if use_lut(volume, n):
            self.lut = torch.full((volume,), -1, dtype=torch.long, device=dev)
            self.lut[self.keys] = rows
            # with duplicate keys only one of the rows wins the write, so the others read back a different row
            self.has_duplicates = check_duplicates and bool(n) and bool((self.lut[self.keys] != rows).any())
        else:
            self.sorted_keys, self.perm = torch.sort(self.keys)
            self.has_duplicates = (
                check_duplicates and n > 1 and bool((self.sorted_keys[1:] == self.sorted_keys[:-1]).any())
            )

    def _pack(self, b: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        return (b - self.b0) * self.bmult + ((cells - self.lo) * self.mult).sum(1)

    def unique_rows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(first row of each distinct key, in key order; each row's rank among the distinct keys).

        Meant for sets WITH repeated keys (e.g. parents of a downsampling); the table path needs no sort."""
        rows = torch.arange(self.n, device=self.keys.device)
        if self.lut is not None:
            occ = torch.zeros(self.volume, dtype=torch.bool, device=self.keys.device)
            occ[self.keys] = True
            rank = occ.cumsum(0) - 1
            inv = rank[self.keys]
            n_uniq = int(rank[-1]) + 1 if self.volume else 0
        else:
            _, inv = torch.unique(self.keys, return_inverse=True)
            n_uniq = int(inv.max()) + 1 if self.n else 0
        first = torch.full((n_uniq,), self.n, dtype=torch.long, device=self.keys.device)
        first.scatter_reduce_(0, inv, rows, reduce="amin")
        return first, inv

    def delta(self, offset) -> int:
        """Key difference of a cell offset (valid for queries that stay inside the padded box)."""
        return int((torch.as_tensor(offset, dtype=torch.long, device=self.mult.device) * self.mult).sum())

    def query_keys(self, keys: torch.Tensor) -> torch.Tensor:
        """Rows of in-box keys, -1 where absent."""
        if self.lut is not None:
            return self.lut[keys]
        if self.n == 0:
            return torch.full_like(keys, -1)
        pos = torch.searchsorted(self.sorted_keys, keys).clamp_(max=self.n - 1)
        found = self.sorted_keys[pos] == keys
        return torch.where(found, self.perm[pos], torch.full_like(pos, -1))

    def query(self, b: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Rows of arbitrary (batch, cell) queries, -1 where absent (out-of-box queries included)."""
        inside = ((cells >= self.lo) & (cells <= self.hi)).all(1) & (b >= self.b0) & (b < self.b0 + self.nb)
        out = torch.full((b.shape[0],), -1, dtype=torch.long, device=b.device)
        sel = inside.nonzero().squeeze(1)
        if sel.numel():
            out[sel] = self.query_keys(self._pack(b[sel], cells[sel]))
        return out

    def query_coords(self, coords: torch.Tensor) -> torch.Tensor:
        """Rows of (M,4) finest-grid coordinates (must be multiples of the index's stride)."""
        return self.query(coords[:, 0], coords[:, 1:] // self.stride_t)


@dataclass
class KernelMap:
    """What a convolution needs besides features and weights.

    kind "pairs": ``pairs[k]`` is ``(in_idx, out_idx)`` for kernel offset k, or None when the offset
    connects nothing; ``identity`` is an offset whose pairs are (i, i) for every row (the centre of a
    submanifold kernel), computed as one plain matmul.
    kind "children": generative transposed conv; output row ``i * K + k`` is child k of input row i.
    """

    kind: str
    n_in: int
    n_out: int
    kernel_volume: int
    pairs: list = field(default_factory=list)
    identity: int | None = None

    @property
    def num_pairs(self) -> int:
        if self.kind == "children":
            return self.n_out
        n = sum(int(p[0].numel()) for p in self.pairs if p is not None)
        return n + (self.n_in if self.identity is not None else 0)


def _split_by_offset(off_idx: torch.Tensor, in_idx: torch.Tensor, out_idx: torch.Tensor, k_vol: int) -> list:
    """Group pairs by offset index with one stable sort (keeps the pair order within each offset)."""
    order = torch.argsort(off_idx, stable=True)
    counts = torch.bincount(off_idx, minlength=k_vol).tolist()
    ins = in_idx[order].split(counts)
    outs = out_idx[order].split(counts)
    return [(i, o) if c else None for i, o, c in zip(ins, outs, counts)]


def build_subm(index: CoordIndex, kernel: tuple[int, int, int]) -> KernelMap:
    """Submanifold kernel map: output row o reads input row j where cell_j = cell_o + d (d centred).

    Only half of the offsets are looked up: the pairs of -d are those of d with roles swapped.
    """
    n = index.n
    offs = kernel_offsets(kernel, centered=True, device=index.keys.device)
    k_vol = offs.shape[0]
    center = k_vol // 2
    pairs: list = [None] * k_vol
    if center == 0 or n == 0:
        return KernelMap("pairs", n, n, k_vol, pairs, identity=center)
    # all half-offsets in one lookup: (center, N) neighbour rows, -1 where absent
    deltas = (offs[:center] * index.mult).sum(1)
    nb = index.query_keys(index.keys[None, :] + deltas[:, None])
    k_idx, out_idx = (nb >= 0).nonzero(as_tuple=True)  # sorted by offset, then by output row
    in_idx = nb[k_idx, out_idx]
    counts = torch.bincount(k_idx, minlength=center).tolist()
    for k, i, o, c in zip(range(center), in_idx.split(counts), out_idx.split(counts), counts):
        if c:
            pairs[k] = (i, o)
            pairs[k_vol - 1 - k] = (o, i)
    return KernelMap("pairs", n, n, k_vol, pairs, identity=center)


def downsample_coords(coords: torch.Tensor, in_stride, conv_stride):
    """Output coords floor(c / S) * S with S = in_stride * conv_stride, plus per input its output row
    and its offset index inside the (non-overlapping) kernel. Output rows are sorted by key."""
    dev = coords.device
    s_in = torch.tensor(in_stride, dtype=torch.long, device=dev)
    st = torch.tensor(conv_stride, dtype=torch.long, device=dev)
    cells = coords[:, 1:] // s_in
    parent = cells // st
    local = cells - parent * st
    off_idx = (local * torch.tensor([conv_stride[1] * conv_stride[2], conv_stride[2], 1], device=dev)).sum(1)
    pc = torch.cat([coords[:, :1], parent], 1)
    if coords.shape[0] == 0:
        return coords.new_zeros((0, 4)), off_idx.new_zeros(0), off_idx
    first, inv = CoordIndex(pc, (1, 1, 1), check_duplicates=False).unique_rows()
    out_coords = pc[first]
    out_coords[:, 1:] *= s_in * st
    return out_coords, inv, off_idx


def build_down(coords: torch.Tensor, in_stride, conv_stride):
    """(out_coords, KernelMap) of a kernel == stride convolution."""
    out_coords, inv, off_idx = downsample_coords(coords, in_stride, conv_stride)
    k_vol = conv_stride[0] * conv_stride[1] * conv_stride[2]
    n = coords.shape[0]
    pairs = _split_by_offset(off_idx, torch.arange(n, device=coords.device), inv, k_vol) if n else [None] * k_vol
    return out_coords, KernelMap("pairs", n, out_coords.shape[0], k_vol, pairs)


def children_coords(coords: torch.Tensor, out_stride, conv_stride) -> torch.Tensor:
    """(N*K,4) children of every input site, row i*K+k = child k (offset order of kernel_offsets)."""
    offs = kernel_offsets(conv_stride, centered=False, device=coords.device)
    offs = offs * torch.tensor(out_stride, dtype=torch.long, device=coords.device)
    k_vol = offs.shape[0]
    ch = coords[:, None, :].expand(-1, k_vol, -1).clone()
    ch[:, :, 1:] += offs[None]
    return ch.reshape(-1, 4)


def build_generative(coords: torch.Tensor, out_stride, conv_stride):
    out = children_coords(coords, out_stride, conv_stride)
    k_vol = conv_stride[0] * conv_stride[1] * conv_stride[2]
    return out, KernelMap("children", coords.shape[0], out.shape[0], k_vol)


def build_transpose(index: CoordIndex, target: torch.Tensor, in_stride, out_stride, conv_stride) -> KernelMap:
    """Non-generative transposed conv onto ``target`` (M,4) at ``out_stride``: each target site reads
    its parent floor(t / in_stride) (if present) through offset (t - parent) / out_stride."""
    dev = target.device
    s_in = torch.tensor(in_stride, dtype=torch.long, device=dev)
    s_out = torch.tensor(out_stride, dtype=torch.long, device=dev)
    k_vol = conv_stride[0] * conv_stride[1] * conv_stride[2]
    m = target.shape[0]
    if m == 0:
        return KernelMap("pairs", index.n, 0, k_vol, [None] * k_vol)
    pcell = target[:, 1:] // s_in
    local = (target[:, 1:] - pcell * s_in) // s_out
    off_idx = (local * torch.tensor([conv_stride[1] * conv_stride[2], conv_stride[2], 1], device=dev)).sum(1)
    parent = index.query(target[:, 0], pcell)
    out_idx = (parent >= 0).nonzero().squeeze(1)
    pairs = _split_by_offset(off_idx[out_idx], parent[out_idx], out_idx, k_vol)
    return KernelMap("pairs", index.n, m, k_vol, pairs)
