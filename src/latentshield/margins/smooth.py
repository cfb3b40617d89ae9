"""The smooth margin's loss (latent-cbf-paper eq. 8–9), as pure functions.

    L = λ_w · (E ℓ(z⁻) − E ℓ(z⁺))                        (Wasserstein term, eq. 8)
      + λ_gp · E_ẑ (‖∇_ẑ ℓ(ẑ)‖₂ − β)²                    (gradient penalty, eq. 8)
      + λ_sign · L_sign^{δ=0}                             (sign term, eq. 9)

with ẑ = η z⁻ + (1 − η) z⁺, η ~ U(0, 1), pairing the i-th safe with the i-th failed feature. The
Wasserstein term alone fixes ℓ only up to an additive constant; the sign term anchors ℓ < 0 to
the failure set. Defaults (§9.2): λ_w = 0.1, λ_sign = 1, λ_gp = 10, β = 0.1.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from latentshield.margins.classifier import hinge_sign_loss

MarginFn = Callable[[torch.Tensor], torch.Tensor]


def interpolate(z_safe: torch.Tensor, z_fail: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
    """ẑ = η z⁻ + (1 − η) z⁺: z_safe, z_fail (N, F), eta (N,) in [0, 1] → (N, F)."""
    if z_safe.shape != z_fail.shape:
        raise ValueError(f"z_safe {tuple(z_safe.shape)} and z_fail {tuple(z_fail.shape)} must "
                         "have the same shape")
    eta = eta.reshape(-1, *([1] * (z_safe.ndim - 1)))
    return eta * z_fail + (1.0 - eta) * z_safe


def gradient_penalty(margin_fn: MarginFn, z_hat: torch.Tensor, beta: float) -> torch.Tensor:
    """E (‖∇_ẑ ℓ(ẑ)‖₂ − β)² over the rows of z_hat (N, F); differentiable in ℓ's parameters.

    `margin_fn` maps (N, F) → (N,) with each output depending only on its own row (an MLP), so
    the gradient of the sum gives every row's own gradient.
    """
    z_hat = z_hat.detach().requires_grad_(True)
    out = margin_fn(z_hat)
    (grad,) = torch.autograd.grad(out.sum(), z_hat, create_graph=True)
    norms = grad.flatten(1).norm(dim=1)
    return (norms - beta).square().mean()


def wgan_gp_loss(margin_fn: MarginFn, z_safe: torch.Tensor, z_fail: torch.Tensor, *,
                 lambda_w: float = 0.1, lambda_gp: float = 10.0, lambda_sign: float = 1.0,
                 beta: float = 0.1, sign_delta: float = 0.0, eta: torch.Tensor | None = None,
                 generator: torch.Generator | None = None
                 ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The total loss of eq. 9 and its parts.

    z_safe, z_fail (N, F) detached features of safe and failed states; `eta` (N,) fixes the
    interpolation weights (default: drawn U(0, 1) with `generator`). Returns (loss, {"wasserstein",
    "gp", "sign"}) with the unweighted parts, detached.
    """
    l_safe = margin_fn(z_safe)
    l_fail = margin_fn(z_fail)
    wasserstein = l_fail.mean() - l_safe.mean()
    if eta is None:
        eta = torch.rand(z_safe.shape[0], generator=generator, device="cpu").to(z_safe.device)
    gp = gradient_penalty(margin_fn, interpolate(z_safe, z_fail, eta), beta)
    sign = hinge_sign_loss(l_safe, l_fail, sign_delta)
    loss = lambda_w * wasserstein + lambda_gp * gp + lambda_sign * sign
    parts = {"wasserstein": wasserstein.detach(), "gp": gp.detach(), "sign": sign.detach()}
    return loss, parts
