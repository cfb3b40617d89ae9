"""The constraint-conditioned filter of anysafe-paper eq. (8):

    a_exec = a_nom            if V(f_z(z, a_nom); z_c) > δ + margin,
             π_safe(z; z_c)   otherwise,

with V(z'; z_c) = Q(z', π_safe(z'; z_c); z_c) read through one imagined step of the world model
(`ImaginedValueScorer`). δ is the threshold calibrated for this constraint (conformal, see the
margins stage) and `margin` the small run-time addition of anysafe §V-A (0.1). The comparison is
strict, as in eq. (8); a non-finite value counts as unsafe.

The constraint embedding z_c (C,) and its δ are inputs: encode the constraint observation and
calibrate δ elsewhere, then pass both here (or to `set_constraint` for a new constraint).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from latentshield.filters.base import ActionScorer, Actor, Critic, Decision
from latentshield.filters.latent import LatentFilter
from latentshield.filters.scoring import ImaginedValueScorer
from latentshield.worldmodels.base import LatentState, WorldModel


def _finite(name: str, value: Any) -> float:
    if not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


class ConstraintConditionedFilter(LatentFilter):
    """Keep the nominal while its imagined successor stays above δ + margin for constraint z_c."""

    kind = "constraint_conditioned"

    def __init__(self, world_model: WorldModel, critic: Critic, actor: Actor, *,
                 constraint: Any, delta: float, margin: float = 0.1,
                 scorer: ActionScorer | None = None, chunk_size: int | None = 1024) -> None:
        if constraint is None:
            raise ValueError("ConstraintConditionedFilter needs a constraint embedding (C,)")
        if scorer is None:
            scorer = ImaginedValueScorer(world_model, critic, actor, chunk_size=chunk_size)
        super().__init__(world_model, critic, actor, scorer=scorer, constraint=constraint)
        self.delta = _finite("delta", delta)
        self.margin = _finite("margin", margin)

    def set_constraint(self, constraint: Any, delta: float) -> None:  # type: ignore[override]
        """Condition on a new constraint embedding (C,) with its own calibrated δ."""
        if constraint is None:
            raise ValueError("ConstraintConditionedFilter needs a constraint embedding (C,)")
        delta = _finite("delta", delta)
        super().set_constraint(constraint)
        self.delta = delta

    @property
    def threshold(self) -> float:
        """δ + margin: the imagined value the nominal must strictly exceed."""
        return self.delta + self.margin

    def _choose(self, state: LatentState, features: torch.Tensor, nominal: torch.Tensor,
                safe: torch.Tensor) -> Decision:
        scores, v = self._score(state, features, torch.stack([nominal, safe]), safe)
        v_nom, v_safe, v = torch.stack([scores[0], scores[1], v]).tolist()
        keep = v_nom > self.threshold  # False for NaN
        return Decision(
            action=nominal if keep else safe,
            value=v_nom if keep else v_safe,
            nominal_value=v_nom,
            safe_value=v,
            threshold=self.threshold,
            n_samples=1,
            fallback=not keep,
        )
