"""The classifier margin's loss (latent-cbf-paper eq. 6), a pure function.

The paper writes L_sign^δ = E_{z⁺}[min{0, δ − ℓ(z⁺)}] + E_{z⁻}[min{0, δ + ℓ(z⁻)}]. Read
literally, minimising it would drive ℓ(z⁺) → +∞ and ℓ(z⁻) → −∞ without bound and reward
nothing once a sample is on the right side by δ — the opposite of a hinge. The intended (and
here implemented) loss is the standard hinge

    L_sign^δ = E_{z⁺ ∈ D_safe} max{0, δ − ℓ(z⁺)} + E_{z⁻ ∈ D_fail} max{0, δ + ℓ(z⁻)},

which is zero exactly when every safe feature has ℓ ≥ δ and every failed one ℓ ≤ −δ. The
classifier margin ("NoGP") uses δ = 0.75 (§9.2); the smooth margin reuses it with δ = 0 as its
sign term (eq. 9).
"""

from __future__ import annotations

import torch


def hinge_sign_loss(l_safe: torch.Tensor, l_fail: torch.Tensor, delta: float) -> torch.Tensor:
    """Hinge sign loss: l_safe (N⁺,) margins of safe features, l_fail (N⁻,) of failed ones,
    delta ≥ 0 → scalar E max(0, δ − ℓ(z⁺)) + E max(0, δ + ℓ(z⁻)).

    An empty class contributes 0 (so a batch without failures is not a NaN).
    """
    if delta < 0:
        raise ValueError(f"delta must be non-negative, got {delta}")
    safe = torch.relu(delta - l_safe)
    fail = torch.relu(delta + l_fail)
    zero = l_safe.new_zeros(())
    return (safe.mean() if safe.numel() else zero) + (fail.mean() if fail.numel() else zero)
