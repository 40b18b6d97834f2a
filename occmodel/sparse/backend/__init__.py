"""The one seam between the functional layer and the kernels.

``occmodel.sparse.functional`` (SparseTensor plumbing, caching, checks) only calls the methods of
:class:`Backend`: coordinate indexes and typed kernel-map builders (``kmap``, which the backend owns), the
differentiable convolution kernels (the generative "children" fast path included), the row kernels and
the feature arithmetic (bias, 1x1 convs, union sums, per-sample means and scales). Nothing here imports
from the layers above it. Two backends ship, both on :class:`~occmodel.sparse.backend.base.BaseBackend` (the shared map
builders and row kernels):

- :class:`~occmodel.sparse.backend.table.TableBackend` (the default): gather-GEMM over the neighbour
  tables, pairs for sparsely filled offsets; its thresholds differ per device (CPU / CUDA). Its parts:
  ``settings`` (settings, cost model), ``plans``, ``buffers``, ``kernels``, ``autograd``, ``table``;
- :class:`~occmodel.sparse.backend.reference.ReferenceBackend`: the original per-offset loop (gather,
  matmul, ``index_add_`` per kernel offset), kept as the benchmark baseline and as a test oracle.

Switch for a block with ``with use_backend(ReferenceBackend()): ...``; :func:`set_backend` installs one
for good. Kernel maps are shared between backends; each backend caches its own execution plan on them.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Protocol

import torch

from . import kmap as _km


class Backend(Protocol):
    name: str

    # --- coordinate sets and kernel maps (typed) ----------------------------------------------------
    def coord_index(self, coords: torch.Tensor, stride, pad=(0, 0, 0), check_duplicates: bool = True) -> _km.CoordIndex:
        """The lookup index of a coordinate set, its box padded by ``pad`` cells per axis."""

    def subm_map(self, index: _km.CoordIndex, kernel: tuple[int, int, int]) -> _km.SubmMap: ...

    def down_map(self, coords: torch.Tensor, in_stride, conv_stride, pad=None) -> tuple[torch.Tensor, _km.StridedMap]:
        """``pad``: also return the coarse set's lookup index padded so (``kmap.coarse_index``), if cheap."""

    def generative_map(self, coords: torch.Tensor, out_stride, conv_stride) -> tuple[torch.Tensor, _km.StridedMap]: ...

    def transpose_map(self, index: _km.CoordIndex, target: torch.Tensor, in_stride, out_stride,
                      conv_stride) -> _km.StridedMap: ...

    def union(self, a: torch.Tensor, b: torch.Tensor, stride, pad) -> tuple[torch.Tensor, torch.Tensor, _km.CoordIndex | None]:
        """(a's rows then b's new ones, the union row of each b row, the union's index padded by ``pad`` or None)."""

    def dilate(self, coords: torch.Tensor, stride, bounds, pad) -> tuple[torch.Tensor, _km.CoordIndex | None]:
        """(``coords`` plus their missing 3x3x3 neighbours inside ``bounds``, the result's index or None)."""

    def contains(self, targets: torch.Tensor, stride, queries: torch.Tensor) -> torch.Tensor:
        """(M,) bool: which ``queries`` exist among ``targets`` coarsened to ``stride``."""

    def batch_segments(self, index: _km.CoordIndex, batch: torch.Tensor, batch_size: int) -> _km.BatchSegments: ...

    # --- kernels: (n_in, Cin) feats, (K, Cin, Cout) weight -> (n_out, Cout), differentiable -------
    def subm_conv(self, feats: torch.Tensor, weight: torch.Tensor, kmap: _km.SubmMap) -> torch.Tensor: ...

    def down_conv(self, feats: torch.Tensor, weight: torch.Tensor, kmap: _km.StridedMap) -> torch.Tensor:
        """Fine rows -> coarse rows."""

    def up_conv(self, feats: torch.Tensor, weight: torch.Tensor, kmap: _km.StridedMap) -> torch.Tensor:
        """Coarse rows -> fine rows (generative: all children; otherwise the map's fine set)."""

    # --- row kernels (no autograd: the callers use plain ops where gradients are needed) ---------
    def add_row_(self, out: torch.Tensor, row: torch.Tensor) -> torch.Tensor: ...

    def mul_row_(self, out: torch.Tensor, row: torch.Tensor) -> torch.Tensor: ...

    def segment_sums(self, feats: torch.Tensor, seg: _km.BatchSegments, dtype: torch.dtype) -> torch.Tensor:
        """(B, C) per-sample sums, in an order fixed by the coordinates alone (differentiable)."""

    # --- the functional layer's feature arithmetic ------------------------------------------------
    def add_bias(self, out: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor: ...

    def pointwise(self, feats: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """A 1x1x1 convolution."""

    def union_feats(self, a: torch.Tensor, b: torch.Tensor, rows: torch.Tensor, n: int) -> torch.Tensor:
        """(n, C): ``a``'s rows (then zeros) with ``b``'s rows added at ``rows``."""

    def mean(self, feats: torch.Tensor) -> torch.Tensor: ...

    def segment_means(self, feats: torch.Tensor, seg: _km.BatchSegments) -> torch.Tensor: ...

    def scale_rows(self, feats: torch.Tensor, scales: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
        """Each row times its sample's row of ``scales`` (B, C)."""


from .base import BaseBackend  # noqa: E402
from .reference import ReferenceBackend  # noqa: E402
from .table import TableBackend  # noqa: E402
from .settings import CPU_SETTINGS, CUDA_SETTINGS, TableSettings  # noqa: E402

_BACKEND: Backend = TableBackend()


def get_backend() -> Backend:
    return _BACKEND


def set_backend(backend: Backend) -> Backend:
    """Install ``backend`` for all layers; returns the previous one."""
    global _BACKEND
    prev, _BACKEND = _BACKEND, backend
    return prev


@contextmanager
def use_backend(backend: Backend) -> Iterator[Backend]:
    """``with use_backend(ReferenceBackend()):`` runs the block on ``backend``, then restores the previous one."""
    prev = set_backend(backend)
    try:
        yield backend
    finally:
        set_backend(prev)


__all__ = [
    "Backend",
    "BaseBackend",
    "TableBackend",
    "TableSettings",
    "CPU_SETTINGS",
    "CUDA_SETTINGS",
    "ReferenceBackend",
    "get_backend",
    "set_backend",
    "use_backend",
]
