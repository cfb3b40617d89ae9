"""Mish, x · tanh(softplus(x)), with one exponential and a hand-written backward.

The diffusion policy's networks (Chi et al.) use Mish after every convolution. On CPU the
stock kernels (`torch.nn.functional.mish` and its backward) evaluate softplus, tanh and, in the
backward, sigmoid one element at a time. With e = exp(x) and n = e (e + 2),

    tanh(softplus(x)) = ((1 + e)² − 1) / ((1 + e)² + 1) = n / (n + 2) =: t,
    mish(x) = x t,
    mish'(x) = t + x σ(x) (1 − t²),

so the forward is a few whole-tensor operations and the backward reuses t. x is clamped at 20
inside the exponential (t is 1 in float32 beyond it), so nothing overflows. The values agree
with `torch.nn.functional.mish` to float32 rounding (tests/test_diffusion.py), and the
module has no parameters, so checkpoints of either load into the other.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.autograd.function import FunctionCtx, once_differentiable

__all__ = ["Mish", "mish"]

#: above it, tanh(softplus(x)) is 1 in float32; the exponential is clamped there
_CLAMP = 20.0


class _MishFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx: FunctionCtx, x: torch.Tensor) -> torch.Tensor:
        e = x.clamp(max=_CLAMP).exp_()
        n = (e + 2.0).mul_(e)
        t = n.div_(n + 2.0)
        ctx.save_for_backward(x, t)
        return x * t

    @staticmethod
    @once_differentiable
    def backward(ctx: FunctionCtx, grad: torch.Tensor) -> torch.Tensor:
        x, t = ctx.saved_tensors
        slope = torch.addcmul(t, x * torch.sigmoid(x), 1.0 - t * t)
        return grad * slope


def mish(x: torch.Tensor) -> torch.Tensor:
    """x · tanh(softplus(x)), elementwise, differentiable once (see the module docstring)."""
    return _MishFunction.apply(x)


class Mish(nn.Module):
    """`mish` as a layer: a drop-in for `torch.nn.Mish` (no parameters, any shape)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)
