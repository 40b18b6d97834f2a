"""Inference copies of sparse networks with every BatchNorm folded into the convolution before it.

In eval mode a BatchNorm is a per-channel affine map, ``y * s + t`` with ``s = gamma / sqrt(var + eps)``
and ``t = beta - mean * s``. A sparse convolution gives every output site ``sum_k x W_k + b``, so
``W_k * s`` and ``b * s + t`` give the same output at every site (sites whose neighbours are all
missing included: they get the bias in both forms). Folding removes one pass over the features per
BatchNorm and the allocation of its output, and lets the ReLU after it run in place on the
convolution's fresh output. Training never sees a folded copy.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from .nn import BatchNorm, ReLU, _SparseConv


def fold_into(conv: _SparseConv, bn: BatchNorm) -> None:
    """Fold eval-mode ``bn`` into ``conv`` (in place; ``conv`` gains a bias if it had none)."""
    with torch.no_grad():
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps) if bn.affine else 1.0 / torch.sqrt(bn.running_var + bn.eps)
        shift = -bn.running_mean * scale + (bn.bias if bn.affine else 0.0)
        conv.weight.mul_(scale.to(conv.weight.dtype))
        bias = shift if conv.bias is None else conv.bias * scale + shift
        conv.bias = nn.Parameter(bias.to(conv.weight.dtype), requires_grad=False)


def fold_sequential(seq: nn.Sequential) -> int:
    """Fold every (sparse conv, BatchNorm) pair of ``seq`` (in place): the BatchNorm becomes an Identity,
    a ReLU right after it runs in place. Returns the number of pairs folded."""
    layers = list(seq)
    n = 0
    for i in range(1, len(layers)):
        if isinstance(layers[i], BatchNorm) and isinstance(layers[i - 1], _SparseConv):
            fold_into(layers[i - 1], layers[i])
            seq[i] = nn.Identity()
            if i + 1 < len(layers) and isinstance(layers[i + 1], ReLU):
                seq[i + 1] = ReLU(inplace=True)  # its input is the convolution's own output
            n += 1
    return n


def folded_copy(model: nn.Module) -> nn.Module:
    """A deep copy of ``model`` in eval mode with the BatchNorms of all its Sequentials folded."""
    out = copy.deepcopy(model).eval()
    for m in list(out.modules()):
        if isinstance(m, nn.Sequential):
            fold_sequential(m)
    return out
