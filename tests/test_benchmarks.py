"""Benchmark registry, specs, dynamics and the gymnasium env."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from latentshield import benchmarks
from latentshield.benchmarks.dubins import DubinsSpec, dynamics


# ---------------------------------------------------------------- registry and specs
def test_registry_names_and_unknown_name_lists_valid_ones():
    assert {"dubins-gap", "dubins-anysafe"} <= set(benchmarks.names())
    with pytest.raises(KeyError, match="dubins-anysafe.*dubins-gap|dubins-gap"):
        benchmarks.make("dubins-nope")
    with pytest.raises(KeyError, match="valid names"):
        benchmarks.spec("nope")


def test_paper_variants_match_the_seeds():
    gap = benchmarks.spec("dubins-gap")
    assert (gap.integrator, gap.dt, gap.max_turn_rate, gap.speed) == ("rk4", 0.1, 2.0, 1.0)
    assert gap.bounds == (-1.5, 1.5)
    assert [(c.cx, c.cy, c.r) for c in gap.failure_circles] == [(0.25, 0.65, 0.5),
                                                                (0.25, -0.65, 0.5)]
    assert gap.goal_x == 1.3 and gap.goal_y_range == (-0.6, 0.6) and gap.show_obstacles
    any_ = benchmarks.spec("dubins-anysafe")
    assert (any_.integrator, any_.dt, any_.max_turn_rate, any_.speed) == ("euler", 0.05, 1.25, 1.0)
    assert any_.constraint == (0.0, 0.0) and any_.constraint_radius == 0.5
    assert not any_.show_obstacles and any_.obstacles == () and not any_.has_goal


@pytest.mark.parametrize("name", ["dubins-gap", "dubins-anysafe"])
def test_spec_is_frozen_versioned_and_json_round_trips(name):
    s = benchmarks.spec(name)
    assert s.version >= 1
    with pytest.raises(AttributeError):
        s.dt = 1.0  # type: ignore[misc]
    text = json.dumps(s.to_dict())
    back = DubinsSpec.from_dict(json.loads(text))
    assert back == s and hash(back) == hash(s)


def test_spec_overrides_and_typos():
    s = benchmarks.spec("dubins-gap", dt=0.05, image_size=128)
    assert s.dt == 0.05 and s.image_size == 128
    with pytest.raises(TypeError, match="unknown DubinsSpec field.*'dtt'"):
        benchmarks.spec("dubins-gap", dtt=0.05)
    with pytest.raises(ValueError, match="dt must be a positive"):
        benchmarks.spec("dubins-gap", dt=-1)
    with pytest.raises(ValueError, match="integrator"):
        benchmarks.spec("dubins-gap", integrator="rk45")
    with pytest.raises(ValueError, match="not a Dubins spec"):
        DubinsSpec.from_dict({"format": "something-else"})


def test_constraint_override_moves_the_failure_set():
    env = benchmarks.make("dubins-anysafe", constraint=(1.0, -1.0))
    _, info = env.reset(seed=0, options={"state": [1.0, -1.0, 0.0]})
    assert info["failure"] and info["margin"] == pytest.approx(-0.5)
    _, info = env.reset(seed=0, options={"state": [0.0, 0.0, 0.0]})
    assert not info["failure"]
    assert info["margin"] == pytest.approx(math.sqrt(2) - 0.5)


# ---------------------------------------------------------------- dynamics
def test_euler_step_by_hand():
    spec = benchmarks.spec("dubins-anysafe")  # v = 1, dt = 0.05, 1.0 ↦ 1.25 rad/s
    s = np.array([0.1, -0.2, math.pi / 2])
    out = dynamics.step(spec, s, 0.5)
    # x' = 0.1 + 0.05 cos(π/2) = 0.1, y' = -0.2 + 0.05 sin(π/2) = -0.15, θ' = π/2 + 0.05·0.625
    np.testing.assert_allclose(out, [0.1, -0.15, math.pi / 2 + 0.03125], atol=1e-12)


def test_rk4_step_by_hand():
    spec = benchmarks.spec("dubins-gap")  # dt = 0.1, 1.0 ↦ 2 rad/s
    out = dynamics.step(spec, np.zeros(3), 0.5)  # ω = 1 rad/s from θ = 0
    # k1 = (1, 0, ω); k2 = k3 = (cos(ωh/2), sin(ωh/2), ω); k4 = (cos ωh, sin ωh, ω), h = 0.1:
    # x' = h/6 (1 + 4 cos 0.05 + cos 0.1) = 0.0998334166..., y' = h/6 (4 sin 0.05 + sin 0.1)
    np.testing.assert_allclose(out, [0.09983341666, 0.00499583472, 0.1], atol=1e-10)
    # RK4 matches the exact arc x = sin(ωt)/ω, y = (1 − cos ωt)/ω to O(h^5)
    np.testing.assert_allclose(out[:2], [math.sin(0.1), 1 - math.cos(0.1)], atol=1e-7)


def test_dynamics_agree_between_numpy_and_torch_and_wrap_theta():
    spec = benchmarks.spec("dubins-gap")
    rng = np.random.default_rng(0)
    s = rng.uniform(-3, 3, size=(64, 3))
    a = rng.uniform(-1, 1, size=64)
    out_np = dynamics.step(spec, s, a)
    out_t = dynamics.step(spec, torch.from_numpy(s), torch.from_numpy(a)).numpy()
    np.testing.assert_allclose(out_np, out_t, atol=1e-12)
    assert np.all(out_np[:, 2] >= -math.pi) and np.all(out_np[:, 2] < math.pi)


def test_margin_is_signed_distance_to_union_of_discs():
    spec = benchmarks.spec("dubins-gap")
    pts = np.array([[0.25, 0.65, 0], [0.25, -0.65, 0], [0.25, 0.0, 0], [1.25, 0.65, 0]])
    np.testing.assert_allclose(dynamics.margin(spec, pts), [-0.5, -0.5, 0.15, 0.5], atol=1e-12)


# ---------------------------------------------------------------- env
@pytest.mark.parametrize("name", ["dubins-gap", "dubins-anysafe"])
def test_env_contract(name):
    env = benchmarks.make(name)
    assert isinstance(env, gym.Env)
    obs, info = env.reset(seed=3)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["proprio"].dtype == np.float32
    theta = info["state"][2]
    np.testing.assert_allclose(obs["proprio"], [math.cos(theta), math.sin(theta)], atol=1e-6)
    assert env.observation_space.contains(obs)
    assert set(info) >= {"state", "failure", "margin", "goal_reached"}
    obs, reward, terminated, truncated, info = env.step(np.array([0.3], dtype=np.float32))
    assert env.observation_space.contains(obs)
    assert isinstance(info["failure"], bool) and info["failure"] == (info["margin"] < 0)
    assert isinstance(reward, float) and isinstance(terminated, bool)


def test_env_reset_is_deterministic_under_seed():
    a, b = benchmarks.make("dubins-gap"), benchmarks.make("dubins-gap")
    oa, ia = a.reset(seed=11)
    ob, ib = b.reset(seed=11)
    np.testing.assert_array_equal(ia["state"], ib["state"])
    np.testing.assert_array_equal(ia["goal"], ib["goal"])
    assert oa["image"].tobytes() == ob["image"].tobytes()


def test_image_size_override():
    env = benchmarks.make("dubins-anysafe", image_size=128)
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (128, 128, 3)


@pytest.mark.parametrize(
    "action, match",
    [
        ([1.5], "outside"),
        ([-1.0001], "outside"),
        ([float("nan")], "finite"),
        ([float("inf")], "finite"),
        ([0.1, 0.2], "shape"),
    ],
)
def test_bad_actions_raise_and_say_why(action, match):
    env = benchmarks.make("dubins-gap")
    env.reset(seed=0)
    before = env.state
    with pytest.raises(ValueError, match=match):
        env.step(np.array(action))
    np.testing.assert_array_equal(env.state, before)  # nothing happened


def test_leaving_the_bounds_ends_the_episode():
    env = benchmarks.make("dubins-anysafe")
    env.reset(seed=0, options={"state": [1.49, 1.0, 0.0]})
    _, _, terminated, truncated, info = env.step([0.0])
    assert terminated and not truncated and info["out_of_bounds"]


def test_truncation_after_max_steps_and_goal_termination():
    env = benchmarks.make("dubins-anysafe", max_steps=3)
    env.reset(seed=0, options={"state": [-1.0, -1.0, math.pi / 2]})
    flags = [env.step([1.0])[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]
    gap = benchmarks.make("dubins-gap")
    gap.reset(seed=0, options={"state": [1.2, 0.3, 0.0], "goal_y": 0.3})
    _, reward, terminated, _, info = gap.step([0.0])
    assert info["goal_reached"] and terminated and reward == 1.0


def test_bad_reset_options():
    env = benchmarks.make("dubins-gap")
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"stat": [0, 0, 0]})
    with pytest.raises(ValueError, match="3 finite numbers"):
        env.reset(options={"state": [0, 0]})


# ---------------------------------------------------------------- the Benchmark interface
@pytest.mark.parametrize("name", ["dubins-gap", "dubins-gap-workspace", "dubins-anysafe"])
def test_dubins_is_a_benchmark_and_its_spec_dict_round_trips(name):
    bench = benchmarks.get(name)
    assert isinstance(bench, benchmarks.Benchmark)
    assert bench is benchmarks.get(benchmarks.spec(name)) is benchmarks.get({"name": name})
    spec = benchmarks.spec(name, image_size=16)
    back = benchmarks.spec_from_dict(json.loads(json.dumps(spec.to_dict())))
    assert back == spec and benchmarks.as_spec(spec.to_dict()) == spec
    assert benchmarks.as_spec(spec) is spec
    # a renamed spec is still read by its format
    assert benchmarks.spec_from_dict(spec.replace(name="renamed").to_dict()).name == "renamed"


def test_history_by_hand():
    spec = benchmarks.spec("dubins-gap")  # speed 1 m/s, dt 0.1 s: 0.1 m a step
    bench = benchmarks.get(spec)
    hist = bench.history(spec, np.array([[0.2, -0.3, 0.0], [0.0, 0.0, math.pi / 2]]), 3)
    want = np.array([[[0.0, -0.3, 0.0], [0.1, -0.3, 0.0], [0.2, -0.3, 0.0]],
                     [[0.0, -0.2, math.pi / 2], [0.0, -0.1, math.pi / 2], [0.0, 0.0, math.pi / 2]]])
    np.testing.assert_allclose(hist, want, atol=1e-15)
    assert hist.dtype == np.float64
    with pytest.raises(ValueError, match="positive integer"):
        bench.history(spec, np.zeros((1, 3)), 0)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        bench.history(spec, np.zeros((1, 2)), 2)


def test_geometry_of_the_dubins_benchmark():
    gap, anysafe = benchmarks.spec("dubins-gap"), benchmarks.spec("dubins-anysafe")
    bench = benchmarks.get(gap)
    assert bench.failure_discs(gap) == ((0.25, 0.65, 0.5), (0.25, -0.65, 0.5))
    assert bench.failure_discs(anysafe) == ((0.0, 0.0, 0.5),)
    assert bench.constraint_centre(gap) is None and bench.constraint_centre(anysafe) == (0.0, 0.0)
    moved = bench.with_constraint(anysafe, (0.5, -0.5), 0.3)
    assert bench.constraint_centre(moved) == (0.5, -0.5) and bench.constraint_radius(moved) == 0.3
    assert bench.failure_discs(moved) == ((0.5, -0.5, 0.3),)
    xy = np.array([[0.1, 0.2], [0.3, 0.4]])
    np.testing.assert_array_equal(bench.states_at(gap, xy, 0.5), [[0.1, 0.2, 0.5], [0.3, 0.4, 0.5]])
    np.testing.assert_array_equal(bench.states_at(gap, xy, np.array([1.0, -1.0])),
                                  [[0.1, 0.2, 1.0], [0.3, 0.4, -1.0]])
    np.testing.assert_array_equal(bench.position(gap, bench.states_at(gap, xy)), xy)
    assert bench.workspace(gap) == (-1.5, 1.5)
    np.testing.assert_array_equal(bench.default_goal(gap), [1.3, 0.0])
    assert bench.default_goal(anysafe) is None
    states = np.array([[0.25, 0.65, 0.0], [1.0, 0.0, 0.0], [0.0, 0.1, 2.0]])
    np.testing.assert_array_equal(benchmarks.failed(bench, gap, states), [True, False, False])
    np.testing.assert_array_equal(benchmarks.failed(bench, anysafe, states), [False, False, True])
    np.testing.assert_allclose(bench.proprio(gap, states)[2], [math.cos(2.0), math.sin(2.0)],
                               atol=1e-7)


@pytest.fixture
def env_only(monkeypatch):
    """A benchmark registered with only spec_fn and env_cls (the Dubins env under another
    name), removed again after the test."""
    from latentshield.benchmarks import registry
    from latentshield.benchmarks.dubins.env import DubinsEnv

    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    benchmarks.register("toy-env", lambda: benchmarks.spec("dubins-gap").replace(
        name="toy-env", image_size=16, max_steps=6), DubinsEnv)
    return "toy-env"


def test_an_env_only_benchmark_names_what_it_lacks(env_only):
    bench = benchmarks.get(env_only)
    spec = benchmarks.spec(env_only)
    assert benchmarks.spec_from_dict(spec.to_dict()) == spec
    for op, args in (("render", (np.zeros((1, 3)),)), ("history", (np.zeros((1, 3)), 2)),
                     ("margin", (np.zeros((1, 3)),)), ("solve", ()), ("demonstrator", ())):
        with pytest.raises(NotImplementedError, match=f"toy-env.*'{op}'"):
            getattr(bench, op)(spec, *args)
    # what a world model's evaluation and the projector ask of any benchmark
    got = bench.probe_targets(spec, np.array([[1.0, 2.0, 3.0]]))
    assert list(got) == ["state_0", "state_1", "state_2"] and got["state_2"] == [3.0]
    assert bench.similarity_unit(spec) == 1.0 and bench.angle_dims == ()


def test_collect_on_an_env_only_benchmark_takes_the_normal_path(env_only, tmp_path):
    from latentshield.data import EpisodeStore, collect

    summary = collect(env_only, "random", episodes=2, out=tmp_path / "toy", seed=1)
    assert summary["fast"] is False and summary["episodes"] == 2
    with pytest.raises(ValueError, match="fast=True"):
        collect(env_only, "random", episodes=1, out=tmp_path / "no", fast=True)
    # the frames are the env's own, the same bytes the Dubins fast path renders
    fast = collect("dubins-gap", "random", episodes=2, out=tmp_path / "gap", seed=1,
                   env_overrides={"image_size": 16, "max_steps": 6})
    assert fast["fast"] is True
    with EpisodeStore.open(tmp_path / "toy") as a, EpisodeStore.open(tmp_path / "gap") as b:
        for i in range(2):
            ea, eb = a.episode(i, ["image", "state"]), b.episode(i, ["image", "state"])
            np.testing.assert_array_equal(ea["image"], eb["image"])
            np.testing.assert_array_equal(ea["state"], eb["state"])


# ---------------------------------------------------------------- the pipeline through it
def test_encode_states_checks_the_benchmarks_proprio_size():
    from types import SimpleNamespace

    from latentshield.margins.encode import encode_states

    spec = benchmarks.spec("dubins-gap", image_size=16)
    with pytest.raises(ValueError, match="proprio of size 2.*size 3"):
        encode_states(SimpleNamespace(proprio_dim=3), spec, np.zeros((2, 3)))


def test_relabelled_equals_the_dubins_labels():
    from latentshield.benchmarks.dubins.labels import state_labels
    from latentshield.margins.encode import FeatureSet
    from latentshield.margins.train import relabelled

    spec = benchmarks.spec("dubins-gap-workspace")
    states = np.random.default_rng(0).uniform(-2, 2, (200, 3))
    data = FeatureSet(torch.zeros(200, 2), np.zeros(200, bool), states,
                      np.zeros(200, np.int64), np.array([200]))
    got = relabelled(data, spec).failure
    assert got.dtype == bool and 0 < got.sum() < 200
    np.testing.assert_array_equal(got, state_labels(spec, states).failure)
