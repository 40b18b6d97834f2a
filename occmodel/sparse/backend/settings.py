"""Settings of the table backend and the cost model that splits a map's offsets into GEMM columns and pairs."""

from __future__ import annotations

from dataclasses import dataclass

import torch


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
                              up_pick=True)


def pair_fill(st: TableSettings, cin: int, cout: int) -> float:
    """The fill below which an offset is cheaper as pairs than as GEMM columns: ``st.fill``, or with
    ``fill=None`` the cost model's ratio of a GEMM row (gather Cin + Cin x Cout multiply-adds) to a pair
    (the same + the scatter-add of Cout), in multiply-add equivalents."""
    if st.fill is not None:
        return st.fill
    gemm = st.gather_cost * cin + cin * cout
    return gemm / (gemm + st.scatter_cost * cout)


def split_offsets(counts: list | None, rows: int, k_vol: int, cin: int, cout: int,
                  st: TableSettings) -> tuple[tuple, tuple]:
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
