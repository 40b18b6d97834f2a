"""A pure-PyTorch sparse-convolution engine (MinkowskiEngine-style), same code on CPU and CUDA.

    from occmodel.sparse import SparseTensor, CoordinateCache
    from occmodel.sparse import nn as spnn, functional as spf

Layers (``nn``) call functions (``functional``) that reach kernels only through ``backend``
(kernel-map building + gather/matmul/scatter), so a faster backend can be swapped in.
"""

from . import functional, nn
from .backend import Backend, TorchBackend, get_backend, set_backend
from .tensor import CoordinateCache, SparseTensor

__all__ = [
    "SparseTensor",
    "CoordinateCache",
    "nn",
    "functional",
    "Backend",
    "TorchBackend",
    "get_backend",
    "set_backend",
]
