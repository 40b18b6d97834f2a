"""The reference backend: the engine's original per-offset loop, kept as the benchmark baseline and as
an independent oracle for the table backend's kernels.

Per kernel offset one gather, one matmul and one ``index_add_`` (forward and backward alike); the
submanifold centre offset is one plain matmul; the generative transposed conv is one matmul for all
children. The pair lists come from the same typed maps (one ``nonzero`` per offset, built once per map
and cached on it).
"""

from __future__ import annotations

import torch

from . import kmap as _km
from .base import BaseBackend


def _pairs(table: torch.Tensor, skip: int | None) -> list:
    """[(k, table rows' values, table rows)] of every non-empty offset of ``table`` (R, K) except ``skip``."""
    out = []
    with _km.building():
        for k in range(table.shape[1]):
            if k == skip:
                continue
            rows = (table[:, k] >= 0).nonzero().squeeze(1)
            if rows.numel():
                out.append((k, table[rows, k], rows))
    return out


def _loop_forward(feats, weight, pairs, identity, n_out, swap):
    out = feats @ weight[identity] if identity is not None else feats.new_zeros((n_out, weight.shape[2]))
    for k, a, b in pairs:
        in_idx, out_idx = (b, a) if swap else (a, b)
        out.index_add_(0, out_idx, feats.index_select(0, in_idx) @ weight[k])
    return out


class _LoopFn(torch.autograd.Function):
    """gather -> matmul -> scatter-add per offset; saves only feats and weight (rows are re-gathered)."""

    @staticmethod
    def forward(ctx, feats, weight, pairs, identity, n_out, swap):
        ctx.save_for_backward(feats, weight)
        ctx.args = pairs, identity, swap
        return _loop_forward(feats, weight, pairs, identity, n_out, swap)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        pairs, ident, swap = ctx.args
        need_f, need_w = ctx.needs_input_grad[:2]
        grad_out = grad_out.contiguous()
        gf = gw = None
        if need_f:
            gf = grad_out @ weight[ident].T if ident is not None else feats.new_zeros(feats.shape)
        if need_w:
            gw = torch.zeros_like(weight)
            if ident is not None:
                gw[ident] = feats.T @ grad_out
        for k, a, b in pairs:
            in_idx, out_idx = (b, a) if swap else (a, b)
            g = grad_out.index_select(0, out_idx)
            if need_f:
                gf.index_add_(0, in_idx, g @ weight[k].T)
            if need_w:
                gw[k] = feats.index_select(0, in_idx).T @ g
        return gf, gw, None, None, None, None


class ReferenceBackend(BaseBackend):
    name = "reference"

    def _pairs(self, kmap, table, skip):
        key = (self.name, skip)
        p = kmap.plans.get(key)
        if p is None:
            p = kmap.plans[key] = _pairs(table, skip)
        return p

    def subm_conv(self, feats, weight, kmap: _km.SubmMap):
        c = kmap.center if kmap.n_in else None
        return _LoopFn.apply(feats, weight, self._pairs(kmap, kmap.table, c), c, kmap.n_out, False)

    def down_conv(self, feats, weight, kmap: _km.StridedMap):
        # children[p, k] = fine row: input = fine (the table's values), output = coarse (its rows)
        return _LoopFn.apply(feats, weight, self._pairs(kmap, kmap.children, None), None, kmap.n_coarse, False)

    def up_conv(self, feats, weight, kmap: _km.StridedMap):
        if kmap.generative:
            k_vol, cin, cout = weight.shape
            return (feats @ weight.permute(1, 0, 2).reshape(cin, k_vol * cout)).reshape(-1, cout)
        return _LoopFn.apply(feats, weight, self._pairs(kmap, kmap.children, None), None, kmap.n_fine, True)
