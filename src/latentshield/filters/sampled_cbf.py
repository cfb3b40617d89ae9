"""The sampled discrete-time CBF filter, latent-cbf-paper eq. (5) solved as in §9.6 eq. (10)–(11).

Each step: samples a_1..a_N = sampler(a_nom, π_safe(z)); scores s_i (model-free Q(z, a_i), or
model-based V(f_z(z, a_i)) with `ModelBasedCBFFilter`); V(z) = Q(z, π_safe(z)); the feasible set
is {a_i : s_i − ε ≥ α (V(z) − ε)} (`cbf_feasible`, additive form, correct for V(z) < 0); the
executed action is the feasible sample nearest to a_nom (`nearest_feasible`), or π_safe(z) when
no sample is feasible. Only the sampler's samples are candidates, so a sampler should include
the nominal (both library samplers do) for the filter to leave a safe nominal untouched.

All N samples, the nominal and the safe action are scored in one scorer call (one critic call
for the model-free scorer).
"""

from __future__ import annotations

from typing import Any

import torch

from latentshield.filters.admissibility import (
    cbf_feasible,
    cbf_threshold,
    check_alpha_eps,
    nearest_feasible,
)
from latentshield.filters.base import ActionSampler, ActionScorer, Actor, Critic, Decision
from latentshield.filters.latent import LatentFilter
from latentshield.filters.samplers import GridSampler
from latentshield.filters.scoring import ImaginedValueScorer, QScorer
from latentshield.worldmodels.base import LatentState, WorldModel


class SampledCBFFilter(LatentFilter):
    """The feasible sample nearest the nominal; π_safe when none is feasible.

    sampler defaults to `GridSampler(action_dim, 25)` (25 + 2 samples for 1-D actions, as in
    the paper's simulation); scorer defaults to the model-free `QScorer(critic)`.
    """

    kind = "sampled_cbf"

    def __init__(self, world_model: WorldModel, critic: Critic, actor: Actor, *, eps: float,
                 alpha: float, sampler: ActionSampler | None = None,
                 scorer: ActionScorer | None = None, constraint: Any = None) -> None:
        check_alpha_eps(alpha, eps)
        scorer = QScorer(critic) if scorer is None else scorer
        super().__init__(world_model, critic, actor, scorer=scorer, constraint=constraint)
        self.eps = float(eps)
        self.alpha = float(alpha)
        self.sampler = sampler if sampler is not None else GridSampler(self.action_dim, 25)
        if not callable(self.sampler):
            raise TypeError(f"sampler must be callable, got {type(self.sampler).__name__}")

    def _choose(self, state: LatentState, features: torch.Tensor, nominal: torch.Tensor,
                safe: torch.Tensor) -> Decision:
        samples = self._samples(self.sampler, nominal, safe)
        n = samples.shape[0]
        actions = torch.cat([samples, nominal[None], safe[None]])
        scores, v = self._score(state, features, actions, safe)
        feasible = cbf_feasible(scores[:n], v, self.alpha, self.eps)
        index = nearest_feasible(samples, feasible, nominal)
        pick = n + 1 if index is None else index  # row n + 1 is the safe action
        return self._decision(samples, safe, index, scores[pick], scores[n], v,
                              feasible.sum().to(scores.dtype))

    def _decision(self, samples: torch.Tensor, safe: torch.Tensor, index: int | None,
                  value: torch.Tensor, nominal_value: torch.Tensor, v: torch.Tensor,
                  n_feasible: torch.Tensor) -> Decision:
        """The `Decision` for executing ``samples[index]`` (π_safe when `index` is None), from
        scalar tensors: the executed action's value, Q(z, a_nom), V(z) and the feasible count
        (read back to the host in one transfer)."""
        value_f, q_nom, v_float, count = torch.stack(
            [value, nominal_value, v, n_feasible.to(value.dtype)]).tolist()
        return Decision(
            action=safe if index is None else samples[index],
            value=value_f,
            nominal_value=q_nom,
            safe_value=v_float,
            threshold=cbf_threshold(v_float, self.alpha, self.eps),
            n_feasible=int(count),
            n_samples=samples.shape[0],
            fallback=index is None,
        )


class ModelBasedCBFFilter(SampledCBFFilter):
    """`SampledCBFFilter` scoring each sample by imagination: V(f_z(z, a)) = Q(z', π_safe(z')).

    chunk_size bounds how many samples are imagined at once (memory); autocast as in
    `latentshield.filters.scoring`.
    """

    kind = "model_based_cbf"

    def __init__(self, world_model: WorldModel, critic: Critic, actor: Actor, *, eps: float,
                 alpha: float, sampler: ActionSampler | None = None,
                 chunk_size: int | None = 1024, autocast: torch.dtype | None = None,
                 constraint: Any = None) -> None:
        scorer = ImaginedValueScorer(world_model, critic, actor, chunk_size=chunk_size,
                                     autocast=autocast)
        super().__init__(world_model, critic, actor, eps=eps, alpha=alpha, sampler=sampler,
                         scorer=scorer, constraint=constraint)
