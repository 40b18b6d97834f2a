"""The autograd Functions of the table backend. Each saves only its inputs (features and weights) and
runs its backward with the same two primitives as the forwards: gather-GEMM and one-GEMM pick."""

from __future__ import annotations

import torch

from .kernels import as_dtype, corr, gather_gemm, pick, up


def needs_grad(*ts) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in ts)


class SubmFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, weight, plan, cdt):
        ctx.save_for_backward(feats, weight)
        ctx.plan, ctx.cdt = plan, cdt
        return gather_gemm(as_dtype(feats, cdt), plan, as_dtype(weight, cdt), feats.dtype)

    @staticmethod
    def backward(ctx, g):
        feats, weight = ctx.saved_tensors
        plan, cdt = ctx.plan, ctx.cdt
        g = g.contiguous()
        gc = as_dtype(g, cdt)
        gf = gw = None
        if ctx.needs_input_grad[0]:
            # symmetric table: input j receives from output o through k exactly when o = table[j, K-1-k]
            gf = gather_gemm(gc, plan, as_dtype(weight, cdt).flip(0).transpose(1, 2), feats.dtype)
        if ctx.needs_input_grad[1]:
            gw = corr(plan, as_dtype(feats, cdt), gc, weight.dtype)
        return gf, gw, None, None


class DownFn(torch.autograd.Function):
    """fine -> coarse over the children table."""

    @staticmethod
    def forward(ctx, feats, weight, plan, slot, cdt):
        ctx.save_for_backward(feats, weight)
        ctx.plan, ctx.slot, ctx.cdt = plan, slot, cdt
        return gather_gemm(as_dtype(feats, cdt), plan, as_dtype(weight, cdt), feats.dtype)

    @staticmethod
    def backward(ctx, g):
        feats, weight = ctx.saved_tensors
        gc = as_dtype(g.contiguous(), ctx.cdt)
        gf = gw = None
        if ctx.needs_input_grad[0]:
            gf = pick(gc, as_dtype(weight, ctx.cdt).transpose(1, 2), ctx.slot, True, feats.dtype)
        if ctx.needs_input_grad[1]:
            gw = corr(ctx.plan, as_dtype(feats, ctx.cdt), gc, weight.dtype)
        return gf, gw, None, None, None


class UpFn(torch.autograd.Function):
    """coarse -> fine through the slots (the transposed conv onto an existing fine set)."""

    @staticmethod
    def forward(ctx, feats, weight, plan, slot, grouped, cdt):
        ctx.save_for_backward(feats, weight)
        ctx.plan, ctx.cdt = plan, cdt
        return up(as_dtype(feats, cdt), as_dtype(weight, cdt), slot, grouped, feats.dtype)

    @staticmethod
    def backward(ctx, g):
        feats, weight = ctx.saved_tensors
        gc = as_dtype(g.contiguous(), ctx.cdt)
        gf = gw = None
        if ctx.needs_input_grad[0]:
            gf = gather_gemm(gc, ctx.plan, as_dtype(weight, ctx.cdt).transpose(1, 2), feats.dtype)
        if ctx.needs_input_grad[1]:
            gw = corr(ctx.plan, gc, as_dtype(feats, ctx.cdt), weight.dtype).transpose(1, 2)
        return gf, gw, None, None, None, None
