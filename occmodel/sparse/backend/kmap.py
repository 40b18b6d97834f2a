"""Coordinate indexing and typed kernel maps.

A kernel map is an *output-stationary neighbour table*: ``table[o, k]`` is the input row that kernel
offset k brings to output row o, or -1 where there is none. Two kinds cover every layer here:

- :class:`SubmMap` (submanifold conv, output rows = input rows): ``table`` (N, K). It is symmetric,
  ``table[table[o, k], K-1-k] == o``, so the backward pass runs the forward's own kernel on the same
  table with flipped, transposed weights: no scatter of its own (where the forward runs sparsely filled
  offsets as pairs with ``index_add_``, so does the backward, on the mirrored offsets).
- :class:`StridedMap` (kernel == stride: downsampling, and the transposed convs that undo it): every
  fine row has at most one coarse parent. ``children`` (n_coarse, K) is the table of the downsampling
  (fine row of child k, -1 if absent) and ``slot`` (n_fine,) is ``parent * K + k`` (-1: no parent).
  A downsampling reads ``children``; the transposed conv back onto the same fine set reads ``slot``
  (one GEMM + one row pick), so both directions share one cached map.

An offset connects each input to at most one output and each output to at most one input, so no
write ever lands twice on a row: the convolutions are deterministic with any number of threads.

Everything that derives coordinates or maps runs inside :func:`building`: the only place where the
engine reads values back to the host (the size of a new coordinate set). The layers' arithmetic
outside it is free of host syncs (tests count them).

Coordinates are looked up through :class:`CoordIndex`, which packs (batch, cell) into one int64 key
inside the (padded) bounding box of a coordinate set and then either
- scatters row numbers into a dense lookup table (bounded grids such as 200x200x16: one gather per query), or
- sorts the keys and uses ``searchsorted`` (huge or unbounded boxes, where a table would not fit).
The choice is made by bounding-box volume (:func:`use_lut`).
"""

from __future__ import annotations

import itertools
import threading
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

# A table costs 8 bytes per cell of the bounding box; beyond this many cells we sort instead.
LUT_MAX_ENTRIES = 1 << 25
# ... and a table much bigger than the set itself wastes time on the fill, so sort then too.
LUT_MAX_PER_POINT = 64
KEY_LIMIT = 1 << 62


_STATE = threading.local()


@contextmanager
def building():
    """Mark coordinate / kernel-map work (re-entrant). Host syncs are expected in here only: new
    coordinate sets have data-dependent sizes. On CUDA ``torch.cuda.set_sync_debug_mode`` is suspended
    inside, so that a sync anywhere else in a forward pass is reported.

    The debug mode is read only once CUDA is initialised in this process: setting it initialises
    CUDA, so before that it is off, and reading it would create a CUDA context (on GPU 0, which a
    GPU in exclusive mode refuses) in runs that never touch a GPU."""
    depth = getattr(_STATE, "depth", 0)
    mode = 0
    if depth == 0 and torch.cuda.is_initialized():
        mode = torch.cuda.get_sync_debug_mode()
        if mode:
            torch.cuda.set_sync_debug_mode(0)
    _STATE.depth = depth + 1  # after the probe: if it raises, no depth is left behind
    try:
        yield
    finally:
        _STATE.depth = depth
        if mode:
            torch.cuda.set_sync_debug_mode(mode)


def _read(table: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """``table[keys]`` for a 1-D table: ``index_select`` (1-D keys) and ``take`` are 2-5x faster than
    advanced indexing on CPU, in one dispatch each."""
    return table.index_select(0, keys) if keys.dim() == 1 else torch.take(table, keys)


def is_building() -> bool:
    return getattr(_STATE, "depth", 0) > 0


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


# Small constants by (values, device), least recently used first. Bounded: plans put their offset lists
# here, and over a long run (training, many scenes) the distinct lists keep coming.
CONST_MAX = 1024
_CONST: "OrderedDict[tuple, torch.Tensor]" = OrderedDict()
_CONST_LOCK = threading.Lock()


def const(values: tuple, device) -> torch.Tensor:
    """A small constant long tensor, made once per device (saves an upload and a few dispatches per use)."""
    key = (values, str(device))
    with _CONST_LOCK:
        t = _CONST.get(key)
        if t is not None:
            _CONST.move_to_end(key)
            return t
    t = torch.tensor(values, dtype=torch.long, device=device)
    with _CONST_LOCK:
        _CONST[key] = t
        while len(_CONST) > CONST_MAX:
            _CONST.popitem(last=False)
    return t


def kernel_offset_list(kernel: tuple[int, int, int], centered: bool) -> list[tuple[int, int, int]]:
    """Offsets, x slowest and z fastest (the row-major order of a dense (kx,ky,kz) kernel).

    ``centered``: offsets run -r..r (odd submanifold kernels); otherwise 0..k-1 (strided kernels)."""
    ranges = [range(-(k // 2), k // 2 + 1) if centered else range(k) for k in kernel]
    return list(itertools.product(*ranges))


def kernel_offsets(kernel: tuple[int, int, int], centered: bool, device) -> torch.Tensor:
    """(K,3) long offsets in :func:`kernel_offset_list` order."""
    return const(tuple(kernel_offset_list(kernel, centered)), device).reshape(-1, 3)


class CoordIndex:
    """Finds rows of one coordinate set (N,4) [batch, x, y, z] at tensor stride ``stride``.

    Cells are ``coords[:, 1:] // stride``. The bounding box is padded by ``pad`` cells per axis so that
    a neighbour ``cell + d`` with ``|d| <= pad`` of a member is still inside the box; its key is then
    simply ``key + delta(d)`` (no bounds test, no wrap-around). Building it reads the box back to the
    host once (one small copy).
    """

    def __init__(self, coords: torch.Tensor, stride, pad=(0, 0, 0), check_duplicates: bool = True, _parts=None,
                 _fill: bool = True):
        dev = coords.device
        n = coords.shape[0]
        self.n = n
        stride = tuple(stride)
        self.stride4 = None if stride == (1, 1, 1) else const((1, *stride), dev)
        if _parts is not None:  # (keys, lut, lo4, hi4) of a set found by another index (see unique_rows)
            self.keys, self.lut, lo, hi = _parts
            self._box(lo, hi)
            self._check = False
            return
        bc = self._cells(coords)
        if n == 0:
            lo, hi = [0, 0, 0, 0], [0, 0, 0, 0]
        else:
            mn, mx = torch.aminmax(bc, dim=0)
            box = torch.cat([mn, mx]).tolist()
            lo, hi = box[:4], box[4:]
        lo = [lo[0]] + [v - p for v, p in zip(lo[1:], pad)]
        hi = [hi[0]] + [v + p for v, p in zip(hi[1:], pad)]
        self._box(lo, hi)
        self.keys = self._pack(bc)
        self.lut = None
        self._check = check_duplicates
        if not _fill:  # keys and box only (the caller fills a table of its own)
            return
        if use_lut(self.volume, n):
            self.lut = torch.full((self.volume,), -1, dtype=torch.long, device=dev)
            self.lut.index_copy_(0, self.keys, torch.arange(n, dtype=torch.long, device=dev))
        else:
            self.sorted_keys, self.perm = torch.sort(self.keys)

    @property
    def has_duplicates(self) -> bool:
        """Whether two rows share a cell (checked on first use, and only if the index was built to check)."""
        if not self._check:
            return False
        self._check = False
        with building():
            if self.lut is not None:
                # with duplicate keys only one of the rows wins the write, so the others read back a different row
                rows = torch.arange(self.n, dtype=torch.long, device=self.keys.device)
                self._dup = bool(self.n) and bool((_read(self.lut, self.keys) != rows).any())
            else:
                self._dup = self.n > 1 and bool((self.sorted_keys[1:] == self.sorted_keys[:-1]).any())
        return self._dup

    def _box(self, lo: list, hi: list) -> None:
        ext = [h - l + 1 for l, h in zip(lo, hi)]
        volume = ext[0] * ext[1] * ext[2] * ext[3]
        if volume >= KEY_LIMIT:
            raise ValueError(
                f"coordinates span a box of {volume} cells, too large to index; keep coordinates within +-2^19 per axis"
            )
        self.lo4, self.hi4 = lo, hi
        self.mult4 = [ext[1] * ext[2] * ext[3], ext[2] * ext[3], ext[3], 1]
        self.volume = volume
        self._base = sum(l * m for l, m in zip(lo, self.mult4))

    def _cells(self, coords: torch.Tensor) -> torch.Tensor:
        """(M,4) [batch, cell x, y, z]."""
        return coords if self.stride4 is None else coords.div(self.stride4, rounding_mode="floor")

    def _pack(self, bc: torch.Tensor) -> torch.Tensor:
        return (bc * const(tuple(self.mult4), bc.device)).sum(1) - self._base

    def delta(self, offset) -> int:
        """Key difference of a cell offset (valid for queries that stay inside the padded box)."""
        return offset[0] * self.mult4[1] + offset[1] * self.mult4[2] + offset[2]

    def unique_rows(self) -> tuple[torch.Tensor, torch.Tensor, "torch.Tensor | None"]:
        """(first row of each distinct key, in key order; each row's rank among the distinct keys;
        on the table path, the lookup table of the distinct set over this index's box, else None;
        :meth:`distinct_index` turns it into the distinct set's index).

        Meant for sets WITH repeated keys (e.g. parents of a downsampling); the table path needs no sort."""
        dev = self.keys.device
        rows = torch.arange(self.n, device=dev)
        uniq_lut = None
        if self.lut is not None:
            occ = torch.zeros(self.volume, dtype=torch.long, device=dev)
            occ[self.keys] = 1
            rank = occ.cumsum(0).sub_(1)
            inv = rank[self.keys]
            n_uniq = int(rank[-1]) + 1 if self.volume else 0
            uniq_lut = rank.masked_fill_(occ == 0, -1)
        else:
            _, inv = torch.unique(self.keys, return_inverse=True)
            n_uniq = int(inv.max()) + 1 if self.n else 0
        first = torch.full((n_uniq,), self.n, dtype=torch.long, device=dev)
        first.scatter_reduce_(0, inv, rows, reduce="amin")
        return first, inv, uniq_lut

    def distinct_index(self, coords: torch.Tensor, stride, first: torch.Tensor, lut: torch.Tensor) -> "CoordIndex":
        """The index of the distinct set ``coords`` (= rows ``first`` of this set, at ``stride`` whose cells are
        this index's cells) from :meth:`unique_rows`'s table, in this index's box: no new lookup table."""
        return CoordIndex(coords, stride, _parts=(self.keys.index_select(0, first), lut, self.lo4, self.hi4))

    def query_keys(self, keys: torch.Tensor) -> torch.Tensor:
        """Rows of in-box keys, -1 where absent."""
        if self.lut is not None:
            return _read(self.lut, keys)
        if self.n == 0:
            return torch.full_like(keys, -1)
        pos = torch.searchsorted(self.sorted_keys, keys).clamp_(max=self.n - 1)
        found = self.sorted_keys[pos] == keys
        return torch.where(found, self.perm[pos], -1)

    def query_cells(self, bc: torch.Tensor) -> torch.Tensor:
        """Rows of arbitrary (M,4) [batch, cell] queries, -1 where absent (out-of-box queries included)."""
        lo, hi = const(tuple(self.lo4), bc.device), const(tuple(self.hi4), bc.device)
        inside = ((bc >= lo) & (bc <= hi)).all(1)
        # clamped into the box, an outside query reads some row that `inside` then discards (no host sync)
        return torch.where(inside, self.query_keys(self._pack(torch.maximum(torch.minimum(bc, hi), lo))), -1)

    def query(self, b: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Rows of (batch (M,), cells (M,3)) queries, -1 where absent."""
        return self.query_cells(torch.cat([b[:, None], cells], 1))

    def query_coords(self, coords: torch.Tensor) -> torch.Tensor:
        """Rows of (M,4) finest-grid coordinates (must be multiples of the index's stride)."""
        return self.query_cells(self._cells(coords))


def union(a: torch.Tensor, b: torch.Tensor, stride, pad) -> tuple[torch.Tensor, torch.Tensor, CoordIndex | None]:
    """Union of two coordinate sets (each without duplicates): (coords = a's rows, then b's rows that a
    lacks, in b's order; the union row of each b row; the union's index padded by ``pad``, or None).

    On the table path one lookup table over both sets' box gives all three (b's rows are written
    first, then a's overwrite the shared cells); otherwise b is looked up in an index of a."""
    na = a.shape[0]
    both = CoordIndex(torch.cat([a, b]), stride, pad, check_duplicates=False, _fill=False)
    if not use_lut(both.volume, both.n):
        rows = CoordIndex(a, stride, pad, check_duplicates=False).query_coords(b)
        new = (rows < 0).nonzero().squeeze(1)
        if new.numel() == 0:
            return a, rows, None
        rows = rows.index_put((new,), na + torch.arange(new.numel(), device=a.device))
        return torch.cat([a, b.index_select(0, new)]), rows, None
    dev = a.device
    ka, kb = both.keys[:na], both.keys[na:]
    lut = torch.full((both.volume,), -1, dtype=torch.long, device=dev)
    lut[kb] = torch.arange(na, na + kb.shape[0], device=dev)
    lut[ka] = torch.arange(na, device=dev)
    new = (_read(lut, kb) >= na).nonzero().squeeze(1)
    n_new = new.numel()
    if n_new:
        kb_new = kb.index_select(0, new)
        lut[kb_new] = torch.arange(na, na + n_new, device=dev)
        coords = torch.cat([a, b.index_select(0, new)])
        keys = torch.cat([ka, kb_new])
    else:
        coords, keys = a, ka
    return coords, _read(lut, kb), CoordIndex(coords, stride, _parts=(keys, lut, both.lo4, both.hi4))


def dilate_coords(coords: torch.Tensor, stride, bounds, pad) -> tuple[torch.Tensor, CoordIndex | None]:
    """``coords`` plus every 3x3x3 neighbour site (at ``stride``) that it lacks, the new sites in key
    order (batch, x, y, z), inside [0, bounds) when ``bounds`` (finest units) is given; and on the
    table path the result's index padded by ``pad`` (None otherwise)."""
    with building():
        dev = coords.device
        n = coords.shape[0]
        offs = tuple((0, i * stride[0], j * stride[1], k * stride[2]) for i, j, k in kernel_offset_list((3, 3, 3), True))
        cand = (coords[:, None, :] + const(offs, dev)).reshape(-1, 4)
        if bounds is not None:
            c = cand[:, 1:]
            cand = cand[((c >= 0) & (c < const(tuple(bounds), dev))).all(1)]
        both = CoordIndex(torch.cat([coords, cand]), stride, pad, check_duplicates=False, _fill=False)
        if not use_lut(both.volume, both.n):
            first, _, _ = CoordIndex(cand, stride, check_duplicates=False).unique_rows()
            cand = cand.index_select(0, first)
            new = cand[CoordIndex(coords, stride, check_duplicates=False).query_coords(cand) < 0]
            return torch.cat([coords, new]), None
        ka = both.keys[:n]
        occ = torch.zeros(both.volume, dtype=torch.bool, device=dev)
        occ[both.keys[n:]] = True
        occ[ka] = False
        new_keys = occ.nonzero().squeeze(1)  # sorted: key order
        m = new_keys.shape[0]
        lut = torch.full((both.volume,), -1, dtype=torch.long, device=dev)
        lut[ka] = torch.arange(n, device=dev)
        lut[new_keys] = torch.arange(n, n + m, device=dev)
        ext = tuple(h - l + 1 for l, h in zip(both.lo4, both.hi4))
        # unpack keys: digit i of key in the mixed radix ext is cell_i - lo_i
        cells = new_keys[:, None].div(const(tuple(both.mult4), dev), rounding_mode="floor") % const(ext, dev)
        new = cells.add_(const(tuple(both.lo4), dev)).mul_(const((1, *stride), dev))
        out = torch.cat([coords, new])
        return out, CoordIndex(out, stride, _parts=(torch.cat([ka, new_keys]), lut, both.lo4, both.hi4))


@dataclass(eq=False)
class SubmMap:
    """Submanifold kernel map: ``table`` (N, K) long, input row of offset k for output row o, -1 if none.
    Output rows are the input rows; ``center`` is the identity offset (``table[:, center] == arange``)."""

    table: torch.Tensor
    kernel: tuple[int, int, int]
    plans: dict = field(default_factory=dict, repr=False)  # per-backend execution plans (see backend)

    @property
    def n_in(self) -> int:
        return self.table.shape[0]

    n_out = n_in

    @property
    def kernel_volume(self) -> int:
        return self.table.shape[1]

    @property
    def center(self) -> int:
        return self.kernel_volume // 2

    @property
    def num_pairs(self) -> int:
        with building():
            return int((self.table >= 0).sum())


@dataclass(eq=False)
class StridedMap:
    """Kernel map of a kernel == stride conv between a fine and a coarse coordinate set.

    ``children`` (n_coarse, K): fine row of child k of coarse row p, -1 if absent.
    ``slot`` (n_fine,): ``p * K + k`` of the fine row's parent p, -1 if it has none (transpose targets).
    ``generative``: every child of every coarse row exists and fine row i*K+k is child k of row i
    (then ``children`` and ``slot`` are the identity, and a backend may skip them)."""

    children: torch.Tensor
    slot: torch.Tensor
    generative: bool = False
    complete: bool = False  # every fine row has a parent (downsampling, generative)
    plans: dict = field(default_factory=dict, repr=False)
    coarse_index: "CoordIndex | None" = field(default=None, repr=False)

    @property
    def n_coarse(self) -> int:
        return self.children.shape[0]

    @property
    def n_fine(self) -> int:
        return self.slot.shape[0]

    @property
    def kernel_volume(self) -> int:
        return self.children.shape[1]

    @property
    def num_pairs(self) -> int:
        with building():
            return int((self.slot >= 0).sum())


def build_subm(index: CoordIndex, kernel: tuple[int, int, int]) -> SubmMap:
    """Submanifold table: output row o reads input row j where cell_j = cell_o + d (d centred), found
    for all K offsets in one lookup. No host sync (the index is built already)."""
    offs = kernel_offset_list(kernel, centered=True)
    dev = index.keys.device
    if index.n == 0:
        return SubmMap(torch.zeros((0, len(offs)), dtype=torch.long, device=dev), kernel)
    deltas = torch.tensor([index.delta(d) for d in offs], dtype=torch.long, device=dev)
    return SubmMap(index.query_keys(index.keys[:, None] + deltas), kernel)


def _children_table(slot: torch.Tensor, n_coarse: int, k_vol: int) -> torch.Tensor:
    """Invert ``slot`` (fine row -> p*K+k or -1) into the (n_coarse, K) children table without a host sync
    (rows without a parent write into one spare entry past the end)."""
    total = n_coarse * k_vol
    table = torch.full((total + 1,), -1, dtype=torch.long, device=slot.device)
    rows = torch.arange(slot.shape[0], device=slot.device)
    table.index_put_((torch.where(slot >= 0, slot, total),), rows)
    return table[:total].view(n_coarse, k_vol)


def downsample_coords(coords: torch.Tensor, in_stride, conv_stride, pad=None):
    """Output coords floor(c / S) * S with S = in_stride * conv_stride, plus per input its output row
    and its offset index inside the (non-overlapping) kernel. Output rows are sorted by key.
    With ``pad``, also the output set's lookup index padded by ``pad`` (None on the sort path)."""
    dev = coords.device
    n = coords.shape[0]
    big = tuple(a * b for a, b in zip(in_stride, conv_stride))
    if n == 0:
        return coords.new_zeros((0, 4)), coords.new_zeros(0), coords.new_zeros(0), None
    # parent (batch, coarse cell) and the child's local offset inside its parent, (kx, ky, kz) row-major
    parent = coords.div(const((1, *big), dev), rounding_mode="floor")
    local = (coords - parent * const((1, *big), dev)).div(const((1, *in_stride), dev), rounding_mode="floor")
    off_idx = (local * const((0, conv_stride[1] * conv_stride[2], conv_stride[2], 1), dev)).sum(1)
    pidx = CoordIndex(parent, (1, 1, 1), pad or (0, 0, 0), check_duplicates=False)
    first, inv, uniq_lut = pidx.unique_rows()
    out_coords = coords.index_select(0, first).div_(const((1, *big), dev), rounding_mode="floor").mul_(
        const((1, *big), dev))
    out_index = None
    if pad is not None and uniq_lut is not None:
        out_index = pidx.distinct_index(out_coords, big, first, uniq_lut)
    return out_coords, inv, off_idx, out_index


def build_down(coords: torch.Tensor, in_stride, conv_stride, pad=None) -> tuple[torch.Tensor, StridedMap]:
    """(coarse coords, map) of a kernel == stride downsampling; fine = ``coords``. With ``pad`` the map
    carries the coarse set's lookup index (``coarse_index``), a by-product of finding the coarse set."""
    with building():
        out_coords, inv, off_idx, out_index = downsample_coords(coords, in_stride, conv_stride, pad)
        k_vol = conv_stride[0] * conv_stride[1] * conv_stride[2]
        slot = inv * k_vol + off_idx
        kmap = StridedMap(_children_table(slot, out_coords.shape[0], k_vol), slot, complete=True)
        kmap.coarse_index = out_index
        return out_coords, kmap


def children_coords(coords: torch.Tensor, out_stride, conv_stride) -> torch.Tensor:
    """(N*K,4) children of every input site, row i*K+k = child k (offset order of kernel_offsets)."""
    offs = [(0, i * out_stride[0], j * out_stride[1], k * out_stride[2])
            for i, j, k in kernel_offset_list(conv_stride, centered=False)]
    return (coords[:, None, :] + const(tuple(offs), coords.device)).reshape(-1, 4)


def build_generative(coords: torch.Tensor, out_stride, conv_stride) -> tuple[torch.Tensor, StridedMap]:
    """(all children coords, map): coarse = ``coords``, fine row i*K+k = child k of row i."""
    with building():
        out = children_coords(coords, out_stride, conv_stride)
        k_vol = conv_stride[0] * conv_stride[1] * conv_stride[2]
        rows = torch.arange(out.shape[0], device=coords.device)
        return out, StridedMap(rows.view(coords.shape[0], k_vol), rows, generative=True, complete=True)


def build_transpose(index: CoordIndex, target: torch.Tensor, in_stride, out_stride, conv_stride) -> StridedMap:
    """Transposed conv (kernel == stride) from the coarse set of ``index`` onto ``target`` (M,4) at
    ``out_stride``: each target reads its parent floor(t / in_stride) (if present) through offset
    (t - parent) / out_stride. (When ``target`` is the fine side of a cached downsampling, the layers
    reuse that map instead of calling this.)"""
    with building():
        dev = target.device
        k_vol = conv_stride[0] * conv_stride[1] * conv_stride[2]
        pcell = target.div(const((1, *in_stride), dev), rounding_mode="floor")  # [batch, parent cell]
        local = (target - pcell * const((1, *in_stride), dev)).div(const((1, *out_stride), dev), rounding_mode="floor")
        off_idx = (local * const((0, conv_stride[1] * conv_stride[2], conv_stride[2], 1), dev)).sum(1)
        parent = index.query_cells(pcell)
        slot = torch.where(parent >= 0, parent * k_vol + off_idx, -1)
        return StridedMap(_children_table(slot, index.n, k_vol), slot)


def contains(targets: torch.Tensor, stride, queries: torch.Tensor) -> torch.Tensor:
    """(M,) bool: which ``queries`` (M,4, multiples of ``stride``) exist among ``targets`` (T,4, finest-grid
    units) coarsened to ``stride`` by floor division per axis (duplicates after coarsening are fine)."""
    with building():
        s = torch.tensor(tuple(stride), device=targets.device)
        tc = torch.cat([targets[:, :1], (targets[:, 1:].long() // s) * s], 1)
        return CoordIndex(tc, stride, check_duplicates=False).query_coords(queries) >= 0


@dataclass(eq=False)
class BatchSegments:
    """The rows of a coordinate set by sample, in an order fixed by the coordinates alone (key order:
    batch, then x, y, z), so that a per-sample reduction does not depend on the rows' order.

    ``order`` (N,): row at each position (None: the rows are in that order already); ``bounds``
    [(start, end)] per sample; ``inverse_counts`` (B, 1) float64, 1 / sites per sample (1 if empty)."""

    order: "torch.Tensor | None"
    bounds: list
    inverse_counts: torch.Tensor


def batch_segments(index: CoordIndex, batch: torch.Tensor, batch_size: int) -> BatchSegments:
    """Segments of the set of ``index`` (``batch`` (N,): its rows' batch indices). Its keys are unique
    and pack the batch index as their most significant digit."""
    with building():
        counts = torch.bincount(batch, minlength=batch_size)
        order = None
        if index.n > 1:
            # the sort path's index holds this order already
            order = index.perm if index.lut is None and hasattr(index, "perm") else torch.sort(index.keys)[1]
            if bool((order == torch.arange(index.n, device=order.device)).all()):
                order = None
        ends = counts.cumsum(0).tolist()
        bounds = [(e - c, e) for e, c in zip(ends, counts.tolist())]
        return BatchSegments(order, bounds, 1.0 / counts.clamp(min=1).to(torch.float64)[:, None])
