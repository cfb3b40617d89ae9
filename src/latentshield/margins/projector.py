"""The failure projector and the similarity margin (anysafe-paper eq. 3–5, §V-A, Table VII).

Projector Ẽ: features z (…, F) → z̃ (…, D), a 2-layer MLP (Linear → LayerNorm → SiLU → Linear →
LayerNorm). It is trained on pairs of dataset features to regress the ground-truth similarity of
the two states' positions p = (x, y) (§V-A),

    s = max(1 − ‖p₁ − p₂‖² / √2, −1),

with the MSE (cos(z̃₁, z̃₂) − s)² (`similarity_target`, `pair_loss`).

Sign convention. anysafe writes the latent failure margin ℓ̃(z; z_c) = −cos(z̃, z̃_c) (eq. 4)
and the failure set of constraint z_c as its δ-sublevel set F^δ = {z : ℓ̃(z; z_c) ≤ δ} (eq. 5):
a state is a failure when it is *similar enough* to the constraint, cos ≥ −δ; δ is calibrated
by conformal prediction (`margins.calibration`) and is typically negative (e.g. δ ≈ −0.85:
failure where cos ≥ 0.85). To share the library's convention (ℓ < 0 inside failure), the
`SimilarityMargin` returns the δ-shifted margin

    ℓ(z; z_c) = clip(−cos(Ẽ(z), Ẽ(z_c)) − δ, −1, 1),

which is ≤ 0 exactly on F^δ. With δ = 0 it is anysafe's ℓ̃ itself (already in [−1, 1]); by
anysafe's Theorem 1 a value function learned from ℓ̃ (δ = 0) can be thresholded at δ after the
fact (V > δ safe), which is what the constraint-conditioned filter does. The clip only bounds
ℓ far from the failure set and does not move its zero level set.

The constraint z_c is the world-model feature vector (C = F) of a constraint image (see
`margins.encode.encode_observations` and `margins.constraints.ConstraintLibrary`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as fn
from torch import nn

from latentshield.margins.base import Margin


def similarity_target(p1: torch.Tensor, p2: torch.Tensor) -> torch.Tensor:
    """Ground-truth similarity of positions p1, p2 (..., 2) → (...,): max(1 − ‖Δp‖²/√2, −1)."""
    if p1.shape[-1:] != (2,) or p2.shape[-1:] != (2,):
        raise ValueError(f"positions must be (..., 2), got {tuple(p1.shape)} and "
                         f"{tuple(p2.shape)}")
    d2 = (p1 - p2).square().sum(-1)
    return (1.0 - d2 / math.sqrt(2.0)).clamp(min=-1.0)


#: the shifted similarity margin ℓ̃ − δ lies in [−SHIFTED_BOUND, SHIFTED_BOUND], so a value
#: learned on it (targets (1 − γ)ℓ + γ min(ℓ, V′)) never exceeds SHIFTED_BOUND either
SHIFTED_BOUND = 1.0


def nominal_delta(radius: float, unit: float = 1.0) -> float:
    """The δ at which a perfect projector's failure set is the disc of `radius` around the
    constraint: cos = s(r) on the boundary, so δ = −s(r) = r²/√2 − 1 (clipped to ≤ 1), with r
    measured in `unit` (``Benchmark.similarity_unit``; positions are divided by it before
    `similarity_target`)."""
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    if not unit > 0:
        raise ValueError(f"unit must be positive, got {unit}")
    r = radius / unit
    return min(r**2 / math.sqrt(2.0) - 1.0, 1.0)


class FailureProjector(nn.Module):
    """z (…, F) → z̃ (…, D): Linear(F, H) → LayerNorm → SiLU → Linear(H, D) → LayerNorm."""

    def __init__(self, feature_dim: int, hidden: int | None = None, out_dim: int = 32) -> None:
        super().__init__()
        self.feature_dim = int(feature_dim)
        self.hidden = int(hidden or feature_dim)
        self.out_dim = int(out_dim)
        self.net = nn.Sequential(
            nn.Linear(self.feature_dim, self.hidden), nn.LayerNorm(self.hidden), nn.SiLU(),
            nn.Linear(self.hidden, self.out_dim), nn.LayerNorm(self.out_dim),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)

    def similarity(self, z1: torch.Tensor, z2: torch.Tensor) -> torch.Tensor:
        """cos(Ẽ(z1), Ẽ(z2)): (B, F), (B, F) → (B,) in [−1, 1]."""
        return fn.cosine_similarity(self(z1), self(z2), dim=-1, eps=1e-8)


def pair_loss(projector: FailureProjector, z1: torch.Tensor, z2: torch.Tensor,
              target: torch.Tensor) -> torch.Tensor:
    """MSE between cos(Ẽ(z1), Ẽ(z2)) and the target similarity: (B, F), (B, F), (B,) → ()."""
    return (projector.similarity(z1, z2) - target).square().mean()


class SimilarityMargin(Margin):
    """ℓ(z; z_c) = clip(−cos(Ẽ(z), Ẽ(z_c)) − δ, −1, 1); see the module docstring.

    features (B, F), constraint (B, F) or (1, F) — world-model features of the constraint —
    → (B,). `delta` is the calibrated threshold (a float, default 0: anysafe's raw ℓ̃); a
    per-call ``delta`` (float or (B,) tensor, e.g. one δ per constraint) overrides it.
    """

    kind = "projector"

    def __init__(self, projector: FailureProjector, delta: float = 0.0) -> None:
        super().__init__()
        self.projector = projector
        self.feature_dim = projector.feature_dim
        self.constraint_dim = projector.feature_dim
        if not math.isfinite(delta):
            raise ValueError(f"delta must be finite, got {delta}")
        self.delta = float(delta)

    def similarity(self, features: torch.Tensor, constraint: torch.Tensor) -> torch.Tensor:
        """cos(Ẽ(z), Ẽ(z_c)): (B, F), (B, F) | (1, F) → (B,)."""
        features, constraint = self.check_inputs(features, constraint)
        return self.projector.similarity(features, constraint)

    def forward(self, features: torch.Tensor, constraint: torch.Tensor | None = None,
                delta: float | torch.Tensor | None = None) -> torch.Tensor:
        features, constraint = self.check_inputs(features, constraint)
        return self._shifted(self.projector.similarity(features, constraint), delta)

    def margin(self, features: torch.Tensor, constraint: torch.Tensor | None) -> torch.Tensor:
        return self._shifted(self.projector.similarity(features, constraint), None)

    def _shifted(self, sim: torch.Tensor, delta: float | torch.Tensor | None) -> torch.Tensor:
        d = self.delta if delta is None else delta
        if isinstance(d, torch.Tensor):
            d = d.to(sim.device, sim.dtype)
            if d.ndim not in (0, 1) or (d.ndim == 1 and d.shape[0] not in (1, sim.shape[0])):
                raise ValueError(f"delta must be a scalar or ({sim.shape[0]},), got "
                                 f"{tuple(d.shape)}")
        return (-sim - d).clamp(-SHIFTED_BOUND, SHIFTED_BOUND)
