"""The one seam between layers and kernels.

Layers only call ``get_backend().build_kmap(...)`` and ``get_backend().conv(...)``. A faster backend
(spconv CUDA, Triton) implements the same two methods and is installed with :func:`set_backend`;
layers, caching and tests stay as they are.
"""

from __future__ import annotations

from typing import Protocol

import torch

from . import kmap as _km


class Backend(Protocol):
    def build_kmap(self, kind: str, **kw) -> tuple[torch.Tensor | None, _km.KernelMap]:
        """Build the kernel map of one layer geometry.

        kind "subm": kw index (CoordIndex), kernel -> (None, map; output = input coordinates)
        kind "down": kw coords, in_stride, conv_stride -> (output coords, map)
        kind "generative": kw coords, out_stride, conv_stride -> (output coords, map)
        kind "transpose": kw index (of the input), target, in_stride, out_stride, conv_stride -> (None, map)
        """

    def conv(self, feats: torch.Tensor, weight: torch.Tensor, kmap: _km.KernelMap, n_out: int) -> torch.Tensor:
        """(n_in,Cin) feats, (K,Cin,Cout) weight -> (n_out,Cout); differentiable in feats and weight."""


class TorchBackend:
    """Pure PyTorch: per offset one gather, one matmul, one index_add (same code on CPU and CUDA)."""

    def build_kmap(self, kind: str, **kw):
        if kind == "subm":
            return None, _km.build_subm(kw["index"], kw["kernel"])
        if kind == "down":
            return _km.build_down(kw["coords"], kw["in_stride"], kw["conv_stride"])
        if kind == "generative":
            return _km.build_generative(kw["coords"], kw["out_stride"], kw["conv_stride"])
        if kind == "transpose":
            return None, _km.build_transpose(
                kw["index"], kw["target"], kw["in_stride"], kw["out_stride"], kw["conv_stride"]
            )
        raise ValueError(f"unknown kernel-map kind {kind!r}")

    def conv(self, feats, weight, kmap, n_out):
        from .functional import sparse_conv  # late import: functional depends on this module

        return sparse_conv(feats, weight, kmap)


_BACKEND: Backend = TorchBackend()


def get_backend() -> Backend:
    return _BACKEND


def set_backend(backend: Backend) -> Backend:
    """Install ``backend`` for all layers; returns the previous one (to restore it)."""
    global _BACKEND
    prev, _BACKEND = _BACKEND, backend
    return prev
