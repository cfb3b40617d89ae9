"""The MLP margin head ℓ(z) = tanh(MLP(z)) shared by the classifier and the smooth margin.

latent-cbf-paper §9.2: two hidden layers [512, 512] with SiLU activations; the final tanh bounds
ℓ to [-1, 1] (footnote 4). The two kinds differ only in their training loss
(`margins.classifier.hinge_sign_loss` vs `margins.smooth.wgan_gp_loss`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from latentshield.margins.base import Margin


class MLPMargin(Margin):
    """ℓ(z) = tanh(MLP(z)): features (B, F) → (B,) in [-1, 1]; takes no constraint."""

    constraint_dim = None

    def __init__(self, feature_dim: int, hidden: Sequence[int] = (512, 512),
                 kind: str = "classifier") -> None:
        super().__init__()
        if kind not in ("classifier", "gp"):
            raise ValueError(f"MLPMargin kind must be 'classifier' or 'gp', got {kind!r}")
        self.kind = kind  # type: ignore[misc]  # an instance attribute shadowing the ClassVar
        self.feature_dim = int(feature_dim)
        self.hidden = tuple(int(h) for h in hidden)
        widths = (self.feature_dim, *self.hidden)
        layers = [m for d, h in zip(widths[:-1], widths[1:], strict=True)
                  for m in (nn.Linear(d, h), nn.SiLU())]
        self.net = nn.Sequential(*layers, nn.Linear(widths[-1], 1))

    def margin(self, features: torch.Tensor, constraint: torch.Tensor | None) -> torch.Tensor:
        return torch.tanh(self.net(features)).squeeze(-1)

