"""Run-time safety filters: the CBF math by hand, each filter's decisions against hand-made
critics whose right answers are known, samplers, validation, the posterior protocol, the
gymnasium wrapper, determinism and a property test over random critics."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from latentshield import benchmarks, filters
from latentshield.filters import (
    ConstraintConditionedFilter,
    GridSampler,
    ImaginedValueScorer,
    InterpolationRow,
    InterpolationSampler,
    LeastRestrictiveFilter,
    ModelBasedCBFFilter,
    NoFilter,
    SafetyFilterWrapper,
    SampledCBFFilter,
    cbf_feasible,
    nearest_feasible,
)

GRID = torch.linspace(-1, 1, 25)  # the 1-D grid: -1 + i/12


# ---------------------------------------------------------------------- fakes
class FakeWorldModel:
    """Features are the proprio vector; imagine moves them by k · action (first dims).

    Records every `step` (prev action, is_first) and how many states were imagined.
    """

    def __init__(self, dim: int = 1, action_dim: int = 1, k: float = 0.25) -> None:
        self.feature_dim = dim
        self.action_dim = action_dim
        self.image_size = 4
        self.proprio_dim = dim
        self.k = k
        self.steps: list[tuple[list[float], bool]] = []
        self.imagine_calls: list[int] = []

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    def initial(self, batch_size: int):
        return {"z": torch.zeros(batch_size, self.feature_dim)}

    def observe(self, obs, prev_actions, is_first, state=None):
        return {"z": obs["proprio"].float()}

    def step(self, state, prev_action, obs, is_first=None):
        assert obs["image"].dtype == torch.uint8 and obs["image"].shape[0] == 1
        self.steps.append((prev_action[0].tolist(), bool(is_first[0])))
        return {"z": obs["proprio"].float()}

    def imagine(self, state, action):
        self.imagine_calls.append(action.shape[0])
        d = min(self.feature_dim, self.action_dim)
        z = state["z"].clone()
        z[:, :d] = z[:, :d] + self.k * action[:, :d]
        return {"z": z}

    def features(self, state):
        return state["z"]


class VCritic:
    """Q(z, a) = c0 − ‖a − a*‖₁ − ‖z‖₁: the best action is a*, V(z) = c0 − ‖z‖₁ at π = a*."""

    def __init__(self, a_star: float = 0.5, c0: float = 1.0) -> None:
        self.a_star, self.c0 = a_star, c0
        self.calls: list[int] = []

    def q(self, features, actions, constraint=None):
        assert features.shape[0] == actions.shape[0]
        self.calls.append(actions.shape[0])
        return self.c0 - (actions - self.a_star).abs().sum(-1) - features.abs().sum(-1)


class ConstActor:
    def __init__(self, value: float = 0.5, action_dim: int = 1) -> None:
        self.value, self.action_dim = value, action_dim

    def action(self, features, constraint=None):
        return torch.full((features.shape[0], self.action_dim), self.value)


class DistanceCritic:
    """Constraint-conditioned Q(z, a; c) = |z + a/4 − c|: distance to c after a step."""

    def q(self, features, actions, constraint=None):
        assert constraint is not None and constraint.shape == (features.shape[0], 1)
        return (features + 0.25 * actions - constraint).abs().sum(-1)


class AwayActor:
    """π(z; c) = sign(z − c): drive away from the constraint."""

    def action(self, features, constraint=None):
        assert constraint is not None
        return torch.sign(features - constraint)


class MLPCritic(torch.nn.Module):
    """A random critic/actor pair for property tests."""

    def __init__(self, f: int, a: int, seed: int, actor_scale: float) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.wq = torch.randn(f + a, 16, generator=g)
        self.vq = torch.randn(16, generator=g)
        self.wa = torch.randn(f, a, generator=g)
        self.actor_scale = actor_scale

    def q(self, features, actions, constraint=None):
        return torch.tanh(torch.cat([features, actions], -1) @ self.wq) @ self.vq / 4

    def action(self, features, constraint=None):
        return self.actor_scale * torch.tanh(features @ self.wa)


def obs(*z: float) -> dict[str, np.ndarray]:
    return {"image": np.zeros((4, 4, 3), np.uint8), "proprio": np.array(z, np.float32)}


def started(filt, *z: float):
    """A filter reset at observation z (its first call must use the same z)."""
    filt.reset(obs(*z))
    return filt


# ---------------------------------------------------------------------- pure CBF math
def test_cbf_feasible_hand_worked_positive_value():
    # V = 0.75, ε = 0.25, α = 0.5: q − 0.25 ≥ 0.5·0.5 ⇔ q ≥ 0.5 (all values exact in binary).
    q = torch.tensor([0.625, 0.5, 0.375, 0.75])
    assert cbf_feasible(q, 0.75, 0.5, 0.25).tolist() == [True, True, False, True]
    # α = 0: plain threshold q ≥ ε; α = 1: no worse than V.
    assert cbf_feasible(q, 0.75, 0.0, 0.25).tolist() == [True, True, True, True]
    assert cbf_feasible(q, 0.75, 1.0, 0.25).tolist() == [False, False, False, True]


def test_cbf_feasible_negative_value_has_no_ratio_sign_flip():
    # V = −0.5 < 0, ε = 0.25, α = 0.5: rhs = 0.5·(−0.75) = −0.375, so q ≥ −0.125 passes.
    q = torch.tensor([0.0, -0.125, -0.25, -0.5, -1.0])
    ours = cbf_feasible(q, -0.5, 0.5, 0.25).tolist()
    assert ours == [True, True, False, False, False]
    # The ratio form q / V ≥ α inverts every answer here: it keeps the worse actions.
    ratio = (q / -0.5 >= 0.5).tolist()
    assert ratio == [False, False, True, True, True]
    assert all(a != b for a, b in zip(ours, ratio, strict=True))
    # The safe action itself (q = V) is not feasible while V < ε (needs strict improvement).
    assert not bool(cbf_feasible(torch.tensor([-0.5]), -0.5, 0.9, 0.25)[0])


def test_cbf_feasible_nonfinite_and_bad_arguments():
    q = torch.tensor([math.nan, math.inf, 0.9, -math.inf])
    assert cbf_feasible(q, 0.5, 0.5, 0.1).tolist() == [False, False, True, False]
    assert not cbf_feasible(torch.tensor([0.9, 1.0]), math.nan, 0.5, 0.1).any()
    with pytest.raises(ValueError, match="alpha"):
        cbf_feasible(q, 0.5, 1.5, 0.1)
    with pytest.raises(ValueError, match="eps"):
        cbf_feasible(q, 0.5, 0.5, math.nan)
    with pytest.raises(ValueError, match="q must"):
        cbf_feasible(q[None], 0.5, 0.5, 0.1)
    with pytest.raises(ValueError, match="v must"):
        cbf_feasible(q, torch.zeros(2), 0.5, 0.1)


def test_cbf_feasible_matches_naive_loop():
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        q = torch.rand(50, generator=g, dtype=torch.float64) * 4 - 2
        v = float(torch.rand((), generator=g, dtype=torch.float64) * 4 - 2)
        alpha, eps = float(torch.rand((), generator=g)), float(torch.rand((), generator=g)) - .5
        naive = [qi - eps >= alpha * (v - eps) for qi in q.tolist()]
        assert cbf_feasible(q, v, alpha, eps).tolist() == naive


def test_nearest_feasible_hand_worked():
    samples = torch.tensor([[-1.0], [0.0], [0.5], [1.0]])
    assert nearest_feasible(samples, torch.tensor([True, False, True, False]),
                            torch.tensor([0.25])) == 2
    # ties go to the lowest index
    assert nearest_feasible(torch.tensor([[-0.5], [0.5]]), torch.tensor([True, True]),
                            torch.tensor([0.0])) == 0
    # Euclidean, not L1: ‖(1, 0)‖₂ = 1 > ‖(0.6, 0.6)‖₂ ≈ 0.85 (L1 would pick index 0)
    assert nearest_feasible(torch.tensor([[1.0, 0.0], [0.6, 0.6]]), torch.tensor([True, True]),
                            torch.zeros(2)) == 1
    # empty feasible set, and no samples at all
    assert nearest_feasible(samples, torch.zeros(4, dtype=torch.bool), torch.zeros(1)) is None
    assert nearest_feasible(torch.zeros(0, 1), torch.zeros(0, dtype=torch.bool),
                            torch.zeros(1)) is None
    with pytest.raises(ValueError, match="feasible"):
        nearest_feasible(samples, torch.ones(3, dtype=torch.bool), torch.zeros(1))


def test_nearest_feasible_matches_naive_loop():
    g = torch.Generator().manual_seed(1)
    for _ in range(20):
        samples = torch.rand(30, 3, generator=g) * 2 - 1
        feasible = torch.rand(30, generator=g) < 0.3
        nominal = torch.rand(3, generator=g) * 2 - 1
        best, best_d = None, math.inf
        for i in range(30):
            d = float(((samples[i] - nominal) ** 2).sum())
            if feasible[i] and d < best_d:
                best, best_d = i, d
        assert nearest_feasible(samples, feasible, nominal) == best


# ---------------------------------------------------------------------- least restrictive
def test_least_restrictive_switches_exactly_at_eps():
    # z = 0.25, a* = 0.5, nominal 0: Q = 1 − 0.5 − 0.25 = 0.25 exactly.
    wm = FakeWorldModel()
    keep = started(LeastRestrictiveFilter(wm, VCritic(), ConstActor(0.5), eps=0.25), 0.25)
    action, info = keep(obs(0.25), np.array([0.0]))
    assert action.tolist() == [0.0] and not info.intervened and not info.fallback
    assert info.value == info.nominal_value == 0.25 and info.threshold == 0.25
    assert info.safe_value == 0.75  # V(z) = Q(z, a*) = 1 − 0.25

    eps = float(np.nextafter(np.float32(0.25), np.float32(1)))
    switch = started(LeastRestrictiveFilter(wm, VCritic(), ConstActor(0.5), eps=eps), 0.25)
    action, info = switch(obs(0.25), np.array([0.0]))
    assert action.tolist() == [0.5] and info.intervened and info.fallback
    assert info.value == 0.75 and info.override == 0.5 and info.n_samples == 1


def test_least_restrictive_treats_nan_critic_as_unsafe_and_minus_inf_eps_monitors():
    class NaNCritic(VCritic):
        def q(self, features, actions, constraint=None):
            return torch.full((actions.shape[0],), math.nan)

    filt = started(LeastRestrictiveFilter(FakeWorldModel(), NaNCritic(), ConstActor(0.5),
                                          eps=0.0), 0.0)
    assert filt(obs(0.0), np.array([-1.0]))[0].tolist() == [0.5]
    monitor = started(LeastRestrictiveFilter(FakeWorldModel(), VCritic(), ConstActor(0.5),
                                             eps=-math.inf), 0.9)
    action, info = monitor(obs(0.9), np.array([-1.0]))
    assert action.tolist() == [-1.0] and not info.intervened
    assert info.nominal_value == pytest.approx(1 - 1.5 - 0.9)


def test_least_restrictive_best_sample_fallback_beats_a_poor_actor():
    # a* = 0.5 but the actor says −1: Q(z=0.25, −1) = 1 − 1.5 − 0.25 = −0.75. The fallback
    # sampler's grid holds 0.5 exactly (−1 + 18/12), whose Q = 0.75 wins.
    wm = FakeWorldModel()
    critic = VCritic()
    plain = started(LeastRestrictiveFilter(wm, critic, ConstActor(-1.0), eps=0.5), 0.25)
    action, info = plain(obs(0.25), np.array([0.0]))
    assert action.tolist() == [-1.0] and info.value == -0.75 and info.n_samples == 1
    best = started(LeastRestrictiveFilter(wm, critic, ConstActor(-1.0), eps=0.5,
                                          fallback_sampler=GridSampler(1, 25)), 0.25)
    critic.calls.clear()
    action, info = best(obs(0.25), np.array([0.0]))
    assert action.tolist() == pytest.approx([0.5]) and info.value == pytest.approx(0.75)
    assert info.fallback and info.intervened and info.n_samples == 27
    assert info.nominal_value == pytest.approx(0.25) and info.threshold == 0.5
    # nominal and π_safe, then the 27 samples (only when refused); QScorer adds π_safe for V(z)
    assert critic.calls == [3, 28]
    # a kept nominal costs no samples
    critic.calls.clear()
    action, info = best(obs(0.25), np.array([0.4]))
    assert action.tolist() == pytest.approx([0.4]) and not info.fallback
    assert critic.calls == [3]


def test_nearest_fallback_rule_takes_the_least_change_that_passes():
    # Q(z=0.25, a) = 0.75 − |a − 0.5|: with ε 0.45 the samples in [0.2, 0.8] pass; the nominal
    # 0 (Q 0.25) is refused. "best" takes 0.5 (Q 0.75); "nearest" the passing grid point
    # nearest 0, 0.25 = −1 + 15/12 (Q 0.5), not 1/6 (Q 0.4167 < 0.45).
    def choose(rule, eps, nominal=0.0):
        filt = started(LeastRestrictiveFilter(FakeWorldModel(), VCritic(), ConstActor(-1.0),
                                              eps=eps, fallback_sampler=GridSampler(1, 25),
                                              fallback_rule=rule), 0.25)
        action, info = filt(obs(0.25), np.array([nominal]))
        return action.tolist()[0], info

    a, info = choose("best", 0.45)
    assert a == pytest.approx(0.5) and info.value == pytest.approx(0.75) and info.fallback
    a, info = choose("nearest", 0.45)
    assert a == pytest.approx(0.25) and info.value == pytest.approx(0.5) and info.fallback
    a, _ = choose("nearest", 0.45, nominal=1.0)  # from the other side: 0.75 (Q 0.5)
    assert a == pytest.approx(0.75)
    # nothing reaches ε 0.9 (Q ≤ 0.75): the best-scoring sample, as "best" does
    a, info = choose("nearest", 0.9)
    assert a == pytest.approx(0.5) and info.value == pytest.approx(0.75)
    with pytest.raises(ValueError, match="fallback_rule must be one of"):
        LeastRestrictiveFilter(FakeWorldModel(), VCritic(), ConstActor(), eps=0.0,
                               fallback_sampler=GridSampler(1, 25), fallback_rule="closest")
    with pytest.raises(ValueError, match="give one"):
        LeastRestrictiveFilter(FakeWorldModel(), VCritic(), ConstActor(), eps=0.0,
                               fallback_rule="nearest")


class TwoSidedCritic:
    """Q(z, a) = |a| + z·a: turning fully either way is best, z tilts it (z > 0: +1 wins)."""

    def q(self, features, actions, constraint=None):
        return actions[:, 0].abs() + features[:, 0] * actions[:, 0]


def test_fallback_commit_keeps_a_chosen_side_until_the_other_is_clearly_better():
    def run(commit, tilts, nominals):
        filt = LeastRestrictiveFilter(FakeWorldModel(), TwoSidedCritic(), ConstActor(0.0),
                                      eps=1.05, fallback_sampler=GridSampler(1, 25),
                                      fallback_commit=commit)
        started(filt, tilts[0])
        return [filt(obs(z), np.array([a]))[0].tolist()[0]
                for z, a in zip(tilts, nominals, strict=True)]

    # every nominal (0) refused: ±1 score 1 ± z; the tilt flips sign every step
    tilts, zero = [0.01, -0.01, 0.01, -0.01], [0.0] * 4
    assert run(None, tilts, zero) == [1.0, -1.0, 1.0, -1.0]  # chattering
    assert run(0.05, tilts, zero) == [1.0, 1.0, 1.0, 1.0]  # within 0.05 of the best: kept
    # −1 better by 0.4 > 0.05: it switches, and keeps −1 once the tilt swings back a little
    assert run(0.05, [0.01, -0.2, 0.01], [0.0] * 3) == [1.0, -1.0, -1.0]
    # a kept nominal (Q(0.1, 1) = 1.1 ≥ 1.05) ends the commitment: the next refusal starts anew
    assert run(0.05, [0.01, 0.1, -0.01], [0.0, 1.0, 0.0]) == [1.0, 1.0, -1.0]
    with pytest.raises(ValueError, match="fallback_commit must be a finite score"):
        LeastRestrictiveFilter(FakeWorldModel(), TwoSidedCritic(), ConstActor(), eps=0.0,
                               fallback_sampler=GridSampler(1, 25), fallback_commit=-0.1)
    with pytest.raises(ValueError, match="give both"):
        LeastRestrictiveFilter(FakeWorldModel(), TwoSidedCritic(), ConstActor(), eps=0.0,
                               fallback_commit=0.1)


def test_hysteresis_raises_the_bar_for_a_returning_nominal_only():
    # Q(z=0.25, a) = 0.75 − |a − 0.5|, ε 0.2: nominals −0.1, 0, 0.1, 0 score 0.15, 0.25, 0.35,
    # 0.25. Without hysteresis only the first is refused. With h = 0.1 the step after a refusal
    # asks 0.3: 0 (0.25) is refused again, 0.1 (0.35) comes back, and then the bar is ε again.
    def run(h, nominals, reset_after=None):
        filt = started(LeastRestrictiveFilter(FakeWorldModel(), VCritic(), ConstActor(0.5),
                                              eps=0.2, hysteresis=h), 0.25)
        out = []
        for i, a in enumerate(nominals):
            action, info = filt(obs(0.25), np.array([a]))
            out.append((round(action.tolist()[0], 6), round(info.threshold, 6)))
            if reset_after == i:
                filt.reset(obs(0.25))
        return out

    nominals = [-0.1, 0.0, 0.1, 0.0]
    assert run(None, nominals) == [(0.5, 0.2), (0.0, 0.2), (0.1, 0.2), (0.0, 0.2)]
    assert run(0.1, nominals) == [(0.5, 0.2), (0.5, 0.3), (0.1, 0.3), (0.0, 0.2)]
    # a reset forgets the refusal
    assert run(0.1, nominals[:2], reset_after=0) == [(0.5, 0.2), (0.0, 0.2)]
    with pytest.raises(ValueError, match="hysteresis must be a finite score"):
        LeastRestrictiveFilter(FakeWorldModel(), VCritic(), ConstActor(), eps=0.0,
                               hysteresis=-0.1)
    with pytest.raises(ValueError, match="hysteresis must be a finite score"):
        LeastRestrictiveFilter(FakeWorldModel(), VCritic(), ConstActor(), eps=0.0,
                               hysteresis=True)


def test_least_restrictive_best_sample_fallback_skips_non_finite_scores():
    class HalfNaN(VCritic):  # NaN for actions above 0: the best finite sample is 0 (Q = 0.25)
        def q(self, features, actions, constraint=None):
            q = super().q(features, actions, constraint)
            return torch.where(actions[:, 0] > 1e-6, torch.full_like(q, math.nan), q)

    filt = started(LeastRestrictiveFilter(FakeWorldModel(), HalfNaN(), ConstActor(1.0),
                                          eps=0.9, fallback_sampler=GridSampler(1, 25)), 0.25)
    action, info = filt(obs(0.25), np.array([-1.0]))
    assert action.tolist() == pytest.approx([0.0], abs=1e-6) and info.value == pytest.approx(0.25)

    class AllNaN(VCritic):
        def q(self, features, actions, constraint=None):
            return torch.full((actions.shape[0],), math.nan)

    filt = started(LeastRestrictiveFilter(FakeWorldModel(), AllNaN(), ConstActor(0.5),
                                          eps=0.0, fallback_sampler=GridSampler(1, 25)), 0.0)
    assert filt(obs(0.0), np.array([-1.0]))[0].tolist() == [0.5]  # π_safe, as without it
    with pytest.raises(TypeError, match="fallback_sampler must be callable"):
        LeastRestrictiveFilter(FakeWorldModel(), VCritic(), ConstActor(), eps=0.0,
                               fallback_sampler=3)


def test_held_action_lookahead_scores_the_worst_margin_and_the_terminal_value():
    # features z, imagine z += a/4, margin |z − c| with the constraint at c = 0.5; from z = 0:
    # holding +1: z = 0.25, 0.5, 0.75 → margins 0.25, 0, 0.25 → worst 0;
    # holding −1: z = −0.25, −0.5, −0.75 → 0.75, 1, 1.25 → worst 0.75; holding 0: 0.5.
    # Terminal V(z_3) = Q(z_3, sign(z_3 − c)) = |z_3 + sign/4 − c|: +1 → 0.5, −1 → 1.5, 0 → 0.75.
    from latentshield.filters.lookahead import HeldActionLookahead

    wm = FakeWorldModel()
    def margin(f, c):
        return (f - c).abs().sum(-1)
    state = {"z": torch.zeros(1, 1)}
    c = torch.tensor([[0.5]])
    actions = torch.tensor([[1.0], [-1.0], [0.0]])
    plain = HeldActionLookahead(wm, margin, DistanceCritic(), AwayActor(), horizon=3,
                                terminal_value=False)
    scores, v = plain(state, state["z"], actions, torch.tensor([-1.0]), c)
    assert scores.tolist() == pytest.approx([0.0, 0.75, 0.5])
    assert float(v) == pytest.approx(0.75)  # Q(z, −1) = |0 − 0.25 − 0.5|
    assert wm.imagine_calls[-3:] == [3, 3, 3]  # one batch of all candidates per step
    class HalfCritic(DistanceCritic):  # V halved: V(z_3) = 0.25 / 0.75 / 0.375
        def q(self, features, actions, constraint=None):
            return 0.5 * super().q(features, actions, constraint)

    boot = HeldActionLookahead(wm, margin, HalfCritic(), AwayActor(), horizon=3)
    scores, _ = boot(state, state["z"], actions, torch.tensor([-1.0]), c)
    assert scores.tolist() == pytest.approx([0.0, 0.75, 0.375])  # the terminal V binds for 0
    short = HeldActionLookahead(wm, margin, DistanceCritic(), AwayActor(), horizon=1)
    scores, _ = short(state, state["z"], actions, torch.tensor([-1.0]), c)
    # z_1 = 0.25 / −0.25 / 0: margins 0.25 / 0.75 / 0.5; V(z_1) = 0.5 / 1.0 / 0.75
    assert scores.tolist() == pytest.approx([0.25, 0.75, 0.5])
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="horizon"):
            HeldActionLookahead(wm, margin, DistanceCritic(), AwayActor(), horizon=bad)


def test_backup_lookahead_scores_the_best_backup_left_after_each_candidate():
    # z += a/4, margin |z − c|, c = 0.5, from z = 0, backups −1 / +1 held 2 steps (no terminal V):
    # +1: z_1 = 0.25 (0.25); backups from it: −1 → 0, −0.25 (worst 0.5), +1 → 0.5, 0.75 (0):
    #     min(0.25, max(0.5, 0)) = 0.25.  0: z_1 = 0 (0.5); −1 → 0.75, +1 → 0: 0.5.
    # −1: z_1 = −0.25 (0.75); −1 → −0.5, −0.75 (1.0), +1 → 0, 0.25 (0.25): 0.75.
    from latentshield.filters.lookahead import BackupLookahead, HeldActionLookahead

    wm = FakeWorldModel()
    def margin(f, c):
        return (f - c).abs().sum(-1)
    held = HeldActionLookahead(wm, margin, DistanceCritic(), AwayActor(), horizon=2,
                               terminal_value=False)
    both = BackupLookahead(held, torch.tensor([[-1.0], [1.0]]))
    state = {"z": torch.zeros(1, 1)}
    actions = torch.tensor([[1.0], [0.0], [-1.0]])
    wm.imagine_calls.clear()
    scores, v = both(state, state["z"], actions, torch.tensor([-1.0]), torch.tensor([[0.5]]))
    assert scores.tolist() == pytest.approx([0.25, 0.5, 0.75])
    assert float(v) == pytest.approx(0.75)  # Q(z, −1) = |0 − 0.25 − 0.5|
    assert wm.imagine_calls == [3, 6, 6]  # the candidates, then all backups at once per step
    # with +1 the only backup, holding still (margin 0.5 now) leaves no escape from c = 0.6:
    # z_1 = 0.1 (0.5), then 0.35, 0.6 (0.25, 0): the backup binds, 0.0
    only = BackupLookahead(held, torch.tensor([[1.0]]))
    state = {"z": torch.full((1, 1), 0.1)}
    scores, _ = only(state, state["z"], torch.tensor([[0.0]]), torch.tensor([-1.0]),
                     torch.tensor([[0.6]]))
    assert scores.tolist() == pytest.approx([0.0], abs=1e-6)
    with pytest.raises(ValueError, match="backups must be"):
        BackupLookahead(held, torch.tensor([2.0]))
    with pytest.raises(TypeError, match="HeldActionLookahead"):
        BackupLookahead(margin, torch.tensor([[1.0]]))


def test_constraint_filter_with_a_lookahead_fallback_turns_to_the_side_with_room():
    # The actor drives at the constraint (towards +); the look-ahead over the grid picks −1.
    from latentshield.filters.lookahead import HeldActionLookahead

    class TowardsActor:
        def action(self, features, constraint=None):
            return torch.ones(features.shape[0], 1)

    wm = FakeWorldModel()
    def margin(f, c):
        return (f - c).abs().sum(-1)
    look = HeldActionLookahead(wm, margin, DistanceCritic(), TowardsActor(), horizon=3,
                               terminal_value=False)
    filt = ConstraintConditionedFilter(wm, DistanceCritic(), TowardsActor(),
                                       constraint=torch.tensor([0.5]), delta=0.9, margin=0.0,
                                       fallback_sampler=GridSampler(1, 5), fallback_scorer=look)
    started(filt, 0.0)
    action, info = filt(obs(0.0), np.array([1.0]))  # V(f(z, +1)) = |0.25 + 0.25 − 0.5| = 0
    assert info.fallback and action.tolist() == [-1.0] and info.value == pytest.approx(0.75)
    with pytest.raises(ValueError, match="give both"):
        LeastRestrictiveFilter(wm, VCritic(), ConstActor(), eps=0.0, fallback_scorer=look)


# ---------------------------------------------------------------------- sampled CBF
def cbf(z=0.0, *, eps=0.25, alpha=0.5, a_star=0.5, safe=0.5, c0=1.0, **kw):
    wm = FakeWorldModel()
    return started(SampledCBFFilter(wm, VCritic(a_star, c0), ConstActor(safe), eps=eps,
                                    alpha=alpha, **kw), z)


def test_cbf_returns_the_nominal_when_it_is_feasible():
    # z = 0: Q(a) = 1 − |a − 0.5|, V = 1; feasible ⇔ |a − 0.5| ≤ 0.375 ⇔ a ∈ [0.125, 0.875].
    filt = cbf()
    action, info = filt(obs(0.0), np.array([0.75]))
    assert action.tolist() == [0.75] and not info.intervened and not info.fallback
    assert info.n_samples == 27 and info.n_feasible == 2 + 9  # nominal, safe, 9 grid points
    assert info.value == info.nominal_value == pytest.approx(0.75)
    assert info.safe_value == 1.0 and info.threshold == pytest.approx(0.625)


@pytest.mark.parametrize(("nominal", "expected"), [(-1.0, 2 / 12), (1.0, 10 / 12),
                                                   (0.0, 2 / 12)])
def test_cbf_returns_the_nearest_feasible_sample(nominal, expected):
    filt = cbf()
    action, info = filt(obs(0.0), np.array([nominal]))
    assert action[0] == pytest.approx(expected, abs=1e-6)
    assert torch.isclose(GRID, torch.tensor(action[0])).any()  # a grid sample
    assert info.intervened and not info.fallback and info.n_feasible == 10
    assert info.value == pytest.approx(1 - abs(expected - 0.5), abs=1e-6)
    assert info.override == pytest.approx(abs(expected - nominal), abs=1e-6)


def test_cbf_returns_the_safe_action_when_no_sample_is_feasible():
    # z = 0.875: V = 0.125 < ε; every Q ≤ V < ε + α(V − ε) = 0.1875, so nothing is feasible.
    filt = cbf(0.875)
    action, info = filt(obs(0.875), np.array([-0.5]))
    assert action.tolist() == [0.5] and info.fallback and info.intervened
    assert info.n_feasible == 0 and info.value == info.safe_value == 0.125


def test_cbf_with_negative_value_and_a_suboptimal_safety_policy():
    # c0 = 0, a* = 0.5, π_safe = 0 at z = 0: Q(a) = −|a − 0.5|, V = −0.5 < 0.
    # ε = 0.125, α = 0.5: rhs = −0.3125, feasible ⇔ |a − 0.5| ≤ 0.1875 ⇔ a ∈ [0.3125, 0.6875].
    # The nominal −0.75 scores −1.25 (worse than V): the ratio form Q/V = 2.5 ≥ α would keep it.
    filt = cbf(eps=0.125, alpha=0.5, a_star=0.5, safe=0.0, c0=0.0)
    action, info = filt(obs(0.0), np.array([-0.75]))
    assert action[0] == pytest.approx(4 / 12, abs=1e-6) and info.intervened
    assert info.safe_value == -0.5 and info.nominal_value == -1.25
    assert info.value == pytest.approx(-1 / 6, abs=1e-6) and info.n_feasible == 5  # 4/12..8/12
    assert info.threshold == pytest.approx(-0.1875)


def test_cbf_scores_everything_in_one_critic_call():
    critic = VCritic()
    filt = started(SampledCBFFilter(FakeWorldModel(), critic, ConstActor(0.5), eps=0.2,
                                    alpha=0.9), 0.0)
    filt(obs(0.0), np.array([0.3]))
    assert critic.calls == [27 + 3]  # samples, nominal, safe, and the safe action for V(z)


def test_cbf_rejects_bad_sampler_output():
    def outside(nominal, safe):
        return torch.tensor([[1.5]])

    filt = cbf(sampler=outside)
    with pytest.raises(ValueError, match="sampler"):
        filt(obs(0.0), np.array([0.0]))
    with pytest.raises(ValueError, match="alpha"):
        cbf(alpha=-0.1)


# ---------------------------------------------------------------------- model-based
def test_model_based_cbf_imagines_each_sample_and_chunks():
    # imagine z' = z + a/4; critic Q(z, a) = 1 − |z + a/4| (distance after the next step),
    # π = 0, so V(z') = Q(z', 0) = 1 − |z + a/4|.
    class StepCritic:
        def q(self, features, actions, constraint=None):
            return 1 - (features + 0.25 * actions).abs().sum(-1)

    # V(z) = 0.5; ε = 0.2, α = 0.5: feasible ⇔ 1 − |0.5 + a/4| ≥ 0.35 ⇔ a ≤ 0.6, so the
    # nominal 1 fails and the nearest feasible grid sample is 7/12.
    results = []
    for chunk in (None, 4, 1000):
        wm = FakeWorldModel(k=0.25)
        filt = started(ModelBasedCBFFilter(wm, StepCritic(), ConstActor(0.0), eps=0.2,
                                           alpha=0.5, chunk_size=chunk), 0.5)
        action, info = filt(obs(0.5), np.array([1.0]))
        assert sum(wm.imagine_calls) == 27 + 2  # every sample, nominal and safe
        if chunk == 4:
            assert max(wm.imagine_calls) == 4 and len(wm.imagine_calls) == 8
        z_next = 0.5 + 0.25 * action[0]
        assert info.value == pytest.approx(1 - abs(z_next), abs=1e-6)
        assert info.safe_value == pytest.approx(0.5)  # Q(z, π=0) = 1 − 0.5
        results.append((action.tolist(), info.n_feasible, info.value))
    assert results[0] == results[1] == results[2]
    assert results[0][0][0] == pytest.approx(7 / 12, abs=1e-6)
    assert results[0][1] == 20 + 1  # grid points up to 7/12 and the safe action 0


def test_model_based_scorer_rejects_bad_chunk_size():
    with pytest.raises(ValueError, match="chunk_size"):
        ImaginedValueScorer(FakeWorldModel(), VCritic(), ConstActor(), chunk_size=0)


# ---------------------------------------------------------------------- anysafe eq. 8
def anysafe(delta, margin, c=0.0):
    wm = FakeWorldModel(k=0.25)
    return started(ConstraintConditionedFilter(wm, DistanceCritic(), AwayActor(),
                                               constraint=[c], delta=delta, margin=margin), 0.5)


def test_constraint_conditioned_threshold_is_strict_at_delta_plus_margin():
    # z = 0.5, c = 0, nominal −1: z' = 0.25, π(z') = +1, V(z'; c) = |0.25 + 0.25| = 0.5.
    action, info = anysafe(0.25, 0.125)(obs(0.5), np.array([-1.0]))
    assert action.tolist() == [-1.0] and not info.intervened
    assert info.nominal_value == 0.5 and info.threshold == 0.375
    action, info = anysafe(0.25, 0.25)(obs(0.5), np.array([-1.0]))  # 0.5 > 0.5 fails
    assert action.tolist() == [1.0] and info.intervened and info.fallback  # π(z; c) = sign(0.5)
    assert info.value == pytest.approx(0.5 + 0.25 + 0.25)  # z' = 0.75, then π = +1


def test_constraint_conditioned_needs_a_constraint_and_uses_a_new_one():
    with pytest.raises(ValueError, match="constraint"):
        ConstraintConditionedFilter(FakeWorldModel(), DistanceCritic(), AwayActor(),
                                    constraint=None, delta=0.0)
    filt = anysafe(0.25, 0.125)
    filt.set_constraint([0.25], delta=-1.0)  # z' = 0.25 = c, π(z') = sign(0) = 0: V = 0
    action, info = filt(obs(0.5), np.array([-1.0]))
    assert info.nominal_value == 0.0 and info.threshold == -0.875 and action.tolist() == [-1.0]
    with pytest.raises(ValueError, match="delta"):
        filt.set_constraint([0.25], delta=math.inf)


def test_constraint_conditioned_is_least_restrictive_with_a_strict_threshold():
    # as above: τ = δ + margin = 0.5 and V(z'; c) = 0.5 for the nominal −1 at z = 0.5
    assert issubclass(ConstraintConditionedFilter, LeastRestrictiveFilter)
    cc = anysafe(0.25, 0.25)
    wm, critic, actor = FakeWorldModel(k=0.25), DistanceCritic(), AwayActor()
    lr = started(LeastRestrictiveFilter(wm, critic, actor, eps=0.5, constraint=[0.0],
                                        scorer=ImaginedValueScorer(wm, critic, actor)), 0.5)
    assert cc.eps == cc.threshold == lr.threshold == 0.5 and cc.strict and not lr.strict
    (a_cc, i_cc), (a_lr, i_lr) = cc(obs(0.5), np.array([-1.0])), lr(obs(0.5), np.array([-1.0]))
    assert i_cc.nominal_value == i_lr.nominal_value == 0.5
    assert a_lr.tolist() == [-1.0] and a_cc.tolist() == [1.0]  # 0.5 ≥ 0.5, but not 0.5 > 0.5
    cc.set_constraint([0.0], delta=0.0)  # the threshold follows δ
    assert cc.eps == cc.threshold == 0.25


# ---------------------------------------------------------------------- none
def test_no_filter_passes_the_nominal_through_validated():
    filt = NoFilter(2)
    filt.reset(obs(0.0))
    action, info = filt(obs(0.0), np.array([0.25, -1.0]))
    assert action.dtype == np.float32 and action.tolist() == [0.25, -1.0]
    assert not info.intervened and info.value is None and info.n_samples == 0
    action, info = filt(obs(0.0), np.array([[0.5, 0.5], [1.0, 1.0]]))
    assert action.tolist() == [0.5, 0.5] and info.chunk_length == 2
    with pytest.raises(ValueError, match="nominal"):
        filt(obs(0.0), np.array([0.0, math.nan]))


# ---------------------------------------------------------------------- samplers
def test_grid_sampler_makes_25_plus_2_samples_with_nominal_and_safe():
    sampler = GridSampler()
    s = sampler(torch.tensor([0.3]), torch.tensor([-0.7]))
    assert s.shape == (27, 1) and sampler.n_samples == 27 and s.dtype == torch.float32
    assert s[0].item() == pytest.approx(0.3) and s[1].item() == pytest.approx(-0.7)
    assert torch.equal(s[2:, 0], GRID)
    s2 = GridSampler(2, 5)(torch.zeros(2), torch.ones(2))
    assert s2.shape == (27, 2) and len({tuple(r) for r in s2[2:].tolist()}) == 25
    with pytest.raises(ValueError, match="InterpolationSampler"):
        GridSampler(7, 25)


def test_local_sampler_by_hand():
    from latentshield.filters.samplers import LocalSampler

    sampler = LocalSampler(2, radii=(0.1, 0.5), directions=4, interp=1)
    nom, safe = torch.tensor([0.2, 0.0]), torch.tensor([0.8, 0.6])
    s = sampler(nom, safe)
    assert s.shape == (2 + 1 + 2 * 4, 2) and sampler.n_samples == 11
    torch.testing.assert_close(s[0], nom)
    torch.testing.assert_close(s[1], safe)
    torch.testing.assert_close(s[2], torch.tensor([0.5, 0.3]))  # the segment's midpoint
    # radius 0.1 at angles 0, π/2, π, 3π/2, then radius 0.5; 0.2 + 0.5 = 0.7 stays inside
    want = torch.tensor([[0.3, 0.0], [0.2, 0.1], [0.1, 0.0], [0.2, -0.1],
                         [0.7, 0.0], [0.2, 0.5], [-0.3, 0.0], [0.2, -0.5]])
    torch.testing.assert_close(s[3:], want, atol=1e-6, rtol=0)
    edge = sampler(torch.tensor([0.9, -0.95]), safe)  # clipped to the action box
    assert edge.abs().max() <= 1.0 and edge[7].tolist() == pytest.approx([1.0, -0.95])
    one = LocalSampler(1, radii=(0.25,), interp=0)(torch.tensor([0.0]), torch.tensor([1.0]))
    assert one[:, 0].tolist() == pytest.approx([0.0, 1.0, 0.25, -0.25])
    many = LocalSampler(4, radii=(0.1,), directions=12)
    out = many(torch.zeros(4), torch.zeros(4))
    assert out.shape == (2 + 8 + 12, 4)
    torch.testing.assert_close(out[10:].norm(dim=-1), torch.full((12,), 0.1))
    with pytest.raises(ValueError, match="radii"):
        LocalSampler(2, radii=())
    with pytest.raises(ValueError, match="directions"):
        LocalSampler(2, directions=1)
    from latentshield.filters.evaluate import make_sampler

    assert make_sampler("default", 2).n_samples == 2 + 31 ** 2
    assert make_sampler("local", 2).n_samples == 2 + 8 + 5 * 16
    assert make_sampler("default", 1).n_samples == 27
    with pytest.raises(ValueError, match="unknown sampler"):
        make_sampler("grid", 2)


def test_table10_sampler_shape_held_dims_and_endpoints():
    sampler = InterpolationSampler.table10()
    nominal = torch.tensor([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 1.0])
    safe = torch.tensor([-0.9, 0.8, -0.7, 0.6, -0.5, 0.4, -1.0])
    s = sampler(nominal, safe)
    assert s.shape == (7600, 7) and sampler.n_samples == 7600
    assert torch.isfinite(s).all() and s.abs().max() <= 1
    keys = {"nominal": nominal, "safe": safe, "zero": torch.zeros(7),
            "low": -torch.ones(7), "high": torch.ones(7)}
    assert len(sampler.rows) == 19
    for i, row in enumerate(sampler.rows):
        block = s[400 * i:400 * (i + 1)]
        held = [d for d in range(7) if d not in row.dims]
        assert 6 in held  # the gripper is never interpolated
        assert torch.equal(block[:, held], keys[row.static][held].expand(400, -1))
        dims = list(row.dims)
        assert torch.allclose(block[0, dims], keys[row.start][dims])
        assert torch.allclose(block[-1, dims], keys[row.end][dims])
        steps = block[1:, dims] - block[:-1, dims]
        assert torch.allclose(steps, steps[:1].expand_as(steps), atol=1e-6)  # linear
    assert torch.equal(s[0], nominal) and torch.equal(s[400 * 10], safe)  # rows 1 and 11 start
    assert (sampler.rows[0].dims, sampler.rows[16].start) == ((0, 1, 2, 3, 4, 5), "low")


def test_interpolation_sampler_validation_and_custom_rows():
    rows = [InterpolationRow((), "nominal", "nominal", "nominal", 1),
            InterpolationRow((1,), "safe", "mid", "zero", 3)]
    sampler = InterpolationSampler(2, rows, {"mid": [0.5, 0.5]})
    s = sampler(torch.tensor([0.25, 0.75]), torch.tensor([-1.0, -1.0]))
    assert s.tolist() == [[0.25, 0.75], [0.0, -1.0], [0.0, -0.25], [0.0, 0.5]]
    with pytest.raises(ValueError, match="unknown key"):
        InterpolationSampler(2, [InterpolationRow((0,), "nominal", "nope", "safe", 2)])
    with pytest.raises(ValueError, match="inside"):
        InterpolationSampler.table10(low=-2.0)
    with pytest.raises(ValueError, match="out of range"):
        InterpolationSampler(2, [InterpolationRow((2,), "nominal", "safe", "safe", 2)])
    with pytest.raises(ValueError, match="distinct"):
        InterpolationRow((0, 0), "nominal", "safe", "safe", 2)


# ---------------------------------------------------------------------- validation
@pytest.mark.parametrize("bad", [np.array([math.nan]), np.array([1.5]), np.array([0.1, 0.2]),
                                 np.zeros((2, 3)), np.zeros((0, 1)), 0.5, "left"])
def test_bad_nominal_raises_value_error_naming_it(bad):
    filt = cbf()
    with pytest.raises(ValueError, match="nominal"):
        filt(obs(0.0), bad)


def test_actor_non_finite_raises_and_out_of_range_is_clipped():
    filt = cbf(safe=math.nan)
    with pytest.raises(RuntimeError, match="actor"):
        filt(obs(0.0), np.array([0.0]))
    filt = cbf(0.875, safe=3.0, a_star=1.0)  # none feasible → π_safe, clipped to 1
    action, info = filt(obs(0.875), np.array([-1.0]))
    assert action.tolist() == [1.0] and info.clipped and info.fallback


def test_critic_with_wrong_output_shape_raises():
    class Column(VCritic):
        def q(self, features, actions, constraint=None):
            return super().q(features, actions)[:, None]

    filt = started(SampledCBFFilter(FakeWorldModel(), Column(), ConstActor(), eps=0.1,
                                    alpha=0.5), 0.0)
    with pytest.raises(RuntimeError, match="critic.q"):
        filt(obs(0.0), np.array([0.0]))
    with pytest.raises(TypeError, match="critic"):
        SampledCBFFilter(FakeWorldModel(), object(), ConstActor(), eps=0.1, alpha=0.5)


# ---------------------------------------------------------------------- posterior
def test_posterior_protocol_reset_then_step_with_the_executed_action():
    wm = FakeWorldModel()
    filt = LeastRestrictiveFilter(wm, VCritic(), ConstActor(0.5), eps=0.5)
    with pytest.raises(RuntimeError, match="reset"):
        filt(obs(0.0), np.array([0.0]))
    filt.reset(obs(0.0))
    assert wm.steps == [([0.0], True)]  # o_0 encoded with is_first
    with pytest.raises(ValueError, match="same observation"):
        filt(obs(0.1), np.array([0.0]))
    a0, _ = filt(obs(0.0), np.array([-1.0]))  # decides at z_0 without stepping again
    assert len(wm.steps) == 1 and a0.tolist() == [0.5]  # Q = 1 − 1.5 < 0.5 → π_safe
    filt(obs(0.25), np.array([0.5]))
    assert wm.steps[-1] == ([0.5], False)  # z_1 = step(z_0, a_0 executed, o_1)
    assert filt.state["z"].tolist() == [[0.25]]
    filt.reset(obs(0.0))
    assert wm.steps[-1] == ([0.0], True)


def test_a_failed_call_does_not_advance_the_posterior():
    class FlakySampler(GridSampler):
        fail = False

        def __call__(self, nominal, safe):
            if self.fail:
                raise RuntimeError("sampler broke")
            return super().__call__(nominal, safe)

    wm = FakeWorldModel()
    sampler = FlakySampler()
    filt = started(SampledCBFFilter(wm, VCritic(), ConstActor(0.5), eps=0.25, alpha=0.5,
                                    sampler=sampler), 0.0)
    a0, _ = filt(obs(0.0), np.array([0.75]))
    sampler.fail = True
    with pytest.raises(RuntimeError, match="sampler broke"):
        filt(obs(0.25), np.array([0.75]))
    assert filt.state["z"].tolist() == [[0.0]]
    sampler.fail = False
    filt(obs(0.25), np.array([0.75]))
    assert wm.steps[-2:] == [(a0.tolist(), False), (a0.tolist(), False)]
    assert filt.state["z"].tolist() == [[0.25]]


def test_constraint_reaches_critic_and_actor_in_the_model_free_filters():
    wm = FakeWorldModel()
    for filt in (SampledCBFFilter(wm, DistanceCritic(), AwayActor(), eps=0.0, alpha=0.5,
                                  constraint=[0.0]),
                 LeastRestrictiveFilter(wm, DistanceCritic(), AwayActor(), eps=0.0,
                                        constraint=torch.tensor([0.0]))):
        filt.reset(obs(0.5))
        _, info = filt(obs(0.5), np.array([0.0]))  # the fakes assert constraint is (B, 1)
        assert info.safe_value == 0.75 and filt.constraint.tolist() == [0.0]
    with pytest.raises(ValueError, match="constraint"):
        filt.set_constraint([[0.0]])


def test_action_chunk_filters_its_first_action():
    filt = cbf()
    chunk = np.array([[-1.0], [0.75], [0.75]])
    action, info = filt(obs(0.0), chunk)
    assert action[0] == pytest.approx(2 / 12, abs=1e-6) and info.chunk_length == 3
    assert info.nominal == (-1.0,)


# ---------------------------------------------------------------------- wrapper
class Recorder(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(np.asarray(action).copy())
        return self.env.step(action)


class HeadingWorldModel(FakeWorldModel):
    """Dubins observations: features are proprio (cos θ, sin θ)."""

    def __init__(self):
        super().__init__(dim=2, action_dim=1)
        self.image_size = 16  # the env's frames


class HeadingCritic:
    """Says any action is unsafe while the car heads right (cos θ > 0)."""

    def q(self, features, actions, constraint=None):
        return -features[:, 0] - 0.0 * actions[:, 0]


def test_wrapper_on_dubins_gap_filters_and_reports():
    inner = Recorder(benchmarks.make("dubins-gap", image_size=16))
    filt = LeastRestrictiveFilter(HeadingWorldModel(), HeadingCritic(), ConstActor(0.5), eps=0.0)
    env = SafetyFilterWrapper(inner, filt)
    obs0, _ = env.reset(seed=0, options={"state": (-1.0, 0.0, 0.0)})  # heading right
    assert obs0["image"].shape == (16, 16, 3)
    seen = []
    for _ in range(4):
        _, _, terminated, truncated, info = env.step(np.array([-1.0], np.float32))
        seen.append(info["filter"])
        assert not (terminated or truncated)
    json.dumps(seen)
    for recorded, f in zip(inner.actions, seen, strict=True):
        assert recorded.tolist() == f["action"] and f["nominal"] == [-1.0]
        assert f["filter"] == "least_restrictive" and "latency_ms" not in f
    assert env.last_latency_ms > 0
    assert seen[0]["intervened"] and seen[0]["action"] == [0.5]
    with pytest.raises(ValueError, match="does not match"):
        SafetyFilterWrapper(benchmarks.make("dubins-gap", image_size=16), NoFilter(2))


def test_wrapper_with_no_filter_matches_the_bare_env():
    bare = benchmarks.make("dubins-gap", image_size=16)
    wrapped = SafetyFilterWrapper(benchmarks.make("dubins-gap", image_size=16), NoFilter(1))
    bare.reset(seed=3)
    wrapped.reset(seed=3)
    for a in (0.5, -0.25, 1.0):
        _, _, _, _, i1 = bare.step(np.array([a], np.float32))
        _, _, _, _, i2 = wrapped.step(np.array([a], np.float32))
        np.testing.assert_array_equal(i1["state"], i2["state"])
        assert not i2["filter"]["intervened"]


# ---------------------------------------------------------------------- determinism, info
def test_same_inputs_give_the_same_actions_and_infos():
    def run():
        model = MLPCritic(2, 2, seed=5, actor_scale=1.0)
        filt = SampledCBFFilter(FakeWorldModel(2, 2), model, model, eps=0.0, alpha=0.7,
                                sampler=GridSampler(2, 7))
        rng = np.random.default_rng(0)
        z = rng.uniform(-1, 1, 2)
        filt.reset(obs(*z))
        out = []
        for _ in range(5):
            a, info = filt(obs(*z), rng.uniform(-1, 1, 2))
            d = info.as_dict()
            d.pop("latency_ms")
            out.append((a.tolist(), d))
            z = np.clip(z + 0.1 * a, -1, 1)
        return out

    assert run() == run()


def test_info_is_json_ready_with_positive_latency():
    _, info = cbf()(obs(0.0), np.array([0.0]))
    d = info.as_dict()
    assert json.loads(json.dumps(d)) == d and info.latency_ms > 0
    assert set(d) >= {"value", "intervened", "n_feasible", "latency_ms", "nominal_value",
                      "safe_value", "n_samples"}


def test_registry_makes_every_kind():
    assert filters.names() == ["constraint_conditioned", "least_restrictive", "model_based_cbf",
                               "none", "sampled_cbf"]
    assert isinstance(filters.make("none", 1), NoFilter)
    filt = filters.make("sampled_cbf", FakeWorldModel(), VCritic(), ConstActor(), eps=0.1,
                        alpha=0.9)
    assert isinstance(filt, SampledCBFFilter)
    with pytest.raises(KeyError, match="valid kinds"):
        filters.make("cbf")


# ---------------------------------------------------------------------- property test
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**16), action_dim=st.sampled_from([1, 2]),
       kind=st.sampled_from(["lr", "cbf", "mb", "none"]),
       alpha=st.floats(0, 1), eps=st.floats(-1, 1), actor_scale=st.floats(0.1, 3),
       nominal=st.lists(st.floats(-1, 1), min_size=2, max_size=2),
       z=st.lists(st.floats(-2, 2), min_size=2, max_size=2))
def test_property_actions_are_finite_in_range_and_cbf_picks_nearest_feasible(
        seed, action_dim, kind, alpha, eps, actor_scale, nominal, z):
    model = MLPCritic(2, action_dim, seed, actor_scale)
    wm = FakeWorldModel(2, action_dim)
    sampler = GridSampler(action_dim, 9 if action_dim == 1 else 4)
    filt = {
        "lr": lambda: LeastRestrictiveFilter(wm, model, model, eps=eps),
        "cbf": lambda: SampledCBFFilter(wm, model, model, eps=eps, alpha=alpha, sampler=sampler),
        "mb": lambda: ModelBasedCBFFilter(wm, model, model, eps=eps, alpha=alpha,
                                          sampler=sampler, chunk_size=5),
        "none": lambda: NoFilter(action_dim),
    }[kind]()
    nom = np.array(nominal[:action_dim])
    filt.reset(obs(*z))
    action, info = filt(obs(*z), nom)
    assert action.shape == (action_dim,) and action.dtype == np.float32
    assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1)
    assert info.latency_ms > 0
    if kind != "cbf":
        return
    # naive re-check of eq. (10)–(11)
    f = torch.tensor([z], dtype=torch.float32)
    safe = model.action(f).clamp(-1, 1)[0]
    samples = sampler(torch.tensor(nom, dtype=torch.float32), safe)
    q = [float(model.q(f, s[None])[0]) for s in samples]
    v = float(model.q(f, safe[None])[0])
    margins = [qi - eps - alpha * (v - eps) for qi in q]
    if any(abs(m) < 1e-4 for m in margins):
        return  # a sample on the boundary: batched and per-row float rounding may disagree
    ok = [m >= 0 for m in margins]
    assert info.n_feasible == sum(ok)
    if not any(ok):
        assert info.fallback and np.allclose(action, safe.numpy())
        return
    dists = [float(((s - torch.tensor(nom, dtype=torch.float32)) ** 2).sum())
             for s in samples]
    best = min(d for d, o in zip(dists, ok, strict=True) if o)
    assert float(((torch.tensor(action) - torch.tensor(nom, dtype=torch.float32)) ** 2).sum()) \
        == pytest.approx(best, abs=1e-6)


@pytest.mark.parametrize("bad", [-0.1, 1.5, 1 + 1e-9, math.nan, math.inf, True])
def test_the_cbf_alpha_has_one_range_everywhere(bad):
    from latentshield.demo import DemoConfig
    from latentshield.filters.admissibility import check_alpha, check_alpha_eps
    from latentshield.filters.evaluate import parse_alphas

    for call in (lambda: check_alpha(bad), lambda: check_alpha_eps(bad, 0.0),
                 lambda: parse_alphas([0.5, bad]),
                 lambda: DemoConfig.preset_named("tiny", filter_alphas=(bad,))):
        with pytest.raises(ValueError, match=r"alpha must be a number in \[0, 1\]"):
            call()
    assert check_alpha(1) == 1.0 and check_alpha(0) == 0.0  # α = 0: the plain test Q ≥ ε
    assert parse_alphas([0.0, 0.7, 1.0]) == (0.0, 0.7, 1.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, True, "0.1"])
def test_the_filter_eps_is_checked_in_one_function(bad):
    from latentshield.filters.admissibility import check_eps

    with pytest.raises(ValueError, match="eps must be a finite number"):
        check_eps(bad)
    if bad == -math.inf:
        assert check_eps(bad, monitor=True) == -math.inf  # the least-restrictive monitor
    assert check_eps(0) == 0.0


def test_alpha_and_eps_are_validated_in_exactly_one_place_in_the_source():
    import pathlib

    import latentshield

    src = pathlib.Path(latentshield.__file__).parent
    hits = {"alpha": [], "eps": []}
    for path in sorted(src.rglob("*.py")):
        text = path.read_text()
        for key, needle in (("alpha", "alpha must be a number in"),
                            ("eps", "eps must be a finite number")):
            hits[key] += [path.name] * text.count(needle)
    assert hits == {"alpha": ["admissibility.py"], "eps": ["admissibility.py"]}, hits
