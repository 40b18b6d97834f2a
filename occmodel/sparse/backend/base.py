"""What both shipped backends share: the torch kernel-map builders of :mod:`occmodel.sparse.backend.kmap`
(coordinate indexes, the maps of every conv kind, unions, dilation, lookups, per-sample segments) and
the row-wise kernels (a (C,) row broadcast over the features; per-sample sums)."""

from __future__ import annotations

import torch
import torch.nn.functional as TF

from . import kmap as _km
from .kernels import rows_op, segment_sums


class BaseBackend:
    # --- kernel maps and coordinate sets -----------------------------------------------------------
    def coord_index(self, coords, stride, pad=(0, 0, 0), check_duplicates: bool = True) -> _km.CoordIndex:
        return _km.CoordIndex(coords, stride, pad, check_duplicates=check_duplicates)

    def subm_map(self, index, kernel):
        with _km.building():
            return _km.build_subm(index, kernel)

    def down_map(self, coords, in_stride, conv_stride, pad=None):
        return _km.build_down(coords, in_stride, conv_stride, pad)

    def generative_map(self, coords, out_stride, conv_stride):
        return _km.build_generative(coords, out_stride, conv_stride)

    def transpose_map(self, index, target, in_stride, out_stride, conv_stride):
        return _km.build_transpose(index, target, in_stride, out_stride, conv_stride)

    def union(self, a, b, stride, pad):
        with _km.building():
            return _km.union(a, b, stride, pad)

    def dilate(self, coords, stride, bounds, pad):
        return _km.dilate_coords(coords, stride, bounds, pad)

    def contains(self, targets, stride, queries):
        with _km.building():
            return _km.contains(targets, stride, queries)

    def batch_segments(self, index, batch, batch_size: int) -> _km.BatchSegments:
        return _km.batch_segments(index, batch, batch_size)

    # --- row kernels ---------------------------------------------------------------------------------
    def add_row_(self, out: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
        """``out += row`` in place, ``row`` (C,) broadcast over ``out``'s (N, C) rows."""
        return rows_op(out, row, torch.Tensor.add_)

    def mul_row_(self, out: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
        """``out *= row`` in place, ``row`` (C,) broadcast over ``out``'s (N, C) rows."""
        return rows_op(out, row, torch.Tensor.mul_)

    def segment_sums(self, feats: torch.Tensor, seg: _km.BatchSegments, dtype: torch.dtype) -> torch.Tensor:
        """(B, C) per-sample sums of ``feats`` in ``dtype``, in an order fixed by the coordinates alone."""
        return segment_sums(feats, seg.order, seg.bounds, dtype)

    # --- the functional layer's feature arithmetic (differentiable where autograd is on) --------------
    def add_bias(self, out: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        """``out + bias``. ``out`` is a kernel's fresh output: without autograd the bias goes in place."""
        if bias is None:
            return out
        if torch.is_grad_enabled():
            return out + bias
        return self.add_row_(out, bias)

    def pointwise(self, feats: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """A 1x1x1 convolution: no neighbours, one matmul with the (Cin, Cout) ``weight``."""
        return feats @ weight

    def union_feats(self, a: torch.Tensor, b: torch.Tensor, rows: torch.Tensor, n: int) -> torch.Tensor:
        """(n, C) features of a union: ``a``'s rows first (then zeros), ``b``'s rows added at ``rows``."""
        base = a
        if n > a.shape[0]:
            base = TF.pad(base, (0, 0, 0, n - a.shape[0]))
        return base.index_add(0, rows, b if b.dtype == base.dtype else b.to(base.dtype))

    def mean(self, feats: torch.Tensor) -> torch.Tensor:
        """(1, C) mean of one sample's rows, summed in float32 at least."""
        return feats.mean(0, keepdim=True, dtype=torch.promote_types(feats.dtype, torch.float32)).to(feats.dtype)

    def segment_means(self, feats: torch.Tensor, seg: _km.BatchSegments) -> torch.Tensor:
        """(B, C) per-sample means (0 for a sample without rows)."""
        # summed in float32 at least: a bf16 running sum over thousands of sites loses its low bits
        acc = torch.promote_types(feats.dtype, torch.float32)
        sums = self.segment_sums(feats, seg, acc)
        return (sums * seg.inverse_counts.to(acc)).to(feats.dtype)

    def scale_rows(self, feats: torch.Tensor, scales: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
        """Each row times its sample's row of ``scales`` (B, C); ``batch`` (N,): the rows' samples."""
        if scales.shape[0] == 1:  # one sample: a broadcast
            if not torch.is_grad_enabled() and feats.dtype in (torch.bfloat16, torch.float16):
                return self.mul_row_(feats.clone(), scales[0])
            return feats * scales
        return feats * scales.index_select(0, batch)
