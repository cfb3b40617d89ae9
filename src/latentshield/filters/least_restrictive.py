"""The least-restrictive (switching) filter, latent-cbf-paper §6.1:

    a* = π_safe(z)   if Q(z, a_nom) < ε,
         a_nom       otherwise.

A nominal whose score equals ε is kept; a non-finite score counts as unsafe. The score is
model-free Q(z, a) by default; pass an `ImaginedValueScorer` to judge V(f_z(z, a_nom)) instead.

The fallback is the safety actor π_safe(z) (the paper's). With a ``fallback_sampler`` (e.g.
`GridSampler`) a refused nominal is replaced by the best-scoring of its samples instead,
argmax_i s(z, a_i): the same scorer maximised over explicit samples rather than through the
actor's approximation of the argmax (with `GridSampler` the samples include π_safe, so the
choice scores at least as well as π_safe). The samples are scored only when the nominal is
refused, by ``fallback_scorer`` where given (e.g. `filters.lookahead.HeldActionLookahead`, which
holds each sample for several imagined steps), else by the filter's own scorer. Among samples
within 1e-6 of the best score, the one nearest the nominal wins.

``fallback_commit`` c ≥ 0 (None: off) keeps a fallback it has chosen: on consecutive refused
steps the sample nearest the previous step's fallback action wins while it scores within c of
the best. Without it, a car heading straight at a constraint, where turning either way scores
about the same, can flip between full left and full right every few steps and drive through
(docs/safe-and-successful.md, "Committing to a fallback").

``fallback_rule`` says which sample replaces a refused nominal: "best" (the default, above) the
best-scoring one; "nearest" the sample nearest the nominal among those that pass the
threshold the nominal failed (s_i ≥ τ, > τ where `strict`), the least change that the scorer
calls safe, as the sampled CBF's objective asks; when no sample passes, the best-scoring one
(committed as above). Where the best fallback drives the robot as far from danger as it can
(out of the arena, off its task), the nearest keeps as much of the nominal as is safe
(docs/safe-and-successful.md, "The nearest safe fallback").
``hysteresis`` h ≥ 0 (None: off) raises the bar for a nominal coming back: after a refused step
the nominal must score τ + h (exceed it where `strict`) to be kept again; a kept nominal or a
reset lowers it to τ. A switching filter whose nominal drives at the danger again as soon as it
has been turned away gets a chance to miss on every return; with h it returns only when it is
clearly safe (docs/safe-and-successful.md, "What the filter sees along its own episodes").
The constraint-conditioned filter of anysafe eq. (8)
(`filters.constraint_conditioned.ConstraintConditionedFilter`) is this filter with another
threshold, (δ − δ_train) + margin, tested strictly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from latentshield.filters.admissibility import check_eps, is_finite_real, nearest_feasible
from latentshield.filters.base import ActionSampler, ActionScorer, Actor, Critic, Decision
from latentshield.filters.latent import LatentFilter
from latentshield.filters.scoring import QScorer
from latentshield.worldmodels.base import LatentState, WorldModel

#: which sample replaces a refused nominal (module docstring)
FALLBACK_RULES = ("best", "nearest")


def check_offset(name: str, value: float | None) -> None:
    """A score offset (``fallback_commit``, ``hysteresis``): None or a finite number ≥ 0."""
    if value is not None and (not is_finite_real(value) or value < 0):
        raise ValueError(f"{name} must be a finite score ≥ 0, got {value!r}")


class LeastRestrictiveFilter(LatentFilter):
    """Switch to the safety policy when the nominal action scores below ε.

    ``eps=-math.inf`` never intervenes: a monitor that still reports values.
    fallback_sampler: None (π_safe replaces a refused nominal) or a sampler whose best-scoring
    sample does, scored by ``fallback_scorer`` (default: the filter's scorer; module docstring).
    fallback_commit: keep the previous step's fallback within this score of the best (module
    docstring; None: off). fallback_rule: "best" or "nearest" (module docstring).
    hysteresis: after a refused step the nominal must score this much above ε (module
    docstring; None: off).
    """

    kind = "least_restrictive"
    #: whether a nominal scoring exactly the threshold is refused (score > τ, not ≥)
    strict = False

    def __init__(self, world_model: WorldModel, critic: Critic, actor: Actor, *, eps: float,
                 scorer: ActionScorer | None = None, constraint: Any = None,
                 fallback_sampler: ActionSampler | None = None,
                 fallback_scorer: ActionScorer | None = None,
                 fallback_commit: float | None = None, fallback_rule: str = "best",
                 hysteresis: float | None = None) -> None:
        eps = check_eps(eps, monitor=True)
        if fallback_rule not in FALLBACK_RULES:
            raise ValueError(f"fallback_rule must be one of {FALLBACK_RULES}, got "
                             f"{fallback_rule!r}")
        if fallback_rule != "best" and fallback_sampler is None:
            raise ValueError("fallback_rule chooses among a fallback_sampler's samples: give one")
        scorer = QScorer(critic) if scorer is None else scorer
        for name, obj in (("fallback_sampler", fallback_sampler),
                          ("fallback_scorer", fallback_scorer)):
            if obj is not None and not callable(obj):
                raise TypeError(f"{name} must be callable, got {type(obj).__name__}")
        if fallback_scorer is not None and fallback_sampler is None:
            raise ValueError("fallback_scorer scores the fallback_sampler's samples: give both")
        if fallback_commit is not None and fallback_sampler is None:
            raise ValueError("fallback_commit keeps a fallback_sampler's choice: give both")
        check_offset("fallback_commit", fallback_commit)
        check_offset("hysteresis", hysteresis)
        super().__init__(world_model, critic, actor, scorer=scorer, constraint=constraint)
        self.eps = float(eps)
        self.fallback_sampler = fallback_sampler
        self.fallback_scorer = fallback_scorer
        self.fallback_commit = None if fallback_commit is None else float(fallback_commit)
        self.fallback_rule = fallback_rule
        self.hysteresis = None if hysteresis is None else float(hysteresis)
        self._last_fallback: torch.Tensor | None = None  # the committed step's, if it fell back
        self._pending_fallback: torch.Tensor | None = None
        self._refused = self._pending_refused = False  # whether the committed step fell back

    def _reset(self, obs: dict[str, np.ndarray]) -> None:
        super()._reset(obs)
        self._last_fallback = self._pending_fallback = None
        self._refused = self._pending_refused = False

    def _commit(self, action: torch.Tensor) -> None:
        super()._commit(action)
        self._last_fallback, self._pending_fallback = self._pending_fallback, None
        self._refused, self._pending_refused = self._pending_refused, False

    @property
    def threshold(self) -> float:
        """τ = ε, the score the nominal must reach (exceed, where `strict`)."""
        return self.eps

    def _choose(self, state: LatentState, features: torch.Tensor, nominal: torch.Tensor,
                safe: torch.Tensor) -> Decision:
        scores, v = self._score(state, features, torch.stack([nominal, safe]), safe)
        s_nom, s_safe, v = torch.stack([scores[0], scores[1], v]).tolist()
        tau = self.threshold
        if self.hysteresis is not None and self._refused:
            tau += self.hysteresis
        keep = s_nom > tau if self.strict else s_nom >= tau  # False for NaN
        action, value, n = (nominal, s_nom, 1) if keep else (safe, s_safe, 1)
        if not keep and self.fallback_sampler is not None:
            action, value, n = self._best_sample(state, features, nominal, safe, tau)
        self._pending_refused = not keep
        if self.fallback_commit is not None:
            self._pending_fallback = None if keep else action.detach().clone()
        return Decision(action=action, value=value, nominal_value=s_nom, safe_value=v,
                        threshold=tau, n_samples=n, fallback=not keep)

    def _best_sample(self, state: LatentState, features: torch.Tensor, nominal: torch.Tensor,
                     safe: torch.Tensor, tau: float) -> tuple[torch.Tensor, float, int]:
        """The fallback sampler's chosen sample (non-finite scores never win; `fallback_rule`,
        whose "nearest" asks a score above this step's threshold tau): (action, its score, the
        number of samples); π_safe when every score is non-finite."""
        samples = self._samples(self.fallback_sampler, nominal, safe)
        scores, _ = self._score(state, features, samples, safe, self.fallback_scorer)
        scores = torch.where(torch.isfinite(scores), scores, torch.full_like(scores, -torch.inf))
        top = scores.max()
        if not torch.isfinite(top):
            return safe, float("nan"), int(samples.shape[0])
        if self.fallback_rule == "nearest":
            near = nearest_feasible(samples, scores > tau if self.strict else scores >= tau,
                                    nominal.float())
            if near is not None:
                return samples[near], float(scores[near]), int(samples.shape[0])
        # ties (within 1e-6 of the best): the sample nearest the nominal
        best = nearest_feasible(samples, scores >= top - 1e-6, nominal.float())
        if self.fallback_commit is not None and self._last_fallback is not None:
            kept = nearest_feasible(samples, torch.isfinite(scores),
                                    self._last_fallback.to(samples).float())
            if scores[kept] >= top - self.fallback_commit:
                best = kept
        return samples[best], float(scores[best]), int(samples.shape[0])
