"""The constraint-conditioned filter of anysafe-paper eq. (8), and its δ convention.

anysafe eq. (8) keeps the nominal while V(f_z(z, a_nom); z_c) > δ (+ a run-time margin, §V-A):

    a_exec = a_nom            if V_train(f_z(z, a_nom); z_c) > τ,
             π_safe(z; z_c)   otherwise,          τ = (δ − δ_train) + margin,

with V_train(z'; z_c) = Q(z', π_safe(z'; z_c); z_c) read through one imagined step of the world
model (`ImaginedValueScorer`): the least-restrictive filter
(`filters.least_restrictive.LeastRestrictiveFilter`) with the threshold τ, tested strictly.

The δ convention, in one place (`value_threshold`). δ is a threshold on the similarity margin
ℓ̃(z; z_c) = −cos(Ẽ(z), Ẽ(z_c)) (anysafe eq. 4–5: failure where ℓ̃ ≤ δ), e.g. the conformal δ
calibrated for a radius of 0.3 / 0.4 / 0.5 m (`margins.calibrate`). A value run does not learn
on ℓ̃ itself but on the δ_train-shifted margin of `margins.projector.SimilarityMargin`,

    ℓ_train(z; z_c) = clip(ℓ̃(z; z_c) − δ_train, −1, 1),

whose zero level is ℓ̃ = δ_train; δ_train is the run's ``margin_delta`` (`ValueRun.delta`, by
default the nominal δ of the constraint radius, `margins.projector.nominal_delta`). By anysafe's
Theorem 1 (eq. 14) the learned value is then V_train = V − δ_train, V the value of the raw ℓ̃, so
the test V > δ + margin of eq. (8) reads V_train > (δ − δ_train) + margin: the filter applies only
the *difference* between the requested δ and the one the value learned with. Passing the
calibrated δ as a threshold on V_train directly would shift twice (with δ_train ≈ −0.82 the test
always passes and the filter never intervenes). The identity is exact where the clip does not
bind, V_train ∈ (−1, 1), i.e. for δ − δ_train + margin inside (−1, 1); beyond it the learned
value saturates and the test always (≤ −1) or never (≥ 1) passes.

``train_delta = 0`` (the default of the constructor) means the value was learned on the
unshifted ℓ̃, and then τ = δ + margin as eq. (8) is written; `from_value_run` reads δ_train from
the run. The comparison is strict, as in eq. (8); a non-finite value counts as unsafe.

The constraint embedding z_c (C,) and its δ are inputs: encode the constraint observation and
calibrate δ elsewhere, then pass both here (or to `set_constraint` for a new constraint). Where
it enters, z_c is checked against the ``constraint_dim`` its critic and actor declare: a size
mismatch is a `FilterInputError` naming both sizes (not a matmul error on the first call), and
a constraint *image* is refused with a pointer to `margins.ConstraintLibrary.register`, which
encodes uint8 (S, S, 3) images.
"""

from __future__ import annotations

from typing import Any

from latentshield.config import real
from latentshield.filters.base import ActionSampler, ActionScorer, Actor, Critic
from latentshield.filters.least_restrictive import LeastRestrictiveFilter
from latentshield.filters.scoring import ImaginedValueScorer
from latentshield.worldmodels.base import WorldModel

_finite = real(as_float=True)


def value_threshold(delta: float, train_delta: float = 0.0, margin: float = 0.1) -> float:
    """τ = (δ − δ_train) + margin: the threshold on a learned value V_train for a requested δ.

    delta: δ on the similarity margin ℓ̃ = −cos (failure where ℓ̃ ≤ δ, e.g. a conformal δ);
    train_delta: δ_train, the shift of the margin the value learned on, ℓ_train = ℓ̃ − δ_train
    (`ValueRun.delta`; 0 for a value of the unshifted ℓ̃); margin: anysafe's run-time addition
    (§V-A, 0.1). Since V_train = V − δ_train (anysafe Theorem 1), V > δ + margin ⇔ V_train > τ.
    E.g. δ = δ_train gives τ = margin; a larger δ (a larger failure set) a stricter τ.
    """
    return (_finite("delta", delta) - _finite("train_delta", train_delta)) \
        + _finite("margin", margin)


class ConstraintConditionedFilter(LeastRestrictiveFilter):
    """Keep the nominal while its imagined successor's value exceeds (δ − δ_train) + margin.

    constraint: z_c (C,); delta: δ on the similarity margin (e.g. calibrated for a radius);
    margin: the run-time addition (0.1); train_delta: δ_train of the value run the critic and
    actor come from (0.0: learned on the unshifted margin). See the module docstring;
    `from_value_run` takes δ_train from the run. A `LeastRestrictiveFilter` whose ``eps`` and
    `threshold` are τ = (δ − δ_train) + margin, which the nominal's imagined value must strictly
    exceed. fallback_sampler, fallback_scorer, fallback_commit, fallback_rule, hysteresis: as
    for `LeastRestrictiveFilter` (no sampler: π_safe).
    """

    kind = "constraint_conditioned"
    strict = True

    def __init__(self, world_model: WorldModel, critic: Critic, actor: Actor, *,
                 constraint: Any, delta: float, margin: float = 0.1, train_delta: float = 0.0,
                 scorer: ActionScorer | None = None, chunk_size: int | None = 1024,
                 fallback_sampler: ActionSampler | None = None,
                 fallback_scorer: ActionScorer | None = None,
                 fallback_commit: float | None = None, fallback_rule: str = "best",
                 hysteresis: float | None = None) -> None:
        if constraint is None:
            raise ValueError("ConstraintConditionedFilter needs a constraint embedding (C,)")
        tau = value_threshold(delta, train_delta, margin)  # checks all three
        if scorer is None:
            scorer = ImaginedValueScorer(world_model, critic, actor, chunk_size=chunk_size)
        super().__init__(world_model, critic, actor, eps=tau, scorer=scorer,
                         constraint=constraint, fallback_sampler=fallback_sampler,
                         fallback_scorer=fallback_scorer, fallback_commit=fallback_commit,
                         fallback_rule=fallback_rule, hysteresis=hysteresis)
        self.delta = float(delta)
        self.train_delta = float(train_delta)
        self.margin = float(margin)

    @classmethod
    def from_value_run(cls, value_run: Any, constraint: Any, delta: float, *,
                       margin: float = 0.1, scorer: ActionScorer | None = None,
                       chunk_size: int | None = 1024,
                       fallback_sampler: ActionSampler | None = None,
                       fallback_scorer: ActionScorer | None = None,
                       fallback_commit: float | None = None, fallback_rule: str = "best",
                       hysteresis: float | None = None) -> ConstraintConditionedFilter:
        """The filter of a constraint-conditioned `ValueRun` (`reach.run.load_value_run`): its
        world model, critic and safety actor, with δ_train = ``value_run.delta``."""
        if not getattr(value_run, "conditioned", False):
            raise ValueError(f"value run {getattr(value_run, 'path', '?')} is not "
                             "constraint-conditioned (train it with conditioned=True)")
        return cls(value_run.world_model, value_run.critic, value_run.actor,
                   constraint=constraint, delta=delta, margin=margin,
                   train_delta=float(value_run.delta), scorer=scorer, chunk_size=chunk_size,
                   fallback_sampler=fallback_sampler, fallback_scorer=fallback_scorer,
                   fallback_commit=fallback_commit, fallback_rule=fallback_rule,
                   hysteresis=hysteresis)

    def set_constraint(self, constraint: Any, delta: float) -> None:  # type: ignore[override]
        """Condition on a new constraint embedding (C,) with its own δ (δ_train stays)."""
        if constraint is None:
            raise ValueError("ConstraintConditionedFilter needs a constraint embedding (C,)")
        delta = _finite("delta", delta)
        super().set_constraint(constraint)
        self.delta = delta
        self.eps = value_threshold(delta, self.train_delta, self.margin)
