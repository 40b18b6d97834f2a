"""Execution plans of the table backend: which offsets of a map go into the GEMM, its padded gather
index and chunks, the pair lists of the sparsely filled offsets, and the offset-grouped plan of a
transposed conv onto a target. Built once per map, settings and channels (inside kernel-map building:
on CPU they read per-offset counts back to the host) and cached on the map."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import kmap as _km
from .settings import TableSettings


@dataclass(eq=False)
class Plan:
    rows: int  # output rows of the table
    src: int  # rows of the tensor the table indexes (its padded copy has the zero row first, then these)
    k_vol: int
    dense_ks: torch.Tensor | None  # offsets in the GEMM, None = all K in order
    kd: int
    index: torch.Tensor | None  # (rows * kd,) padded gather index, row-major
    chunk_bytes: int
    pairs: list  # [Pairs]: the sparsely filled offsets, in groups of similar length
    identity: int | None = None  # offset computed as one plain matmul (its column is arange)

    def chunks(self, row_bytes: int):
        """[(start, end, gather index of rows start..end)] for columns of ``row_bytes`` per offset and row."""
        step = self.rows if self.chunk_bytes <= 0 else max(1, self.chunk_bytes // max(1, self.kd * row_bytes))
        if step >= self.rows:
            return [(0, self.rows, self.index)]
        return [(s, min(self.rows, s + step), self.index[s * self.kd:min(self.rows, s + step) * self.kd])
                for s in range(0, self.rows, step)]


@dataclass(eq=False)
class Pairs:
    """The pairs of S sparsely filled offsets of similar length, padded to the longest one: (S * longest,)
    gather rows of the padded input (padding reads its zero row 0) and output rows (padding adds that zero to row 0, which
    leaves it as it is), so that all S run as one gather, one batched matmul and one ``index_add_``."""

    ks: torch.Tensor  # (S,) offsets
    longest: int
    # [(src, dst, length)]: pieces of `length` pairs per offset (large maps: a few MB per piece; fresh
    # allocations beyond that cost page faults), src/dst (S * length,) rows of the padded input (its
    # zero row 0 where padded) and output rows (0 where padded)
    pieces: list


def group_pairs(table: torch.Tensor, groups: list, counts: list, piece_bytes: int, row_bytes: int) -> list:
    """[Pairs] of every group of sparse offsets (each group a sorted list), found in one pass over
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
        out.append(Pairs(_km.const(tuple(g), dev), longest, pieces))
    return out


def offset_counts(table: torch.Tensor) -> list:
    """Neighbours per offset of a (rows, K) table: a ones-row GEMM over the 0/1 mask, 3x faster on CPU than
    an integer column sum (exact: float32 counts whole numbers up to 2^24 rows; beyond, the integer sum)."""
    mask = table >= 0
    if table.shape[0] >= 1 << 24 or table.shape[0] == 0:
        return mask.sum(0).tolist()
    ones = torch.ones((1, table.shape[0]), dtype=torch.float32, device=table.device)
    return [int(c) for c in ones.mm(mask.to(torch.float32)).view(-1).tolist()]


def make_plan(table: torch.Tensor, src: int, st: TableSettings, dense: tuple, sparse: tuple, counts, split: bool,
              identity: int | None = None, row_bytes: int = 128) -> Plan:
    """GEMM over the ``dense`` offsets, batched pairs for the ``sparse`` ones; ``split``: chunk the GEMM,
    and ``identity`` (an offset whose column is ``arange``, the submanifold centre) is a plain matmul."""
    rows, k_vol = table.shape
    with _km.building():
        if rows == 0:
            return Plan(0, src, k_vol, None, 0, None, st.chunk_bytes, [])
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
        pairs = group_pairs(table, [sorted(g) for g in groups], counts, piece, row_bytes) if groups else []
        kd = len(dense)
        dense_ks = index = None
        if kd:
            if dense != list(range(k_vol)):
                dense_ks = _km.const(tuple(dense), table.device)
                index = table.index_select(1, dense_ks).add_(1)  # a fresh copy: shifted in place
            else:
                index = table + 1
            index = index.reshape(-1)  # rows of the padded input: -1 (no neighbour) -> 0, its zero row
        return Plan(rows, src, k_vol, dense_ks, kd, index, st.chunk_bytes if split else 0, pairs, ident)


@dataclass(eq=False)
class ByOffset:
    """The fine rows of a kernel == stride map grouped by their offset k, padded to ``longest``:
    ``src`` (K * longest,) row of the padded input of each slot (coarse row + 1; 0, the zero row, where padded), ``pos``
    (n_fine,) slot of each fine row (a padded slot, which computes zero, for rows without a parent)."""

    src: torch.Tensor
    pos: torch.Tensor
    longest: int


def by_offset(kmap: _km.StridedMap, st: TableSettings, macs: int) -> "ByOffset | None":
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
        return ByOffset(src, pos, longest)
