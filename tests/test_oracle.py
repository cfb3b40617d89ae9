"""Oracle filters (ground truth at the true state), the Wilson interval and the closed-loop
table."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from latentshield import benchmarks
from latentshield.eval.stats import wilson_interval
from latentshield.filters.least_restrictive import LeastRestrictiveFilter
from latentshield.filters.oracle import (
    GroundTruthActor,
    GroundTruthCritic,
    TrueStateModel,
    check_oracle_spec,
    oracle_filters,
    oracle_rows,
    solve_oracle,
)
from latentshield.filters.table import add_oracle_ratios, closed_loop_table, oracle_row


class _Linear:
    """A stand-in value function V(s) = w · s, for hand-computed backups."""

    def __init__(self, spec, gamma: float, w) -> None:
        self.spec, self.gamma = spec.to_dict(), gamma
        self.w = torch.tensor(w, dtype=torch.float64)

    def query(self, states: torch.Tensor) -> torch.Tensor:
        return states.double() @ self.w


@pytest.fixture(scope="module")
def gap():
    return benchmarks.spec("dubins-gap")


def test_critic_is_the_discounted_backup_by_hand(gap):
    # s = (-1, 0, 0), straight ahead: x' = -1 + 0.1 exactly (RK4 of a straight line).
    # ℓ(s) = |(-1, 0) - (0.25, ±0.65)| - 0.5 = sqrt(1.985) - 0.5; V(s') = x' = -0.9, γ = 0.5:
    # Q = 0.5 ℓ + 0.5 min(ℓ, -0.9) = 0.5 ℓ - 0.45.
    critic = GroundTruthCritic(_Linear(gap, 0.5, [1.0, 0.0, 0.0]), gap)
    q = critic.q(torch.tensor([[-1.0, 0.0, 0.0]], dtype=torch.float64),
                 torch.zeros(1, 1, dtype=torch.float64))
    ell = math.sqrt(1.25 ** 2 + 0.65 ** 2) - 0.5
    assert q.item() == pytest.approx(0.5 * ell - 0.45, abs=1e-9)
    # inside an obstacle ℓ < 0 bounds Q: Q = (1-γ)ℓ + γ min(ℓ, V') ≤ ℓ
    inside = torch.tensor([[0.25, 0.65, 0.0]], dtype=torch.float64)
    assert critic.q(inside, torch.zeros(1, 1, dtype=torch.float64)).item() \
        == pytest.approx(-0.5, abs=1e-9)


def test_actor_takes_the_best_action(gap):
    # V(s) = y: heading east, a left turn (a = +1) raises y the most.
    critic = GroundTruthCritic(_Linear(gap, 0.9, [0.0, 1.0, 0.0]), gap)
    actor = GroundTruthActor(critic, n_actions=5)
    a = actor.action(torch.tensor([[-1.0, 0.0, 0.0], [-1.0, 0.0, math.pi]]))
    assert a.tolist() == [[1.0], [-1.0]]  # heading west, a right turn raises y
    with pytest.raises(ValueError, match="n_actions"):
        GroundTruthActor(critic, n_actions=1)


def test_spec_mismatch_is_refused(gap):
    vf = _Linear(gap, 0.9, [1.0, 0.0, 0.0])
    check_oracle_spec(vf.spec, gap.replace(image_size=32, max_steps=10))  # episodes only: fine
    with pytest.raises(ValueError, match="dt"):
        check_oracle_spec(vf.spec, gap.replace(dt=0.05))
    with pytest.raises(ValueError, match="dubins-anysafe"):
        check_oracle_spec(vf.spec, benchmarks.spec("dubins-anysafe"))


@pytest.fixture(scope="module")
def truth(gap):
    return solve_oracle(gap, gamma=0.9999, grid=31)


def _obs(state):
    return {"image": np.zeros((64, 64, 3), np.uint8), "proprio": np.zeros(2, np.float32),
            "state": np.asarray(state, dtype=np.float64)}


def test_oracle_lr_overrides_only_near_failure(gap, truth):
    wm = TrueStateModel(gap)
    critic = GroundTruthCritic(truth, gap)
    filt = LeastRestrictiveFilter(wm, critic, GroundTruthActor(critic), eps=0.05)
    assert filt.needs_state
    # 0.25 m left of the upper disc's edge, heading straight at it: the straight nominal leads
    # into the disc, so the oracle switches to its safe action.
    near = _obs([-0.5, 0.65, 0.0])
    filt.reset(near)
    action, info = filt(near, np.zeros(1, np.float32))
    assert info.intervened and info.fallback and info.nominal_value < 0.05
    # far from both discs, heading away from them: nothing to do
    far = _obs([-1.2, 0.0, math.pi / 2])
    filt.reset(far)
    action, info = filt(far, np.zeros(1, np.float32))
    assert not info.intervened and action.tolist() == [0.0]
    with pytest.raises(ValueError, match="state"):
        filt.reset({"image": near["image"], "proprio": near["proprio"]})


def test_oracle_rows_names_and_closed_loop(gap, truth):
    from latentshield.filters.evaluate import evaluate_filters
    from latentshield.filters.passthrough import NoFilter

    rows = oracle_rows(truth, gap, ["lr", "cbf"], alphas=(0.7,), eps_values=(0.2, 0.05))
    assert list(rows) == ["oracle_lr_eps0.2", "oracle_cbf_a0.7_eps0.2",
                          "oracle_lr_eps0.05", "oracle_cbf_a0.7_eps0.05"]
    with pytest.raises(ValueError, match="oracle rows"):
        oracle_filters(truth, gap, ["none"])
    small = {"none": lambda: NoFilter(1), "oracle_lr_eps0.05": rows["oracle_lr_eps0.05"]}
    # starts left of the gap, headed at it: the random nominal fails in some episodes
    box = {"image_size": 16, "init_x": (-0.9, -0.7), "init_y": (-0.3, 0.3),
           "init_theta": (-0.3, 0.3)}
    out = evaluate_filters("dubins-gap", None, "random", small, 4, 7, max_steps=30,
                           env_overrides=box)
    m = out.metrics["oracle_lr_eps0.05"]
    assert out.metrics["none"]["safety_rate"] < 1.0
    assert m["safety_rate"] == 1.0
    assert list(m)[:3] == ["episodes", "safe_goal_rate", "safe_goal_ci"]
    assert m["min_margin_mean"] >= 0.0
    # every episode's minimum true margin is ≤ its initial margin
    none = out.trajectories["none"]
    for ep in none:
        assert ep["min_margin"] == pytest.approx(ep["margin"].min())
        assert ep["min_margin"] <= ep["margin"][0]


def test_wilson_interval_by_hand():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    low, high = wilson_interval(100, 100)
    assert high == 1.0 and low == pytest.approx(0.96301, abs=1e-5)
    for bad in ((11, 10), (-1, 10), (0, 0), (1.5, 10)):
        with pytest.raises(ValueError):
            wilson_interval(*bad)


def test_oracle_ratios_and_table():
    base = {"safe_goal_ci": [0.1, 0.9], "safety_rate": 1.0, "goal_rate": 0.5,
            "override_mean": 1.0, "override_std": 0.5, "intervention_rate": 0.2,
            "min_margin_mean": 0.1, "min_margin_p5": 0.02}
    metrics = {"none": {**base, "safe_goal_rate": 0.3},
               "cbf_a0.7": {**base, "safe_goal_rate": 0.4},
               "lr": {**base, "safe_goal_rate": 0.2},
               oracle_row("cbf_a0.7", 0.2): {**base, "safe_goal_rate": 0.8},
               oracle_row("lr", 0.2): {**base, "safe_goal_rate": 0.0}}
    out = add_oracle_ratios(metrics, 0.2)
    assert out["cbf_a0.7"]["oracle_ratio"] == pytest.approx(0.5)
    assert out["cbf_a0.7"]["oracle_row"] == "oracle_cbf_a0.7_eps0.2"
    assert out["lr"]["oracle_ratio"] is None  # the oracle never reached the goal safely
    assert "oracle_ratio" not in out["none"] and "oracle_ratio" not in metrics["cbf_a0.7"]
    table = closed_loop_table([{"row": k, "eps": 0.2, **m} for k, m in out.items()])
    assert table.splitlines()[0].startswith("| row | ε | safe ∧ goal")
    assert "| cbf_a0.7 | 0.2 | 0.40 [0.10, 0.90] | 1.00 | 0.50 |" in table
    with pytest.raises(ValueError):
        oracle_row("oracle_lr", 0.1)
