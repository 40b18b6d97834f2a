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

Layout: :mod:`.settings` (settings, cost model), :mod:`.plans` (plans), :mod:`.buffers` (reused work
buffers), :mod:`.kernels` (arithmetic), :mod:`.autograd` (the Functions); this module is the backend.

The plan of a map (which offsets go into the GEMM, the padded gather index, the pair lists) is built
once per map and backend settings and cached on the map; on CPU it reads the per-offset counts back
to the host once (inside kernel-map building). The CUDA settings use every offset in one GEMM, so a
CUDA plan needs no host read at all.

bf16: ``TableSettings(dtype=torch.bfloat16)``, or ``torch.autocast(device, dtype=torch.bfloat16)``
around the forward, runs gathers and GEMMs in bf16 (fp32 accumulation inside each GEMM) and returns
the input's dtype.
"""

from __future__ import annotations

import torch

from . import kmap as _km
from .autograd import DownFn, SubmFn, UpFn, needs_grad
from .base import BaseBackend
from .kernels import as_dtype, gather_gemm, pick, up
from .plans import Plan, by_offset, make_plan, offset_counts
from .precision import autocast_dtype
from .settings import CPU_SETTINGS, CUDA_SETTINGS, TableSettings, split_offsets


class TableBackend(BaseBackend):
    """Gather-GEMM over neighbour tables; ``cpu`` / ``cuda`` settings apply by the features' device."""

    name = "table"

    def __init__(self, cpu: TableSettings = CPU_SETTINGS, cuda: TableSettings = CUDA_SETTINGS):
        self.cpu, self.cuda = cpu, cuda

    def settings(self, device: torch.device) -> TableSettings:
        return self.cuda if device.type == "cuda" else self.cpu

    def _dtype(self, feats: torch.Tensor, st: TableSettings) -> torch.dtype:
        return autocast_dtype(feats.device.type) or st.dtype or feats.dtype

    def _plan(self, kmap, table: torch.Tensor, src: int, st: TableSettings, cin: int, cout: int,
              identity: int | None = None) -> Plan:
        """The cached plan of ``kmap`` for these settings and channels."""
        rows, k_vol = table.shape
        split = rows * cin >= st.split_elems
        counts = None
        if st.drop_empty or st.fill is None or st.fill > 0:  # per-offset counts: one host read per map, shared by all settings
            counts = kmap.plans.get("counts")
            if counts is None:
                with _km.building():
                    counts = kmap.plans["counts"] = offset_counts(table)
        dense, sparse = split_offsets(counts, rows, k_vol, cin, cout, st)
        key = (self.name, st, dense, split)
        plan = kmap.plans.get(key)
        if plan is None:
            plan = kmap.plans[key] = make_plan(table, src, st, dense, sparse, counts, split, identity,
                                               4 * max(cin, cout))
        return plan

    def subm_conv(self, feats, weight, kmap: _km.SubmMap):
        st = self.settings(feats.device)
        plan = self._plan(kmap, kmap.table, kmap.n_in, st, feats.shape[1], weight.shape[2], kmap.center)
        cdt = self._dtype(feats, st)
        with torch.autocast(feats.device.type, enabled=False):
            if needs_grad(feats, weight):
                return SubmFn.apply(feats, weight, plan, cdt)
            return gather_gemm(as_dtype(feats, cdt), plan, as_dtype(weight, cdt), feats.dtype)

    def down_conv(self, feats, weight, kmap: _km.StridedMap):
        st = self.settings(feats.device)
        plan = self._plan(kmap, kmap.children, kmap.n_fine, st, feats.shape[1], weight.shape[2])
        cdt = self._dtype(feats, st)
        with torch.autocast(feats.device.type, enabled=False):
            if needs_grad(feats, weight):
                return DownFn.apply(feats, weight, plan, kmap.slot, cdt)
            return gather_gemm(as_dtype(feats, cdt), plan, as_dtype(weight, cdt), feats.dtype)

    def up_conv(self, feats, weight, kmap: _km.StridedMap):
        st = self.settings(feats.device)
        cdt = self._dtype(feats, st)
        with torch.autocast(feats.device.type, enabled=False):
            if kmap.generative:
                # the children fast path: plain autograd ops (the reshape has a cheap backward)
                return pick(as_dtype(feats, cdt), as_dtype(weight, cdt), None, True, feats.dtype)
            key = (self.name, st, "slot", weight.shape[1] * weight.shape[2])
            if key not in kmap.plans:  # missing parents read the zero row appended after the n_coarse * K rows
                kmap.plans[key] = (torch.where(kmap.slot >= 0, kmap.slot, kmap.n_coarse * kmap.kernel_volume),
                                   by_offset(kmap, st, weight.shape[1] * weight.shape[2]))
            slot, grouped = kmap.plans[key]
            if needs_grad(feats, weight):
                plan = self._plan(kmap, kmap.children, kmap.n_fine, st, weight.shape[2], weight.shape[1])
                return UpFn.apply(feats, weight, plan, slot, grouped, cdt)
            return up(as_dtype(feats, cdt), as_dtype(weight, cdt), slot, grouped, feats.dtype)

