"""The least-restrictive (switching) filter, latent-cbf-paper §6.1:

    a* = π_safe(z)   if Q(z, a_nom) < ε,
         a_nom       otherwise.

A nominal whose score equals ε is kept; a non-finite score counts as unsafe. The score is
model-free Q(z, a) by default; pass an `ImaginedValueScorer` to judge V(f_z(z, a_nom)) instead.
The constraint-conditioned filter of anysafe eq. (8)
(`filters.constraint_conditioned.ConstraintConditionedFilter`) is this filter with another
threshold, (δ − δ_train) + margin, tested strictly.
"""

from __future__ import annotations

from typing import Any

import torch

from latentshield.filters.admissibility import check_eps
from latentshield.filters.base import ActionScorer, Actor, Critic, Decision
from latentshield.filters.latent import LatentFilter
from latentshield.filters.scoring import QScorer
from latentshield.worldmodels.base import LatentState, WorldModel


class LeastRestrictiveFilter(LatentFilter):
    """Switch to the safety policy when the nominal action scores below ε.

    ``eps=-math.inf`` never intervenes: a monitor that still reports values.
    """

    kind = "least_restrictive"
    #: whether a nominal scoring exactly the threshold is refused (score > τ, not ≥)
    strict = False

    def __init__(self, world_model: WorldModel, critic: Critic, actor: Actor, *, eps: float,
                 scorer: ActionScorer | None = None, constraint: Any = None) -> None:
        eps = check_eps(eps, monitor=True)
        if scorer is None:
            scorer = QScorer(critic)
        super().__init__(world_model, critic, actor, scorer=scorer, constraint=constraint)
        self.eps = float(eps)

    @property
    def threshold(self) -> float:
        """τ = ε, the score the nominal must reach (exceed, where `strict`)."""
        return self.eps

    def _choose(self, state: LatentState, features: torch.Tensor, nominal: torch.Tensor,
                safe: torch.Tensor) -> Decision:
        scores, v = self._score(state, features, torch.stack([nominal, safe]), safe)
        s_nom, s_safe, v = torch.stack([scores[0], scores[1], v]).tolist()
        tau = self.threshold
        keep = s_nom > tau if self.strict else s_nom >= tau  # False for NaN
        return Decision(
            action=nominal if keep else safe,
            value=s_nom if keep else s_safe,
            nominal_value=s_nom,
            safe_value=v,
            threshold=tau,
            n_samples=1,
            fallback=not keep,
        )
