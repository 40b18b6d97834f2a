"""Sparse layers (torch modules) over ``occmodel.sparse.functional``.

Dense equivalence (what the tests check, float64, relative error < 1e-10): at tensor stride s the dense
grid is X/sx by Y/sy by Z/sz and a site with coords c sits in cell c // s. With ``w, b = m.dense_weight()``:
- ``SubMConv3d`` k3 == ``F.conv3d(dense, w, b, padding=1)`` (k1: padding 0) read at the input sites, inactive
  cells being zeros;
- ``Conv3d`` kernel 2 stride 2 == ``F.conv3d(dense, w, b, stride=2)`` read at the output sites
  floor(c / (s*2)) * (s*2). Kernel and stride are equal per axis (no overlap): ``kernel_size=2, stride=(2,2,1)``
  means kernel (2,2,1) and stride (2,2,1) (an int kernel size applies on the axes whose stride is > 1);
- ``GenerativeConvTranspose3d`` == ``F.conv_transpose3d(dense, w, b, stride=2)`` read at ALL children of the input
  sites (these are exactly its output sites, at stride s/2);
- ``ConvTranspose3d`` == the same transposed conv read at the given target sites (targets without a parent
  get the bias only).
Kernel-offset order: weights are stored (K, Cin, Cout) with K = kx*ky*kz running x slowest, z fastest; for
submanifold kernels offset (dx,dy,dz) in -r..r maps to dense kernel index (dx+r, dy+r, dz+r); for strided
kernels offset (i,j,k) in 0..s-1 is dense kernel index (i,j,k).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from . import functional as F
from .backend.kmap import as_stride
from .tensor import SparseTensor

__all__ = [
    "SubMConv3d",
    "Conv3d",
    "GenerativeConvTranspose3d",
    "ConvTranspose3d",
    "BatchNorm",
    "ReLU",
    "ELU",
    "GlobalAvgPool",
    "SqueezeExcite",
    "Prune",
]


def _strided_kernel(kernel_size, stride) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    st = as_stride(stride)
    if isinstance(kernel_size, int):
        kernel = tuple(kernel_size if s > 1 else 1 for s in st)
    else:
        kernel = as_stride(kernel_size, "kernel_size")
    if kernel != st:
        raise ValueError(
            f"only non-overlapping strided kernels are supported (kernel == stride per axis), got kernel {kernel} "
            f"stride {st}"
        )
    return kernel, st


class _SparseConv(nn.Module):
    def __init__(self, cin: int, cout: int, kernel: tuple[int, int, int], bias: bool, fan_in: int):
        super().__init__()
        self.in_channels, self.out_channels, self.kernel_size = cin, cout, kernel
        k_vol = kernel[0] * kernel[1] * kernel[2]
        self.weight = nn.Parameter(torch.empty(k_vol, cin, cout))
        self.bias = nn.Parameter(torch.empty(cout)) if bias else None
        self._fan_in = fan_in
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # torch.nn.Conv3d's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in = inputs feeding one output
        bound = 1.0 / math.sqrt(max(self._fan_in, 1))
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _dense(self, first: int, second: int):
        """The stored (K, Cin, Cout) weight as a dense 5-D kernel: channel axes ``first``, ``second``
        of (kx, ky, kz, Cin, Cout) lead (4, 3 for conv3d's Cout,Cin; 3, 4 for conv_transpose3d's)."""
        w = self.weight.detach().reshape(*self.kernel_size, self.in_channels, self.out_channels)
        bias = None if self.bias is None else self.bias.detach().clone()
        return w.permute(first, second, 0, 1, 2).contiguous(), bias

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, bias={self.bias is not None}"


class SubMConv3d(_SparseConv):
    """Submanifold convolution: output sites = input sites (odd kernel, 3 or 1)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size=3, bias: bool = False):
        kernel = as_stride(kernel_size, "kernel_size")
        if any(k % 2 == 0 for k in kernel):
            raise ValueError(f"SubMConv3d needs an odd kernel size on every axis, got {kernel}")
        super().__init__(in_channels, out_channels, kernel, bias, in_channels * kernel[0] * kernel[1] * kernel[2])

    def forward(self, x: SparseTensor) -> SparseTensor:
        return F.subm_conv3d(x, self.weight, self.bias, self.kernel_size)

    def dense_weight(self):
        """(weight (Cout,Cin,kx,ky,kz), bias) for F.conv3d(..., padding=(kx//2, ky//2, kz//2))."""
        return self._dense(4, 3)


class Conv3d(_SparseConv):
    """Downsampling convolution, kernel == stride per axis (e.g. kernel_size=2, stride=(2,2,1))."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size=2, stride=2, bias: bool = False):
        kernel, st = _strided_kernel(kernel_size, stride)
        super().__init__(in_channels, out_channels, kernel, bias, in_channels * kernel[0] * kernel[1] * kernel[2])
        self.stride = st

    def forward(self, x: SparseTensor) -> SparseTensor:
        return F.conv3d(x, self.weight, self.bias, self.stride)

    def dense_weight(self):
        """(weight (Cout,Cin,kx,ky,kz), bias) for F.conv3d(..., stride=self.stride)."""
        return self._dense(4, 3)


class _Transpose(_SparseConv):
    def __init__(self, in_channels, out_channels, kernel_size, stride, bias):
        kernel, st = _strided_kernel(kernel_size, stride)
        # every output site has exactly one parent
        super().__init__(in_channels, out_channels, kernel, bias, in_channels)
        self.stride = st

    def dense_weight(self):
        """(weight (Cin,Cout,kx,ky,kz), bias) for F.conv_transpose3d(..., stride=self.stride)."""
        return self._dense(3, 4)


class GenerativeConvTranspose3d(_Transpose):
    """Upsampling that creates every child of every input site (output stride = input stride / stride)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size=2, stride=2, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, stride, bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return F.generative_conv_transpose3d(x, self.weight, self.bias, self.stride)


class ConvTranspose3d(_Transpose):
    """Upsampling onto an existing finer coordinate set: ``forward(x, target)``, target a SparseTensor
    (its coordinates are reused, so are their cached kernel maps) or (M,4) coords at the finer stride."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size=2, stride=2, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, stride, bias)

    def forward(self, x: SparseTensor, target) -> SparseTensor:
        return F.conv_transpose3d(x, target, self.weight, self.bias, self.stride)


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over the features of all sites of the batch."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        f = x.feats
        if f.shape[0] <= 1 and self.training:
            # torch refuses batch statistics of <2 values; one site normalises to 0 (its own mean), so
            # the output is the shift alone, and the running statistics stay as they are
            out = f * 0.0
            if self.affine:
                out = out + self.bias
            return x.replace(out)
        return x.replace(super().forward(f))


class ReLU(nn.ReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(super().forward(x.feats))


class ELU(nn.ELU):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(super().forward(x.feats))


class GlobalAvgPool(nn.Module):
    """(B,C) per-sample mean of the features."""

    def forward(self, x: SparseTensor) -> torch.Tensor:
        return F.global_avg_pool(x)


class SqueezeExcite(nn.Module):
    """pool -> fc(C, C/r) -> ReLU -> fc(C/r, C) -> sigmoid -> per-sample channel scaling."""

    def __init__(self, channels: int, reduction: int = 4):
        super().__init__()
        hidden = max(channels // reduction, 1)
        self.fc = nn.Sequential(
            nn.Linear(channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, channels), nn.Sigmoid()
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        return F.broadcast_mul(x, self.fc(F.global_avg_pool(x)))


class Prune(nn.Module):
    """``Prune()(x, keep)``: the rows where keep (N,) bool is True."""

    def forward(self, x: SparseTensor, keep: torch.Tensor) -> SparseTensor:
        return F.prune(x, keep)
