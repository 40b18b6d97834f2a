"""What both shipped backends share: the torch kernel-map builders of :mod:`occmodel.sparse.kmap`
(coordinate indexes, the maps of every conv kind, unions, dilation, lookups, per-sample segments) and
the row-wise kernels (a (C,) row broadcast over the features; per-sample sums)."""

from __future__ import annotations

import torch

from .. import kmap as _km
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
