"""A pure-PyTorch sparse-convolution engine (MinkowskiEngine-style), same code on CPU and CUDA.

    from occmodel.sparse import SparseTensor, CoordinateCache
    from occmodel.sparse import nn as spnn, functional as spf

Layers (``nn``) call functions (``functional``) that reach kernels only through ``backend``
(typed kernel-map builders + differentiable kernels), so a faster backend can be swapped in:
``with use_backend(ReferenceBackend()): ...``.
"""

from . import functional, nn
from .backend import kmap  # noqa: F401 (the kernel maps: the backend's, importable as occmodel.sparse.kmap)
from .backend import Backend, ReferenceBackend, TableBackend, TableSettings, get_backend, set_backend, use_backend
from .tensor import CoordinateCache, SparseTensor

__all__ = [
    "SparseTensor",
    "CoordinateCache",
    "nn",
    "functional",
    "Backend",
    "TableBackend",
    "TableSettings",
    "ReferenceBackend",
    "get_backend",
    "set_backend",
    "use_backend",
]
