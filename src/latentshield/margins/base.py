"""The one interface of a margin function ℓ over world-model features.

Shapes: B batch, F feature dims, C constraint dims.

    margin(features (B, F), constraint (B, C) | (1, C) | None) → (B,) in [-1, 1]

Sign convention, shared by the whole library: ℓ(z) < 0 inside the failure set (the latent
failure set is F_z = {z : ℓ(z) < 0}) and ℓ(z) ≥ 0 outside, as in latent-cbf-paper §4. Margins
are bounded (tanh or a clip) so that the discounted safety Bellman equation has a unique fixed
point. They are trained on frozen (detached) world-model features; a margin never back-propagates
into the world model.

An unconditioned margin (classifier, smooth) has ``constraint_dim = None`` and refuses a
constraint; a constraint-parameterised one (the similarity margin of anysafe) has
``constraint_dim = C`` and needs one. A (1, C) constraint is broadcast over the batch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

import torch
from torch import nn


class Margin(nn.Module, ABC):
    """A bounded margin ℓ(z[; z_c]) over world-model features, negative inside failure."""

    #: the margin's kind, the name of its run format ("classifier", "gp", "projector").
    kind: ClassVar[str]
    #: feature size F it reads.
    feature_dim: int
    #: constraint size C, or None for an unconditioned margin.
    constraint_dim: int | None = None

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def check_inputs(self, features: torch.Tensor, constraint: torch.Tensor | None
                     ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Validate shapes and move inputs to the margin's device (float32)."""
        if not isinstance(features, torch.Tensor) or features.ndim != 2 \
                or features.shape[1] != self.feature_dim:
            shape = tuple(features.shape) if isinstance(features, torch.Tensor) else features
            raise ValueError(f"{self.kind} margin: features must be (B, {self.feature_dim}), "
                             f"got {shape}")
        features = features.to(self.device, torch.float32)
        if self.constraint_dim is None:
            if constraint is not None:
                raise ValueError(f"the {self.kind} margin takes no constraint; pass None")
            return features, None
        if constraint is None:
            raise ValueError(f"the {self.kind} margin needs a constraint (B, "
                             f"{self.constraint_dim}) or (1, {self.constraint_dim})")
        if constraint.ndim == 1:
            constraint = constraint[None]
        b = features.shape[0]
        if constraint.ndim != 2 or constraint.shape[1] != self.constraint_dim \
                or constraint.shape[0] not in (1, b):
            raise ValueError(f"{self.kind} margin: constraint must be ({b}, "
                             f"{self.constraint_dim}) or (1, {self.constraint_dim}), got "
                             f"{tuple(constraint.shape)}")
        return features, constraint.to(self.device, torch.float32).expand(b, -1)

    def forward(self, features: torch.Tensor, constraint: torch.Tensor | None = None
                ) -> torch.Tensor:
        """features (B, F), constraint (B, C) | (1, C) | None → ℓ (B,) in [-1, 1]."""
        features, constraint = self.check_inputs(features, constraint)
        return self.margin(features, constraint)

    @abstractmethod
    def margin(self, features: torch.Tensor, constraint: torch.Tensor | None) -> torch.Tensor:
        """The margin on already checked inputs: (B, F), (B, C) | None → (B,)."""
