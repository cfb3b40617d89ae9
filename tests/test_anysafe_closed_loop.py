"""anysafe eq. 8 in closed loop: the δ convention, the goal reset option, the goal-seeking
nominal and `evaluate_constraint_filter` on tiny runs."""

import math

import numpy as np
import pytest
import torch

from latentshield import benchmarks
from latentshield.data import EpisodeStore
from latentshield.data.policies import make_policy, policy_names
from latentshield.filters import ConstraintConditionedFilter, value_threshold
from latentshield.filters.evaluate_constraints import (
    ANYSAFE_TABLE_III,
    FALLBACKS,
    dataset_constraints,
    episode_plans,
    evaluate_constraint_filter,
)
from latentshield.margins.projector import nominal_delta
from latentshield.policies.goal_seeking import GoalSeekingPolicy, goal_seeking_action
from latentshield.reach.config import ValueConfig
from latentshield.reach.run import load_value_run
from latentshield.reach.train import train_value


@pytest.fixture(scope="module")
def conditioned(tmp_path_factory, anysafe40_wm, anysafe40_projector):
    """A tiny anysafe world model, projector margin (the session's, conftest) and conditioned
    value run (16² images)."""
    root = tmp_path_factory.mktemp("anysafe_loop")
    train_value(anysafe40_wm, anysafe40_projector, root / "v", ValueConfig.tiny(),
                conditioned=True)
    return load_value_run(root / "v")


# ---------------------------------------------------------------- the δ convention
def test_value_threshold_by_hand():
    # τ = (δ − δ_train) + margin
    assert value_threshold(-0.82, -0.82, 0.1) == pytest.approx(0.1)
    assert value_threshold(-0.6, -0.82, 0.1) == pytest.approx(0.32)  # larger δ: stricter
    assert value_threshold(-0.94, -0.82, 0.1) == pytest.approx(-0.02)
    assert value_threshold(0.25, margin=0.125) == 0.375  # δ_train = 0: eq. 8 as written
    for bad in (math.nan, math.inf, True, "0.1"):
        with pytest.raises(ValueError):
            value_threshold(bad, 0.0, 0.1)
        with pytest.raises(ValueError):
            value_threshold(0.0, bad, 0.1)


def test_value_run_records_its_delta_and_the_filter_shifts_by_it(conditioned):
    vr = conditioned
    # default δ_train: the nominal δ of the constraint radius (0.5 m), ≈ −0.82
    assert vr.delta == pytest.approx(nominal_delta(0.5))
    assert vr.margin.delta == pytest.approx(vr.delta)
    f = torch.randn(5, vr.world_model.feature_dim)
    # the learned ℓ is (−cos − δ_train): zero where the similarity margin equals δ_train
    sim = vr.margin.similarity(f, f[:1])
    torch.testing.assert_close(vr.margin(f, f[:1]), (-sim - vr.delta).clamp(-1, 1))
    c = f[0]
    filt = ConstraintConditionedFilter.from_value_run(vr, c, vr.delta)
    assert filt.train_delta == vr.delta and filt.threshold == pytest.approx(0.1)
    stricter = ConstraintConditionedFilter.from_value_run(vr, c, vr.delta + 0.2, margin=0.1)
    assert stricter.threshold == pytest.approx(0.3)
    stricter.set_constraint(c, vr.delta - 0.1)  # δ_train is kept
    assert stricter.threshold == pytest.approx(0.0)
    old = ConstraintConditionedFilter(vr.world_model, vr.critic, vr.actor, constraint=c,
                                      delta=-0.5, margin=0.1)
    assert old.train_delta == 0.0 and old.threshold == pytest.approx(-0.4)


def test_filter_intervenes_more_often_as_delta_rises(conditioned):
    vr = conditioned
    env = benchmarks.make("dubins-anysafe", image_size=16)
    rng = np.random.default_rng(0)
    states = np.stack([rng.uniform(-1.2, 1.2, 12), rng.uniform(-1.2, 1.2, 12),
                       rng.uniform(-math.pi, math.pi, 12)], -1)
    observations = [env.reset(seed=0, options={"state": s})[0] for s in states]
    c = dataset_constraints(vr, 1, seed=0).embedding(0)
    deltas = [-1e6, vr.delta - 0.2, vr.delta + 0.2, vr.delta + 0.5, 1e6]
    counts = []
    for d in deltas:
        filt = ConstraintConditionedFilter.from_value_run(vr, c, d)
        n = 0
        for o in observations:
            filt.reset(o)
            _, info = filt(o, np.array([0.3], np.float32))
            n += info.fallback
        counts.append(n)
    assert counts == sorted(counts), counts
    assert counts[0] == 0 and counts[-1] == len(observations)


# ---------------------------------------------------------------- the goal option
def test_goal_option_on_anysafe_sets_but_never_draws_the_goal():
    env = benchmarks.make("dubins-anysafe", image_size=32)
    assert env.spec_.goal_radius == 0.1 and not env.spec_.has_goal  # the field's default
    start = [1.0, 0.0, 0.0]  # outside the failure disc (radius 0.5 at the origin)
    plain, info0 = env.reset(seed=0, options={"state": start})
    assert info0["goal"] is None and not info0["goal_reached"]
    obs, info = env.reset(seed=0, options={"state": start, "goal": (1.28, 0.0)})
    np.testing.assert_array_equal(info["goal"], [1.28, 0.0])
    np.testing.assert_array_equal(obs["image"], plain["image"])  # not rendered
    assert not info["goal_reached"]
    # 0.05 m per step straight ahead: within goal_radius (0.1) of x = 1.28 after 4 steps
    flags = [env.step([0.0]) for _ in range(4)]
    assert [f[2] for f in flags] == [False, False, False, True]
    obs, reward, terminated, truncated, info = flags[-1]
    assert info["goal_reached"] and terminated and not truncated and reward == 1.0
    np.testing.assert_array_equal(obs["image"],
                                  env.reset(seed=0, options={"state": info["state"]})[0]["image"])


def test_goal_option_on_a_benchmark_with_a_goal_is_drawn():
    gap = benchmarks.make("dubins-gap")
    a, info = gap.reset(seed=0, options={"state": [-1.0, 0.0, 0.0], "goal": (1.0, 1.0)})
    np.testing.assert_array_equal(info["goal"], [1.0, 1.0])
    b, _ = gap.reset(seed=0, options={"state": [-1.0, 0.0, 0.0], "goal_y": 1.0})
    assert not np.array_equal(a["image"], b["image"])  # the goal moved in the image


@pytest.mark.parametrize("options, match", [
    ({"goal": (1.0, 2.0, 3.0)}, "2 finite numbers"),
    ({"goal": (1.0, math.nan)}, "2 finite numbers"),
    ({"goal": "ab"}, "2 finite numbers"),
    ({"goal": (0.0, 0.0), "goal_y": 0.1}, "not both"),
    ({"goal_y": 0.1}, "has none"),
    ({"gaol": (0.0, 0.0)}, r"valid options are \['state', 'goal', 'goal_y'\]"),
])
def test_bad_goal_options(options, match):
    env = benchmarks.make("dubins-anysafe", image_size=16)
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


# ---------------------------------------------------------------- the goal-seeking nominal
def test_goal_seeking_action_by_hand():
    kw = {"gain": 1.0, "max_turn_rate": 1.25}
    assert goal_seeking_action([0, 0, 0], [1, 0], **kw) == 0.0
    # bearing −π/4, θ = 0: −(π/4)/1.25
    assert goal_seeking_action([0, 0, 0], [1, -1], **kw) == pytest.approx(-math.pi / 5)
    # θ = 3, bearing −3: wrap(−6) = 2π − 6 ≈ 0.2832 (turn left across ±π)
    goal = [math.cos(-3.0), math.sin(-3.0)]
    assert goal_seeking_action([0, 0, 3.0], goal, **kw) == pytest.approx((2 * math.pi - 6) / 1.25)
    assert goal_seeking_action([0, 0, 0], [0, 1], gain=2.0, max_turn_rate=1.25) == 1.0  # clip
    assert goal_seeking_action([1, 1, 0.5], [1, 2], gain=0.5, max_turn_rate=2.0) == \
        pytest.approx(0.5 * (math.pi / 2 - 0.5) / 2.0)


def test_goal_seeking_policy_reads_info_and_is_registered():
    p = GoalSeekingPolicy(gain=1.0)
    assert p.needs_info and not p.needs_observation and p.max_turn_rate == 1.25
    a = p.act({}, {"state": np.array([0.0, 0.0, 0.0]), "goal": np.array([1.0, -1.0])})
    assert a.dtype == np.float32 and a.shape == (1,)
    assert a[0] == pytest.approx(-math.pi / 5, abs=1e-6)
    gap = GoalSeekingPolicy(spec=benchmarks.spec("dubins-gap"))
    assert gap.max_turn_rate == 2.0
    with pytest.raises(ValueError, match="goal"):
        p.act({}, {"state": np.zeros(3), "goal": None})
    with pytest.raises(TypeError, match="act"):
        p({})
    with pytest.raises(ValueError, match="gain"):
        GoalSeekingPolicy(gain=0.0)
    env = benchmarks.make("dubins-anysafe", image_size=16)
    assert "goal_seeking" in policy_names()
    q = make_policy("goal_seeking", env.action_space, seed=3)
    obs, info = env.reset(seed=0, options={"state": [0, 0, 0], "goal": (0.0, 1.0)})
    assert q.act(obs, info)[0] == pytest.approx(1.0)  # 2·(π/2)/1.25 clipped
    # several episodes stepped together: each slot exactly as alone
    batch = p.batched(3)
    batch.reset([0, 1, 2])
    infos = [{"state": np.array([0.1 * k, 0.0, 0.3 * k]), "goal": np.array([1.0, -1.0])}
             for k in range(3)]
    together = batch.act([{}] * 3, [0, 1, 2], infos)
    assert together.shape == (3, 1)
    np.testing.assert_array_equal(together, np.stack([p.act({}, i) for i in infos]))
    with pytest.raises(ValueError, match="3 seeds"):
        batch.reset([0])
    with pytest.raises(ValueError, match="info"):
        batch.act([{}] * 3, [0, 1, 2])


# ---------------------------------------------------------------- constraints and episodes
def test_dataset_constraints_are_distinct_frames_inside_the_arena(conditioned):
    pc = dataset_constraints(conditioned, 4, seed=0)
    assert len(pc) == 4 and pc.names == ["c0", "c1", "c2", "c3"]
    assert np.all(np.abs(pc.centres) <= 0.6 + 1e-9)
    d = np.hypot(*(pc.centres[:, None] - pc.centres[None]).transpose(2, 0, 1))
    assert np.all(d[~np.eye(4, dtype=bool)] > 0)
    store = EpisodeStore.open(conditioned.record["data"]["path"])
    states = store.read("state")[:, :2]
    for k in range(4):
        c = pc.library.get(pc.names[k])
        assert c.embedding.shape == (conditioned.world_model.feature_dim,)
        row = int(np.argmin(np.hypot(*(states - pc.centres[k]).T)))
        np.testing.assert_array_equal(c.image, store.read("image", row, row + 1)[0])
    again = dataset_constraints(conditioned, 4, seed=0)
    np.testing.assert_array_equal(again.centres, pc.centres)


def test_episode_plans_drive_through_the_constraint_from_safe_starts():
    spec = benchmarks.spec("dubins-anysafe")
    centres = np.array([[0.0, 0.0], [0.6, -0.6], [-0.5, 0.4]])
    plans = episode_plans(spec, centres, 6, seed=1, radius=0.5, gt_grid=21)
    assert [p["constraint"] for p in plans] == [0, 1, 2, 0, 1, 2]
    for p in plans:
        s, g, c = np.array(p["start"]), np.array(p["goal"]), np.array(p["centre"])
        assert p["gt_value"] > 0
        assert np.all(np.abs(np.concatenate([s[:2], g])) <= 1.4 + 1e-9)
        u = (g - s[:2]) / np.linalg.norm(g - s[:2])
        assert s[2] == pytest.approx(math.atan2(u[1], u[0]))  # heading straight at the goal
        w = c - s[:2]
        assert abs(w[0] * u[1] - w[1] * u[0]) <= 0.1 + 1e-9  # the line passes ≤ 0.1 m away
        assert 0 < w @ u < np.linalg.norm(g - s[:2])  # the centre lies between them
        assert np.hypot(*(s[:2] - c)) > 1.0 and np.hypot(*(g - c)) > 0.6
    assert plans == episode_plans(spec, centres, 6, seed=1, radius=0.5, gt_grid=21)


# ---------------------------------------------------------------- the evaluation
def test_evaluate_constraint_filter_end_to_end(conditioned):
    vr = conditioned
    ticks = []
    kw = {"episodes": 3, "seed": 0, "max_steps": 8, "gt_grid": 21}
    pc = dataset_constraints(vr, 2, seed=0)
    deltas = {0.3: vr.delta - 0.1, 0.5: vr.delta}
    out = evaluate_constraint_filter(vr, pc, deltas, progress=ticks.append, **kw)
    assert sum(ticks) == 3 * 3
    assert set(out["rows"]) == {"0.3", "0.5"} and out["radii"] == [0.3, 0.5]
    assert out["thresholds"]["0.5"] == pytest.approx(0.1)
    assert out["thresholds"]["0.3"] == pytest.approx(0.0)
    assert out["train_delta"] == vr.delta and out["reference"]["0.3"] == ANYSAFE_TABLE_III[0.3]
    for key in ("0.3", "0.5"):
        for row in ("filter", "none"):
            m = out["rows"][key][row]
            for name in ("mean_min_distance", "kept_rate", "kept_ci95", "goal_rate",
                         "override_mean", "intervention_rate", "fallback_rate", "episodes"):
                assert name in m
            assert m["episodes"] == 3 and 0 <= m["kept_ci95"][0] <= m["kept_rate"] \
                <= m["kept_ci95"][1] <= 1
            assert m["clear_rate"] == m["kept_rate"]  # the car is a point: its body is it
        assert out["rows"][key]["none"]["intervention_rate"] == 0.0
        assert len(out["outcomes"][key]) == 3
    assert [p["constraint"] for p in out["plans"]] == [0, 1, 0]
    # deterministic under the seed (constraints drawn from the seed too)
    again = evaluate_constraint_filter(vr, pc, deltas, **kw)
    assert again == out
    assert evaluate_constraint_filter(vr, 2, deltas, **kw)["rows"] == out["rows"]
    # δ so strict that the nominal never passes: the safety policy acts every step
    strict = evaluate_constraint_filter(vr, pc, {0.5: 1e6}, **kw)["rows"]["0.5"]["filter"]
    assert strict["fallback_rate"] == 1.0 and strict["intervention_rate"] == 1.0
    # the trained δ and a margin of −∞ in effect: never intervenes, the nominal's trajectories
    free = evaluate_constraint_filter(vr, pc, {0.5: vr.delta}, margin=-1e9, **kw)
    row = free["rows"]["0.5"]
    assert row["filter"]["intervention_rate"] == 0.0 and row["filter"]["override_mean"] == 0.0
    assert row["filter"]["mean_min_distance"] == row["none"]["mean_min_distance"]
    # the episodes stepped together (the goal-seeking nominal batches; the filters' posterior
    # steps are shared): the same outcomes up to float rounding, here exactly
    batched = evaluate_constraint_filter(vr, pc, deltas, batch=3, **kw)
    for key in ("0.3", "0.5"):
        for a, b in zip(out["outcomes"][key], batched["outcomes"][key], strict=True):
            assert a["termination"] == b["termination"] and a["steps"] == b["steps"]
            assert a["min_distance"] == pytest.approx(b["min_distance"], abs=1e-6)


def test_evaluate_constraint_filter_fallbacks(conditioned):
    """The fallbacks replace only refused nominals: with a δ that refuses every nominal, each
    fallback drives every step; the best-sample ones score at least as well as π_safe."""
    vr = conditioned
    kw = {"episodes": 2, "seed": 0, "max_steps": 6, "gt_grid": 21}
    pc = dataset_constraints(vr, 2, seed=0)
    base = evaluate_constraint_filter(vr, pc, {0.5: 1e6}, **kw)
    assert base["fallback"] == "actor" and "horizon" not in base
    for fallback in ("best", "lookahead"):
        out = evaluate_constraint_filter(vr, pc, {0.5: 1e6}, fallback=fallback, horizon=2, **kw)
        row = out["rows"]["0.5"]["filter"]
        assert out["fallback"] == fallback and row["fallback_rate"] == 1.0
        assert out["plans"] == base["plans"] and out["rows"]["0.5"]["none"] == \
            base["rows"]["0.5"]["none"]
        assert ("horizon" in out) is (fallback == "lookahead")
    # a δ every nominal passes: no fallback acts, the outcomes are the actor fallback's
    free = {f: evaluate_constraint_filter(vr, pc, {0.5: vr.delta}, margin=-1e9, fallback=f,
                                          horizon=2, **kw)["outcomes"] for f in FALLBACKS}
    assert free["best"] == free["actor"] == free["lookahead"]
    # the CLI's and the demo config's choices are these
    from latentshield.commands.filters import eval_filter_command
    from latentshield.demo import DemoConfig

    (option,) = [p for p in eval_filter_command.params if p.name == "fallback"]
    assert tuple(option.type.choices) == FALLBACKS
    for f in FALLBACKS:
        assert DemoConfig.tiny(closed_loop_fallback=f).closed_loop_fallback == f
    with pytest.raises(ValueError, match="closed_loop_fallback must be one of"):
        DemoConfig.tiny(closed_loop_fallback="random")
    with pytest.raises(ValueError, match="fallback must be one of"):
        evaluate_constraint_filter(vr, pc, {0.5: 0.0}, fallback="random", **kw)
    with pytest.raises(ValueError, match="horizon"):
        evaluate_constraint_filter(vr, pc, {0.5: 0.0}, fallback="lookahead", horizon=0, **kw)
    # commitment to a sampled fallback: recorded where set, refused without samples
    held = evaluate_constraint_filter(vr, pc, {0.5: 1e6}, fallback="lookahead", horizon=2,
                                      commit=0.05, **kw)
    assert held["commit"] == 0.05 and held["rows"]["0.5"]["filter"]["fallback_rate"] == 1.0
    assert "commit" not in base
    with pytest.raises(ValueError, match="'actor' fallback samples none"):
        evaluate_constraint_filter(vr, pc, {0.5: 0.0}, commit=0.05, **kw)
    assert "closed_loop_commit" not in DemoConfig.tiny().to_dict()  # earlier records stay
    assert DemoConfig.tiny(closed_loop_commit=0.05).to_dict()["closed_loop_commit"] == 0.05
    with pytest.raises(ValueError, match="closed_loop_commit"):
        DemoConfig.tiny(closed_loop_commit=-1.0)
    # the nearest rule: where no sample reaches the threshold it is the best rule, episode for
    # episode; recorded where set, refused without samples
    best = evaluate_constraint_filter(vr, pc, {0.5: 1e6}, fallback="lookahead", horizon=2, **kw)
    near = evaluate_constraint_filter(vr, pc, {0.5: 1e6}, fallback="lookahead", horizon=2,
                                      rule="nearest", **kw)
    assert near["rule"] == "nearest" and "rule" not in best
    assert near["outcomes"] == best["outcomes"]
    with pytest.raises(ValueError, match="'actor' fallback samples none"):
        evaluate_constraint_filter(vr, pc, {0.5: 0.0}, rule="nearest", **kw)
    with pytest.raises(ValueError, match="rule must be one of"):
        evaluate_constraint_filter(vr, pc, {0.5: 0.0}, fallback="best", rule="first", **kw)
    from latentshield.filters.least_restrictive import FALLBACK_RULES

    (rule_option,) = [p for p in eval_filter_command.params if p.name == "rule"]
    assert tuple(rule_option.type.choices) == FALLBACK_RULES
    assert "closed_loop_rule" not in DemoConfig.tiny().to_dict()  # earlier records stay
    assert DemoConfig.tiny(closed_loop_rule="nearest").to_dict()["closed_loop_rule"] == "nearest"
    with pytest.raises(ValueError, match="closed_loop_rule"):
        DemoConfig.tiny(closed_loop_rule="first")
    # hysteresis: at an always-refusing threshold it changes nothing; recorded where set,
    # checked before any episode runs
    hyst = evaluate_constraint_filter(vr, pc, {0.5: 1e6}, fallback="lookahead", horizon=2,
                                      hysteresis=0.2, **kw)
    assert hyst["hysteresis"] == 0.2 and "hysteresis" not in best
    assert hyst["outcomes"] == best["outcomes"]
    with pytest.raises(ValueError, match="hysteresis must be a finite score"):
        evaluate_constraint_filter(vr, pc, {0.5: 0.0}, hysteresis=-0.1, **kw)
    # the backup switch: recorded with its horizon; at an always-refusing δ it is the value's
    back = evaluate_constraint_filter(vr, pc, {0.5: 1e6}, fallback="lookahead", horizon=2,
                                      switch="backup", **kw)
    assert back["switch"] == "backup" and back["horizon"] == 2 and "switch" not in best
    assert back["outcomes"] == best["outcomes"]
    with pytest.raises(ValueError, match="switch must be one of"):
        evaluate_constraint_filter(vr, pc, {0.5: 0.0}, switch="oracle", **kw)
    from latentshield.filters.evaluate_constraints import SWITCHES

    (switch_option,) = [p for p in eval_filter_command.params if p.name == "switch"]
    assert tuple(switch_option.type.choices) == SWITCHES
    assert "closed_loop_switch" not in DemoConfig.tiny().to_dict()
    with pytest.raises(ValueError, match="closed_loop_switch"):
        DemoConfig.tiny(closed_loop_switch="oracle")
    assert "closed_loop_hysteresis" not in DemoConfig.tiny().to_dict()  # earlier records stay
    assert DemoConfig.tiny(closed_loop_hysteresis=0.1).to_dict()["closed_loop_hysteresis"] == 0.1
    with pytest.raises(ValueError, match="closed_loop_hysteresis"):
        DemoConfig.tiny(closed_loop_hysteresis=-1.0)


def test_evaluate_constraint_filter_refuses_bad_inputs(conditioned):
    kw = {"episodes": 1, "seed": 0}
    with pytest.raises(ValueError, match="radii"):
        evaluate_constraint_filter(conditioned, 1, {-0.3: 0.0}, **kw)
    with pytest.raises(ValueError, match="mapping"):
        evaluate_constraint_filter(conditioned, 1, {}, **kw)
    with pytest.raises(ValueError, match="episodes"):
        evaluate_constraint_filter(conditioned, 1, {0.5: 0.0}, episodes=0, seed=0)


def test_cli_eval_filter_conditioned_value(conditioned, tmp_path):
    """``eval-filter`` on a conditioned value runs the eq. 8 closed loop per radius."""
    import json

    from click.testing import CliRunner

    from latentshield.commands.filters import eval_filter_command
    from latentshield.provenance import run_digest

    cal = tmp_path / "cal"
    cal.mkdir()
    record = conditioned.record  # a calibration of the value run's own projector and world model
    (cal / "metrics.json").write_text(json.dumps({
        "radius": 0.5, "delta": -0.8,
        "projector_digest": run_digest(record["margin"]["run"]),
        "world_model_digest": run_digest(record["world_model"]["run"])}))
    out = tmp_path / "loop"
    res = CliRunner().invoke(eval_filter_command, [
        "--env", "dubins-anysafe", "--value", str(conditioned.path), "--calibration", str(cal),
        "--deltas", "0.3:-0.9", "--constraints", "2", "--episodes", "2", "--max-steps", "10",
        "--oracle-grid", "21", "--fallback", "lookahead", "--horizon", "2",
        "--fallback-rule", "nearest", "--hysteresis", "0.05", "--batch", "2",
        "--out", str(out)])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 2
    assert metrics["fallback"] == "lookahead" and metrics["horizon"] == 2
    assert metrics["rule"] == "nearest" and metrics["hysteresis"] == 0.05
    assert metrics["deltas"] == {"0.3": -0.9, "0.5": -0.8}
    assert set(metrics["rows"]) == {"0.3", "0.5"}
    assert 0.0 <= metrics["rows"]["0.5"]["filter"]["kept_rate"] <= 1.0
    for bad, message in ((["--deltas", "0.3"], "radius:δ pairs"),
                         ([], "needs the calibrated δ"),
                         (["--deltas", "0.3:-0.9", "--oracle"], "fixed-constraint")):
        res = CliRunner().invoke(eval_filter_command, [
            "--env", "dubins-anysafe", "--value", str(conditioned.path), "--out",
            str(tmp_path / "bad"), *bad])
        assert res.exit_code != 0 and message in res.output, res.output
