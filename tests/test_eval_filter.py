"""Closed-loop filter evaluation (`filters.evaluate`), its figures, the split / bf16 fast path
(`filters.split`), the latency benchmark (`filters.bench`) and the eval-filter / bench-filter
commands. Everything runs at toy sizes: a tiny world model, margin and untrained value networks."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from latentshield import benchmarks
from latentshield.benchmarks import spec as benchmark_spec
from latentshield.commands.filters import bench_filter_command, eval_filter_command
from latentshield.data import EpisodeStore, collect
from latentshield.eval.trajectories import plot_filter_trajectories, write_filter_gif
from latentshield.filters import (
    GridSampler,
    InterpolationSampler,
    NoFilter,
    SafetyFilter,
    SampledCBFFilter,
)
from latentshield.filters.base import Decision
from latentshield.filters.bench import bench_filter, bench_networks
from latentshield.filters.evaluate import (
    default_sampler,
    evaluate_filters,
    evaluation_spec,
    filter_metrics,
    parse_alphas,
    standard_filters,
)
from latentshield.filters.results import FilterEvaluation, FilterRow
from latentshield.filters.split import ScreenedCBFFilter, SplitCritic, fast_cbf_filter
from latentshield.margins import SmoothConfig
from latentshield.margins.train import train_margin
from latentshield.provenance import upstream
from latentshield.reach.config import ValueConfig
from latentshield.reach.ddpg import Critic
from latentshield.reach.run import load_value_run, networks, save_value_run
from latentshield.worldmodels.registry import load_world_model
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.train import train_world_model

EPISODES = 3
MAX_STEPS = 12


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def value_dir(tmp_path_factory):
    """A tiny value run on dubins-gap (16² images): tiny world model and smooth margin, and
    untrained actor/critic saved as a value run."""
    root = tmp_path_factory.mktemp("evalfilter")
    collect("dubins-gap", "random", episodes=24, out=root / "store", max_steps=30, seed=0,
            env_overrides={"image_size": 16})
    train_world_model(root / "store", root / "wm",
                      RSSMConfig.tiny(proprio_dim=2, action_dim=1, holdout_fraction=0.25))
    train_margin(root / "wm", root / "margin", SmoothConfig.tiny(steps=10), figure=False)
    wm = load_world_model(root / "wm")
    with EpisodeStore.open(root / "store") as store:
        spec = store.spec
    config = ValueConfig.tiny()
    torch.manual_seed(0)
    nets = networks(wm.feature_dim, 1, 0, config.hidden)
    record = {"config": config.to_dict(), "feature_dim": wm.feature_dim, "action_dim": 1,
              "constraint_dim": 0, "conditioned": False,
              "world_model": upstream(root / "wm"),
              "margin": {**upstream(root / "margin"), "kind": "gp"},
              "margin_delta": 0.0, "fixed_constraint": None, "spec": spec}
    return save_value_run(root / "value", nets, record)


@pytest.fixture(scope="module")
def value_run(value_dir):
    return load_value_run(value_dir)


@pytest.fixture(scope="module")
def results(value_run):
    rows = standard_filters(value_run, ["none", "lr", "cbf"], alphas=(0.7, 0.95), eps=0.1)
    return evaluate_filters("dubins-gap", value_run, "mppi", rows, EPISODES, seed=0,
                            max_steps=MAX_STEPS)


class Echo(SafetyFilter):
    """A hand-made filter that always executes the nominal (and says so)."""

    kind = "echo"

    def __init__(self, action_dim: int = 1) -> None:
        self._a = action_dim
        self.resets = 0

    @property
    def action_dim(self) -> int:
        return self._a

    def reset(self, obs: Mapping[str, Any]) -> None:
        self.resets += 1

    def _decide(self, obs, nominal):
        return Decision(action=nominal.clone())


# ---------------------------------------------------------------- evaluate_filters
def test_metrics_keys_and_ranges(results):
    assert list(results.metrics) == ["none", "lr", "cbf_a0.7", "cbf_a0.95"]
    assert results.rows == (FilterRow("none"), FilterRow("least_restrictive"),
                            FilterRow("sampled_cbf", alpha=0.7),
                            FilterRow("sampled_cbf", alpha=0.95))
    for name, m in results.metrics.items():
        assert m["episodes"] == EPISODES
        for key in ("safety_rate", "goal_rate", "safe_goal_rate", "stall_rate",
                    "out_of_bounds_rate", "intervention_rate", "fallback_rate"):
            assert 0.0 <= m[key] <= 1.0, (name, key)
        assert 0.0 <= m["interventions"] <= MAX_STEPS
        assert 1 <= m["mean_steps"] <= MAX_STEPS
        assert m["override_mean"] >= 0 and m["override_std"] >= 0
        # |Δa| is physical: at most the full action range 2 × max_turn_rate (rad/s)
        assert m["override_mean"] <= 2 * benchmark_spec("dubins-gap").max_turn_rate + 1e-6
        assert 0 <= m["latency_ms"] <= m["latency_p95_ms"]
        assert m["goal_rate"] + m["stall_rate"] <= 1.0
    none = results.metrics["none"]
    assert none["interventions"] == 0 and none["override_mean"] == 0.0
    assert results.max_steps == MAX_STEPS
    # the MPPI demonstrations' start box was applied under the value run's spec
    assert results.spec.init_x == (-1.5, -1.0) and results.spec.image_size == 16
    assert results.action_scale == benchmark_spec("dubins-gap").max_turn_rate
    json.dumps(results.metrics)  # JSON-ready


def test_rows_are_comparable(results):
    trajs = results.trajectories
    for name in ("lr", "cbf_a0.7", "cbf_a0.95"):
        for a, b in zip(trajs["none"], trajs[name], strict=True):
            assert a["env_seed"] == b["env_seed"] and a["policy_seed"] == b["policy_seed"]
            np.testing.assert_array_equal(a["states"][0], b["states"][0])
            np.testing.assert_array_equal(a["goal"], b["goal"])
            # the first nominal is the same policy call on the same observation
            np.testing.assert_array_equal(a["nominal"][0], b["nominal"][0])
    starts = {tuple(e["initial_state"]) for e in results.episodes["none"]}
    assert len(starts) == EPISODES  # different episodes start differently


def test_per_episode_records_are_consistent(results):
    scale = benchmark_spec("dubins-gap").max_turn_rate
    for eps in results.trajectories.values():
        for ep in eps:
            t = ep["steps"]
            assert ep["states"].shape == (t + 1, 3) and ep["failure"].shape == (t + 1,)
            assert ep["actions"].shape == ep["nominal"].shape == (t, 1)
            changed = np.any(ep["actions"] != ep["nominal"], axis=1)
            np.testing.assert_array_equal(changed, ep["intervened"])
            np.testing.assert_allclose(ep["override"],
                                       np.abs(ep["actions"] - ep["nominal"])[:, 0] * scale,
                                       rtol=1e-6, atol=1e-9)
            assert ep["safe"] == (not ep["failure"].any())
            assert not (ep["goal_reached"] and ep["stalled"])
    m = filter_metrics(results.trajectories["lr"])
    assert m == results.metrics["lr"]


def test_none_row_matches_collect(value_run, tmp_path):
    """The unfiltered row reproduces `collect` (what eval-policy runs) with the same seed."""
    from latentshield.policies.diffusion import rollout_metrics

    res = evaluate_filters("dubins-gap", value_run, "mppi", {"none": lambda: NoFilter(1)},
                           EPISODES, seed=5, max_steps=MAX_STEPS)
    collect("dubins-gap", "mppi", episodes=EPISODES, out=tmp_path / "store", seed=5,
            max_steps=MAX_STEPS, env_overrides={"image_size": 16})
    ref = rollout_metrics(tmp_path / "store")
    m = res.metrics["none"]
    assert (m["safety_rate"], m["goal_rate"]) == (ref["safe_rate"], ref["goal_rate"])
    assert m["mean_steps"] == ref["mean_steps"]
    with EpisodeStore.open(tmp_path / "store") as store:
        for i, ep in enumerate(res.trajectories["none"]):
            np.testing.assert_allclose(ep["states"], store.episode(i)["state"])
            assert store.metadata(i)["termination"] == ep["termination"]


def test_echo_filter_matches_none(value_run):
    echo = Echo()
    rows = {"none": lambda: NoFilter(1), "echo": lambda: echo}
    res = evaluate_filters("dubins-gap", value_run, "mppi", rows, EPISODES, seed=3,
                           max_steps=MAX_STEPS, record_trajectories=False)
    assert res.trajectories is None and "trajectories" not in res.to_dict()
    assert res.rows == (FilterRow("none"), FilterRow("echo"))  # a row of one's own filter
    m, ref = res.metrics["echo"], res.metrics["none"]
    assert m["override_mean"] == 0.0 and m["override_std"] == 0.0
    assert m["interventions"] == 0.0 and m["intervention_rate"] == 0.0
    for key in ("safety_rate", "goal_rate", "stall_rate", "mean_steps"):
        assert m[key] == ref[key]
    assert res.episodes["echo"] == res.episodes["none"]
    assert echo.resets == EPISODES


def test_evaluation_spec_and_bad_inputs(value_run):
    spec, overrides = evaluation_spec("dubins-gap", value_run, None, max_steps=7)
    assert spec.max_steps == 7 and spec.image_size == 16 and overrides == {"max_steps": 7}
    with pytest.raises(ValueError, match="trained on 'dubins-gap'"):
        evaluation_spec("dubins-anysafe", value_run)
    with pytest.raises(ValueError, match="world model reads 16"):
        evaluation_spec("dubins-gap", value_run, env_overrides={"image_size": 32})
    with pytest.raises(ValueError, match="unknown filter"):
        standard_filters(value_run, ["cbf", "mpc"])
    for bad in ([-0.1], [1.5], [0.5, 0.5], []):
        with pytest.raises(ValueError, match="alpha"):
            parse_alphas(bad)
    with pytest.raises(ValueError, match="episodes"):
        evaluate_filters("dubins-gap", value_run, "mppi", {"none": lambda: NoFilter(1)}, 0, 0)
    assert isinstance(default_sampler(1), GridSampler) and default_sampler(1).n_samples == 27
    assert isinstance(default_sampler(7), InterpolationSampler)
    assert default_sampler(3).n_samples == 2 + 10 ** 3


# ---------------------------------------------------------------- typed rows and results
def test_filter_row_names_by_hand():
    assert FilterRow("sampled_cbf", alpha=0.7).name == "cbf_a0.7"
    assert FilterRow("model_based_cbf", "gp", alpha=0.85, eps=0.1).name == "cbf_mb_a0.85"
    assert FilterRow("least_restrictive", eps=0.2).name == "lr"
    assert FilterRow("none").name == "none"
    assert FilterRow("echo").name == "echo"  # a caller's own filter is named by its kind
    twin = FilterRow("sampled_cbf", "gp", alpha=0.7, eps=0.2).oracle(0.05)
    assert twin == FilterRow("sampled_cbf", "oracle", alpha=0.7, eps=0.05)
    assert twin.name == "oracle_cbf_a0.7_eps0.05" and twin.scheme == "cbf_a0.7"
    for name, row in (("cbf_a0.7", FilterRow("sampled_cbf", alpha=0.7)),
                      ("cbf_mb_a1", FilterRow("model_based_cbf", alpha=1.0)),
                      ("lr", FilterRow("least_restrictive")), ("none", FilterRow("none")),
                      ("oracle_lr_eps0.1", FilterRow("least_restrictive", "oracle", eps=0.1)),
                      ("oracle_cbf_mb_a0.95_eps0.05",
                       FilterRow("model_based_cbf", "oracle", alpha=0.95, eps=0.05)),
                      ("oracle_lr", FilterRow("least_restrictive", "oracle")),
                      ("echo", FilterRow("echo"))):
        assert FilterRow.parse(name) == row and row.name == name
    for bad in ("cbf_a0.70", "sampled_cbf", "oracle_oracle_lr", ""):
        with pytest.raises(ValueError):
            FilterRow.parse(bad)
    for oracle in (twin, FilterRow.parse("oracle_lr")):
        with pytest.raises(ValueError, match="already an oracle row"):
            oracle.oracle(0.1)


def test_the_demo_labels_rows_from_their_fields():
    from latentshield.demo.stages.filters import _label

    assert _label(FilterRow("none", "gp")) == "none"
    assert _label(FilterRow("sampled_cbf", "gp@0.2", alpha=0.7, eps=0.2)) == "gp@0.2/cbf_a0.7"
    assert _label(FilterRow("least_restrictive", "oracle", eps=0.05)) == "oracle/lr@0.05"
    assert _label(FilterRow.parse("oracle_cbf_a0.95_eps0.12")) == "oracle/cbf_a0.95@0.12"


def test_filter_evaluation_to_dict_by_hand():
    spec = benchmark_spec("dubins-gap").replace(max_steps=7, init_x=(-1.0, -0.5))
    m = {"episodes": 1, "safety_rate": 1.0}
    ev = FilterEvaluation(rows=(FilterRow("none"),), metrics={"none": m},
                          episodes={"none": [{"safe": True}]}, spec=spec, env="dubins-gap",
                          env_overrides={"init_x": (-1.0, -0.5), "max_steps": 7}, seed=3,
                          policy="random", action_scale=1.25)
    assert ev.max_steps == 7
    assert ev.to_dict() == {"filters": {"none": m}, "episodes": {"none": [{"safe": True}]},
                            "spec": spec.to_dict(), "env": "dubins-gap",
                            "env_overrides": {"init_x": [-1.0, -0.5], "max_steps": 7},
                            "seed": 3, "max_steps": 7, "policy": "random",
                            "action_scale": 1.25}
    traj = dataclasses.replace(ev, trajectories={"none": []}).to_dict()
    assert list(traj)[-1] == "trajectories" and traj["trajectories"] == {"none": []}


def test_to_dict_is_the_legacy_result(results):
    """`to_dict()` is the dict `evaluate_filters` returned before it returned a dataclass: the
    same keys in the same order, spec as its dict, tuples of the overrides as lists."""
    d = results.to_dict()
    assert list(d) == ["filters", "episodes", "spec", "env", "env_overrides", "seed",
                       "max_steps", "policy", "action_scale", "trajectories"]
    assert d["filters"] == results.metrics and d["episodes"] == results.episodes
    assert d["trajectories"] == results.trajectories
    assert d["spec"] == results.spec.to_dict()
    assert benchmarks.spec_from_dict(d["spec"]) == results.spec
    start = benchmarks.get("dubins-gap").demonstrator(results.spec).default_env_overrides
    assert d["env_overrides"] == {**{k: list(v) for k, v in start.items()},
                                  "max_steps": MAX_STEPS}
    assert results.env_overrides == {**start, "max_steps": MAX_STEPS}
    assert (d["env"], d["seed"], d["max_steps"], d["policy"]) == ("dubins-gap", 0, MAX_STEPS,
                                                                 "mppi")
    assert type(d["seed"]) is int and type(d["action_scale"]) is float
    json.dumps({k: v for k, v in d.items() if k != "trajectories"}, sort_keys=True)


# ---------------------------------------------------------------- figures
def test_figures(results, tmp_path):
    png = plot_filter_trajectories(results.spec, results, tmp_path / "t.png")
    assert png.stat().st_size > 1000
    # the spec and results as JSON dicts draw the same figure
    again = plot_filter_trajectories(results.spec.to_dict(), results.to_dict(), tmp_path / "d.png")
    assert again.read_bytes() == png.read_bytes()
    ep = results.trajectories["cbf_a0.7"][0]
    gif = write_filter_gif(ep["states"], results.spec, tmp_path / "e.gif", fps=5,
                           goal=ep["goal"], intervened=ep["intervened"], failure=ep["failure"],
                           size=32)
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == ep["steps"] + 1
    with pytest.raises(ValueError, match="no trajectories"):
        plot_filter_trajectories(results.spec, {"filters": {}, "episodes": {}},
                                 tmp_path / "x.png")


# ---------------------------------------------------------------- split critic and bf16
def test_split_critic_equals_plain_critic():
    torch.manual_seed(0)
    for c_dim in (0, 3):
        critic = Critic(40, 2, c_dim, (64, 64)).eval()
        split = SplitCritic(critic, 2)
        f = torch.randn(1, 40)
        a = torch.rand(50, 2) * 2 - 1
        c = torch.randn(1, c_dim) if c_dim else None
        with torch.inference_mode():
            ce = None if c is None else c.expand(50, -1)
            ref = critic.q(f.expand(50, -1), a, ce)
            torch.testing.assert_close(split.q(f.expand(50, -1), a, ce), ref, atol=1e-5,
                                       rtol=0)
            # a real batch (rows not shared) takes the ordinary path
            fb, cb = torch.randn(50, 40), (None if c is None else torch.randn(50, c_dim))
            torch.testing.assert_close(split.q(fb, a, cb), critic.q(fb, a, cb), atol=1e-5,
                                       rtol=0)
    with pytest.raises(TypeError):
        SplitCritic(torch.nn.Linear(3, 1), 1)


@pytest.mark.parametrize("action_dim", [1, 7])
def test_bf16_fast_path_picks_the_float32_action(action_dim):
    """200 random states: the bf16 split critic screened in float32 (`fast_cbf_filter`) executes
    the same action as the plain float32 filter on ≥ 99 % of them, with a 27-sample grid
    (A = 1) and 380 Table-10 interpolation samples (A = 7)."""
    sampler = GridSampler(1, 25) if action_dim == 1 else InterpolationSampler.table10(20)
    wm, critic, actor = bench_networks(action_dim, feature_dim=544, hidden=(256, 256, 256))
    ref = SampledCBFFilter(wm, critic, actor, eps=0.0, alpha=0.9, sampler=sampler)
    f32 = fast_cbf_filter(wm, critic, actor, eps=0.0, alpha=0.9, sampler=sampler,
                          precision="float32")
    fast = fast_cbf_filter(wm, critic, actor, eps=0.0, alpha=0.9, sampler=sampler)
    assert isinstance(fast, ScreenedCBFFilter)
    rng = np.random.default_rng(0)
    same = same32 = moved = 0
    for _ in range(200):
        _, ((a_ref, info), (a_32, _), (a_fast, _)) = _on_random_state((ref, f32, fast), rng,
                                                                        action_dim)
        same += np.array_equal(a_ref, a_fast)
        same32 += np.array_equal(a_ref, a_32)
        # the decisions that hinge on scores near the threshold: a sample other than the
        # nominal and the safe action's fallback was chosen
        moved += info.intervened and not info.fallback
    assert same >= 198 and same32 >= 198
    assert moved >= 20  # the test states are not trivial


def _on_random_state(filters, rng, action_dim):
    """Reset every filter on one random bench state and filter one random nominal action:
    [(action, info)] per filter."""
    obs = {"image": np.zeros((64, 64, 3), np.uint8),
           "proprio": rng.uniform(-1, 1, 7).astype(np.float32)}
    nominal = rng.uniform(-1, 1, action_dim).astype(np.float32)
    out = []
    for filt in filters:
        filt.reset(obs)
        out.append(filt(obs, nominal))
    return nominal, out


class _OffsetCritic(torch.nn.Module):
    """Q of `base` plus a fixed per-action offset: a stand-in for a reduced-precision critic."""

    def __init__(self, base, offset_of):
        super().__init__()
        self.base, self.offset_of = base, offset_of
        self.constraint_dim = 0

    def q(self, features, actions, constraint=None):
        return self.base.q(features, actions, constraint) + self.offset_of(actions)


def test_screened_filter_rescores_only_what_can_change_the_choice():
    """A fast critic that errs by up to 0.01 (band 0.02) never changes the executed action, and
    only samples nearer the nominal than the answer are re-scored; an error larger than the band
    can change it (the band is what makes the screen exact)."""
    torch.manual_seed(0)
    wm, critic, actor = bench_networks(1, feature_dim=48, hidden=(32, 32))
    sampler = GridSampler(1, 401)
    common = dict(eps=0.0, alpha=0.9, sampler=sampler)
    ref = SampledCBFFilter(wm, critic, actor, **common)
    wiggle = _OffsetCritic(critic, lambda a: 0.01 * torch.sin(37.0 * a[:, 0]))
    screened = ScreenedCBFFilter(wm, critic, wiggle, actor, band=0.02, confirm_chunk=4,
                                 **common)
    rng = np.random.default_rng(0)
    moved = 0
    for _ in range(40):
        nominal, ((a_ref, i_ref), (a_fast, i_fast)) = _on_random_state((ref, screened), rng, 1)
        assert np.array_equal(a_ref, a_fast)
        assert i_fast.fallback == i_ref.fallback
        assert math.isclose(i_fast.value, i_ref.value, abs_tol=1e-5)
        assert screened.last_refined <= 403
        moved += i_ref.intervened and not i_ref.fallback
        if not i_ref.fallback:
            # re-scored: only samples no farther from the nominal than the executed one (plus
            # the rest of the last chunk of 4, plus the executed one)
            grid = sampler(torch.as_tensor(nominal), torch.zeros(1))[:, 0].numpy()
            nearer = int((np.abs(grid - nominal[0]) <= abs(a_ref[0] - nominal[0])).sum())
            assert screened.last_refined <= nearer + 4
    assert moved >= 5
    # A fast critic that is 0.5 too optimistic everywhere (band 0): the samples it calls
    # surely feasible fail the float32 confirmation of the executed one, and the step falls
    # back to float32 scores of every sample, so the choice is still the float32 one; one 0.5
    # too pessimistic skips feasible samples, and the choice can differ.
    lying = ScreenedCBFFilter(wm, critic, _OffsetCritic(critic, lambda a: 0.5 + 0 * a[:, 0]),
                              actor, band=0.0, **common)
    gloomy = ScreenedCBFFilter(wm, critic, _OffsetCritic(critic, lambda a: -0.5 + 0 * a[:, 0]),
                               actor, band=0.0, **common)
    differ = full = 0
    for _ in range(40):
        _, ((a_ref, _), (a_lie, _), (a_gloom, _)) = _on_random_state((ref, lying, gloomy), rng,
                                                                       1)
        assert np.array_equal(a_ref, a_lie)
        full += lying.last_refined > 401
        differ += not np.array_equal(a_ref, a_gloom)
    assert full >= 1 and differ >= 1
    with pytest.raises(ValueError, match="band"):
        ScreenedCBFFilter(wm, critic, wiggle, actor, band=-1.0, **common)
    with pytest.raises(ValueError, match="confirm_chunk"):
        ScreenedCBFFilter(wm, critic, wiggle, actor, confirm_chunk=0, **common)


@pytest.mark.parametrize("compile_", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_bf16_fast_path_at_the_benchmarked_size(compile_):
    """The benchmarked configuration: paper-sized critic (3 × 512, 544-d features), 7-D
    actions, 7,600 Table-10 samples; the screened bf16 filter (eager, and compiled: the
    ≤ 12 ms row of `bench-filter --compile`) executes the float32 filter's action on ≥ 99 of
    100 random states."""
    sampler = InterpolationSampler.table10(400)
    wm, critic, actor = bench_networks(7)
    ref = fast_cbf_filter(wm, critic, actor, eps=0.05, alpha=0.9, sampler=sampler,
                          precision="float32")
    fast = fast_cbf_filter(wm, critic, actor, eps=0.05, alpha=0.9, sampler=sampler,
                           compile=compile_)
    rng = np.random.default_rng(1)
    same = moved = 0
    refined = []
    for _ in range(100):
        _, ((a_ref, info), (a_fast, _)) = _on_random_state((ref, fast), rng, 7)
        same += np.array_equal(a_ref, a_fast)
        moved += info.intervened and not info.fallback
        refined.append(fast.last_refined)
    assert same >= 99
    assert moved >= 10
    assert np.median(refined) < 7600 / 10  # the float32 re-check touches few samples


def test_bf16_split_critic_is_close_and_compile_needs_a_low_precision():
    torch.manual_seed(0)
    critic = Critic(40, 2, 0, (64, 64, 64)).eval()
    with pytest.raises(ValueError, match="compile"):
        SplitCritic(critic, 2, compile=True)
    eager = SplitCritic(critic, 2, dtype=torch.bfloat16)
    f = torch.randn(1, 40).expand(300, -1)
    a = torch.rand(300, 2) * 2 - 1
    with torch.inference_mode():
        ref = critic.q(f, a)
        low = eager.q(f, a)
    assert 0 < (low - ref).abs().max() < 0.05  # bf16: close, not equal


@pytest.mark.slow
def test_compiled_bf16_split_critic_matches_eager_compiled():
    """torch.compile of the bf16 part (needs a C++ compiler; ~20 s of compilation)."""
    torch.manual_seed(0)
    critic = Critic(40, 2, 0, (64, 64, 64)).eval()
    eager = SplitCritic(critic, 2, dtype=torch.bfloat16)
    compiled = SplitCritic(critic, 2, dtype=torch.bfloat16, compile=True)
    f = torch.randn(1, 40).expand(300, -1)
    a = torch.rand(300, 2) * 2 - 1
    with torch.inference_mode():
        ref = critic.q(f, a)
        torch.testing.assert_close(compiled.q(f, a), eager.q(f, a), atol=0.02, rtol=0)
        assert (compiled.q(f, a) - ref).abs().max() < 0.05


# ---------------------------------------------------------------- bench
def test_bench_filter_tiny():
    res = bench_filter([10, 30], 7, "cpu", "both", 2, warmup=1, feature_dim=48, hidden=(32, 32))
    assert res["precisions"] == ["float32", "bfloat16"] and res["threads"] >= 1
    kinds = {(r["kind"], r["critic"]) for r in res["rows"]}
    assert kinds == {("model_free", "plain"), ("model_free", "split"),
                     ("model_based", "plain")}
    assert len(res["rows"]) == 3 * 2 * 2
    for r in res["rows"]:
        assert 0 < r["median_ms"] <= r["p95_ms"]


# ---------------------------------------------------------------- commands
def test_cli_eval_filter(value_dir, tmp_path):
    out = tmp_path / "eval"
    res = CliRunner().invoke(eval_filter_command, [
        "--value", str(value_dir), "--policy", "mppi", "--filters", "none,lr,cbf",
        "--alphas", "0.8", "--eps", "0.1", "--episodes", "2", "--seed", "0", "--max-steps",
        "8", "--out", str(out)])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["filters"]) == {"none", "lr", "cbf_a0.8"}
    assert metrics["value_run"] == str(value_dir) and metrics["policy"] == "mppi"
    assert metrics["config"]["eps"] == 0.1 and metrics["config"]["max_steps"] == 8
    assert (out / "trajectories.png").stat().st_size > 1000
    assert (out / "episode.gif").read_bytes()[:3] == b"GIF"
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    assert summary["files"]["gif"].endswith("episode.gif")


@pytest.mark.parametrize("args, message", [
    (["--filters", "none,mpc"], "unknown filter 'mpc'"),
    (["--alphas", "-0.1"], "[0, 1]"),
    (["--alphas", "1.5"], "[0, 1]"),
    (["--alphas", "x"], "comma-separated numbers"),
    (["--env", "dubins-anysafe"], "trained on 'dubins-gap'"),
    (["--env", "nope"], "unknown benchmark"),
])
def test_cli_eval_filter_bad_inputs(value_dir, tmp_path, args, message):
    res = CliRunner().invoke(eval_filter_command, ["--value", str(value_dir), "--episodes",
                                                   "1", "--out", str(tmp_path / "o"), *args])
    assert res.exit_code != 0
    assert message in res.output
    assert not (tmp_path / "o").exists()


def test_cli_eval_filter_missing_value_run(tmp_path):
    res = CliRunner().invoke(eval_filter_command, ["--value", str(tmp_path / "none"),
                                                   "--out", str(tmp_path / "o")])
    assert res.exit_code != 0 and "does not exist" in res.output


def test_cli_bench_filter(tmp_path):
    out = tmp_path / "bench.json"
    res = CliRunner().invoke(bench_filter_command, [
        "--samples", "10,30", "--repeats", "2", "--warmup", "0", "--precision", "float32",
        "--feature-dim", "48", "--hidden", "32,32", "--out", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["precision"] == "float32" and data["device"] == "cpu"
    assert data["torch"] == torch.__version__ and data["threads"] >= 1
    assert len(data["rows"]) == 3 * 2
    for r in data["rows"]:
        assert r["median_ms"] <= r["p95_ms"] and math.isfinite(r["median_ms"])
    bad = CliRunner().invoke(bench_filter_command, ["--samples", "0", "--out", str(out)])
    assert bad.exit_code != 0 and "positive integers" in bad.output


def test_cli_eval_filter_oracle_rows_and_table(value_dir, tmp_path):
    out = tmp_path / "eval"
    res = CliRunner().invoke(eval_filter_command, [
        "--value", str(value_dir), "--policy", "mppi", "--filters", "none,lr,cbf",
        "--alphas", "0.8", "--eps", "0.1", "--episodes", "2", "--seed", "0", "--max-steps",
        "8", "--oracle", "--oracle-grid", "21", "--no-gif", "--out", str(out)])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["filters"]) == {"none", "lr", "cbf_a0.8", "oracle_lr_eps0.1",
                                       "oracle_cbf_a0.8_eps0.1", "oracle_lr_eps0.05",
                                       "oracle_cbf_a0.8_eps0.05"}
    assert metrics["oracle"] == {"eps": [0.1, 0.05], "grid": 21, "gamma": 0.9999,
                                 "eps_units": "metres"}
    lr = metrics["filters"]["lr"]
    assert lr["oracle_row"] == "oracle_lr_eps0.1"
    sg = metrics["filters"]["oracle_lr_eps0.1"]["safe_goal_rate"]
    assert lr["oracle_ratio"] == (lr["safe_goal_rate"] / sg if sg else None)
    table = (out / "table.md").read_text().splitlines()
    assert len(table) == 2 + 7 and table[2].startswith("| none | — |")
    assert table[5].startswith("| oracle_lr_eps0.1 | 0.1 |")
    for bad, message in ((["--oracle-eps", "0.1"], "needs --oracle"),
                         (["--oracle", "--filters", "none"], "besides none"),
                         (["--oracle", "--oracle-eps", "x"], "comma-separated numbers")):
        res = CliRunner().invoke(eval_filter_command, ["--value", str(value_dir), "--out",
                                                       str(tmp_path / "bad"), *bad])
        assert res.exit_code != 0 and message in res.output, res.output
        assert not (tmp_path / "bad").exists()


# ---------------------------------------------------------------- ε from data
def test_eps_from_clearances_by_hand():
    from latentshield.filters.epsilon import eps_from_clearances

    c = [0.4, 0.1, 0.3, 0.2]  # sorted 0.1 0.2 0.3 0.4: the 0.25 quantile is 0.175 (linear)
    assert eps_from_clearances(c) == pytest.approx(0.175)
    assert eps_from_clearances(c, quantile=0.5, scale=0.5) == pytest.approx(0.125)
    assert eps_from_clearances([-0.3, -0.1], floor=0.0) == 0.0  # never an inverted buffer
    assert eps_from_clearances([-0.3, -0.1], quantile=1.0, floor=None) == pytest.approx(-0.1)
    for bad, kw in (([], {}), ([0.1, math.nan], {}), ([0.1], {"quantile": 1.5}),
                    ([0.1], {"scale": 0}), ([0.1], {"floor": math.inf})):
        with pytest.raises(ValueError):
            eps_from_clearances(bad, **kw)


class _ActionCritic:
    """Q(f, a) = a: a demonstration's clearance is then its smallest action taken."""

    constraint_dim = 0

    def q(self, features, actions, constraint=None):
        return actions[:, 0].clone()


def test_clearances_use_the_action_taken_at_each_frame(value_run, tmp_path):
    import dataclasses

    from latentshield.filters.epsilon import clearances, data_eps

    demos = tmp_path / "demos"
    collect("dubins-gap", "mppi", episodes=6, out=demos, max_steps=40, seed=0,
            env_overrides={"image_size": 16})  # 4 safe, 2 unsafe, all at the goal
    run = dataclasses.replace(value_run, critic=_ActionCritic())
    with EpisodeStore.open(demos) as store:
        keep = []
        for i in range(len(store)):
            ep = store.episode(i, ["action", "failure"])
            if not ep["failure"].any() and store.metadata(i)["termination"] == "goal_reached":
                # o_t comes with a_{t-1}: the actions taken are rows 1..T of the episode
                keep.append((i, float(ep["action"][1:, 0].min())))
    assert 0 < len(keep) < 6
    got = clearances(run, demos)
    assert got["episodes"].tolist() == [i for i, _ in keep]
    assert got["clearance"] == pytest.approx([c for _, c in keep], abs=1e-6)
    assert got["n_episodes"] == 6 and got["n_unsafe"] + got["n_no_goal"] + len(keep) == 6
    found = data_eps(run, demos, quantile=0.0, floor=-1.0)
    assert found["eps"] == pytest.approx(min(c for _, c in keep), abs=1e-6)
    assert found["clipped"] is False and found["n_used"] == len(keep)
