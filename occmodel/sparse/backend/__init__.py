"""The one seam between the functional layer and the kernels.

``occmodel.sparse.functional`` (SparseTensor plumbing, caching, bias) only calls the methods of
:class:`Backend`: typed kernel-map builders and the differentiable convolution kernels (the generative
"children" fast path included). Two backends ship:

- :class:`~occmodel.sparse.backend.table.TableBackend` (the default): gather-GEMM over the neighbour
  tables, pairs for sparsely filled offsets; its thresholds differ per device (CPU / CUDA);
- :class:`~occmodel.sparse.backend.reference.ReferenceBackend`: the original per-offset loop (gather,
  matmul, ``index_add_`` per kernel offset), kept as the benchmark baseline and as a test oracle.

Switch for a block with ``with use_backend(ReferenceBackend()): ...``; :func:`set_backend` installs one
for good. Kernel maps are shared between backends; each backend caches its own execution plan on them.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Protocol

import torch

from .. import kmap as _km


class Backend(Protocol):
    name: str

    # --- kernel maps (typed) ---------------------------------------------------------------------
    def subm_map(self, index: _km.CoordIndex, kernel: tuple[int, int, int]) -> _km.SubmMap: ...

    def down_map(self, coords: torch.Tensor, in_stride, conv_stride, pad=None) -> tuple[torch.Tensor, _km.StridedMap]:
        """``pad``: also return the coarse set's lookup index padded so (``kmap.coarse_index``), if cheap."""

    def generative_map(self, coords: torch.Tensor, out_stride, conv_stride) -> tuple[torch.Tensor, _km.StridedMap]: ...

    def transpose_map(self, index: _km.CoordIndex, target: torch.Tensor, in_stride, out_stride,
                      conv_stride) -> _km.StridedMap: ...

    # --- kernels: (n_in, Cin) feats, (K, Cin, Cout) weight -> (n_out, Cout), differentiable -------
    def subm_conv(self, feats: torch.Tensor, weight: torch.Tensor, kmap: _km.SubmMap) -> torch.Tensor: ...

    def down_conv(self, feats: torch.Tensor, weight: torch.Tensor, kmap: _km.StridedMap) -> torch.Tensor:
        """Fine rows -> coarse rows."""

    def up_conv(self, feats: torch.Tensor, weight: torch.Tensor, kmap: _km.StridedMap) -> torch.Tensor:
        """Coarse rows -> fine rows (generative: all children; otherwise the map's fine set)."""


class MapBuilders:
    """The torch kernel-map builders of :mod:`occmodel.sparse.kmap`, shared by both shipped backends."""

    def subm_map(self, index, kernel):
        with _km.building():
            return _km.build_subm(index, kernel)

    def down_map(self, coords, in_stride, conv_stride, pad=None):
        return _km.build_down(coords, in_stride, conv_stride, pad)

    def generative_map(self, coords, out_stride, conv_stride):
        return _km.build_generative(coords, out_stride, conv_stride)

    def transpose_map(self, index, target, in_stride, out_stride, conv_stride):
        return _km.build_transpose(index, target, in_stride, out_stride, conv_stride)


from .reference import ReferenceBackend  # noqa: E402  (they subclass MapBuilders)
from .table import CPU_SETTINGS, CUDA_SETTINGS, TableBackend, TableSettings  # noqa: E402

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
    "MapBuilders",
    "TableBackend",
    "TableSettings",
    "CPU_SETTINGS",
    "CUDA_SETTINGS",
    "ReferenceBackend",
    "get_backend",
    "set_backend",
    "use_backend",
]
