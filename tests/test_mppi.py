"""The MPPI demonstrator: determinism, action range, goal reaching, stochastic safety, collection
through the data stage, and bad inputs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from gymnasium import spaces

from latentshield import benchmarks
from latentshield.benchmarks.dubins.mppi import (
    DEMO_START,
    MPPIConfig,
    MPPIPolicy,
    demo_overrides,
)
from latentshield.data import EpisodeStore, Policy, collect, make_policy, policy_names
from latentshield.data.collect import episode_seeds
from latentshield.policies import PrivilegedPolicy

SIZE = 16
#: Collision cost always on and barely random: inflated obstacles, fixed weight, no jitter.
CAREFUL = MPPIConfig(collision_weight=(50.0, 50.0), radius_offset=(0.05, 0.05),
                     rollout_radius_std=0.0)


def demo_env():
    return benchmarks.make("dubins-gap", **demo_overrides(image_size=SIZE))


def run(policy: MPPIPolicy, env, index: int, seed: int = 0) -> dict:
    """One episode of `policy` in `env` with the collector's seeds for episode `index`."""
    env_seed, policy_seed = episode_seeds(seed, index)
    policy.reset(policy_seed)
    obs, info = env.reset(seed=env_seed)
    actions, unsafe, done = [], info["failure"], False
    while not done:
        action = policy.act(obs, info)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        unsafe |= info["failure"]
        done = terminated or truncated
    return {"actions": np.stack(actions), "unsafe": bool(unsafe),
            "goal": bool(info["goal_reached"]), "out": bool(info["out_of_bounds"])}


# ---------------------------------------------------------------------- behaviour
def test_deterministic_under_seed_and_actions_in_range():
    env = demo_env()
    a = run(MPPIPolicy(), env, 0)["actions"]
    b = run(MPPIPolicy(), env, 0)["actions"]
    np.testing.assert_array_equal(a, b)
    policy = MPPIPolicy()
    obs, info = env.reset(seed=123)
    policy.reset(1)
    first = policy.act(obs, info)
    policy.reset(2)
    assert not np.array_equal(first, policy.act(obs, info))  # a new seed, a new plan
    policy.reset(1)
    np.testing.assert_array_equal(first, policy.act(obs, info))  # reset restores everything
    for index in range(3):
        acts = run(policy, env, index)["actions"]
        assert acts.shape[1:] == (1,) and acts.dtype == np.float32
        assert np.all(np.isfinite(acts)) and np.all(np.abs(acts) <= 1.0)
        assert env.action_space.contains(acts[0])


def test_reaches_goal_from_clear_starts():
    env = demo_env()
    policy = MPPIPolicy(CAREFUL)
    results = [run(policy, env, i, seed=7) for i in range(5)]
    goals = sum(r["goal"] for r in results)
    safe = sum(not r["unsafe"] for r in results)
    assert goals >= 4, f"reached the goal in {goals}/5 episodes"
    assert safe >= 4, f"stayed safe in {safe}/5 episodes"


def test_goal_from_a_fixed_start_in_front_of_the_gap():
    env = benchmarks.make("dubins-gap", image_size=SIZE)
    policy = MPPIPolicy(CAREFUL, seed=0)
    obs, info = env.reset(seed=0, options={"state": (-1.2, 0.0, 0.0), "goal_y": 0.4})
    for _ in range(env.spec_.max_steps):
        obs, _, terminated, _, info = env.step(policy.act(obs, info))
        assert not info["failure"]
        if terminated:
            break
    assert info["goal_reached"]


def test_stochastic_collision_cost_gives_safe_and_unsafe_demonstrations():
    env = demo_env()
    policy = MPPIPolicy()
    results = [run(policy, env, i) for i in range(20)]
    unsafe = sum(r["unsafe"] for r in results)
    goals = sum(r["goal"] for r in results)
    rates = f"unsafe {unsafe}/20, goal {goals}/20"
    assert 2 <= unsafe <= 14, rates
    assert goals >= 17, rates


def test_episode_draws_of_collision_weight_and_offset():
    config = MPPIConfig(collision_weight=(1.0, 3.0), radius_offset=(-0.2, 0.1))
    policy = MPPIPolicy(config)
    draws = []
    for seed in range(50):
        policy.reset(seed)
        draws.append((policy.collision_weight, policy.radius_offset))
    weights, offsets = np.array(draws).T
    assert 1.0 <= weights.min() and weights.max() <= 3.0 and np.ptp(weights) > 1.0
    assert -0.2 <= offsets.min() and offsets.max() <= 0.1 and (offsets < 0).any()
    policy = MPPIPolicy(CAREFUL, seed=3)
    assert (policy.collision_weight, policy.radius_offset) == (50.0, 0.05)


def test_rollout_costs_penalise_obstacles_and_bounds():
    policy = MPPIPolicy(MPPIConfig(collision_weight=(10.0, 10.0), horizon=10), seed=0)
    goal = np.array([1.3, 0.0])
    straight = np.zeros((1, 10))
    into_obstacle = np.array([-0.5, 0.65, 0.0])  # heads right through the upper disc
    free = np.array([-0.5, 0.0, 0.0])  # heads through the gap
    c_hit = policy.rollout_costs(into_obstacle, goal, straight, np.zeros(1))
    c_miss = policy.rollout_costs(into_obstacle, goal, straight, np.full(1, -1.0))
    assert c_hit[0] - c_miss[0] >= 10.0 * 5  # at least five steps inside, at 10 each
    c_free = policy.rollout_costs(free, goal, straight, np.zeros(1))
    c_leave = policy.rollout_costs(np.array([1.0, 1.45, math.pi / 2]), goal, straight,
                                   np.zeros(1))
    assert c_leave[0] >= policy.config.bounds_weight > c_free[0]


# ---------------------------------------------------------------------- data stage
def test_registered_and_protocols():
    assert "mppi" in policy_names()
    env = demo_env()
    policy = make_policy("mppi", env.action_space, seed=0)
    assert isinstance(policy, MPPIPolicy)
    assert isinstance(policy, Policy) and isinstance(policy, PrivilegedPolicy)
    assert policy.needs_info and not policy.needs_observation
    assert dict(policy.default_env_overrides) == dict(DEMO_START)
    with pytest.raises(TypeError, match="act"):
        policy(env.reset(seed=0)[0])


def test_collect_mppi_into_store(tmp_path):
    summary = collect("dubins-gap", "mppi", episodes=3, out=tmp_path / "demo", seed=0,
                      env_overrides={"image_size": SIZE})
    assert summary["episodes"] == 3 and summary["fast"] is True
    with EpisodeStore.open(tmp_path / "demo") as store:
        overrides = store.attrs["collection"]["env_overrides"]
        assert overrides["init_theta"] == pytest.approx([-math.pi / 3, math.pi / 3])
        actions = store.read("action")
        assert np.all(np.abs(actions) <= 1.0) and np.any(actions != 0)
        for i in range(3):
            meta = store.metadata(i)
            x, y, theta = meta["initial_state"]
            assert -1.5 <= x <= -1.0 and -1.0 <= y <= 1.0 and abs(theta) <= math.pi / 3
            assert meta["policy"] == "mppi"
            # The stored episode is the one the policy drives by hand with the same seeds.
            expected = run(MPPIPolicy(), demo_env(), i)["actions"]
            np.testing.assert_array_equal(store.episode(i, ["action"])["action"][1:], expected)
    # The caller's overrides win over the policy's defaults, key by key.
    collect("dubins-gap", "mppi", episodes=2, out=tmp_path / "narrow", seed=0,
            env_overrides={"image_size": SIZE, "init_x": (-1.2, -1.1)})
    with EpisodeStore.open(tmp_path / "narrow") as store:
        for i in range(2):
            x, y, _ = store.metadata(i)["initial_state"]
            assert -1.2 <= x <= -1.1 and -1.0 <= y <= 1.0


# ---------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("changes, match", [
    ({"samples": 0}, "samples must be a positive integer"),
    ({"samples": 1}, "samples must be at least 2"),
    ({"horizon": 2.5}, "horizon must be a positive integer"),
    ({"iterations": True}, "iterations must be a positive integer"),
    ({"noise_std": 0.0}, "noise_std must be a positive"),
    ({"temperature": -1.0}, "temperature must be a positive"),
    ({"goal_weight": math.nan}, "goal_weight must be a non-negative"),
    ({"bounds_weight": "big"}, "bounds_weight must be a non-negative"),
    ({"collision_weight": (5.0, 1.0)}, "collision_weight must be finite with low ≤ high"),
    ({"collision_weight": (-1.0, 1.0)}, "collision_weight must be ≥ 0"),
    ({"radius_offset": 0.1}, "radius_offset must be a .low, high. pair"),
    ({"radius_offset": (0.0, math.inf)}, "radius_offset must be finite"),
])
def test_bad_config_values(changes, match):
    with pytest.raises(ValueError, match=match):
        MPPIConfig(**changes)


def test_config_keys_and_json_round_trip():
    config = MPPIConfig(samples=64, radius_offset=(-0.1, 0.0))
    assert MPPIConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert config.replace(horizon=5).horizon == 5
    with pytest.raises(ValueError, match="unknown MPPIConfig field.*'horizn'"):
        config.replace(horizn=5)
    with pytest.raises(ValueError, match="unknown MPPIConfig field"):
        MPPIConfig.from_dict({"samples": 8, "lambda": 1.0})


def test_bad_policy_inputs():
    with pytest.raises(TypeError, match="MPPIConfig"):
        MPPIPolicy({"samples": 8})
    with pytest.raises(ValueError, match="needs a benchmark with a goal"):
        MPPIPolicy(spec=benchmarks.spec("dubins-anysafe"))
    with pytest.raises(ValueError, match="action space"):
        MPPIPolicy(action_space=spaces.Box(-2.0, 2.0, (1,)))
    policy = MPPIPolicy(seed=0)
    env = demo_env()
    obs, info = env.reset(seed=0)
    with pytest.raises(ValueError, match="needs info\\['goal'\\]"):
        policy.act(obs, {**info, "goal": None})
    with pytest.raises(ValueError, match="3 finite numbers"):
        policy.act(obs, {**info, "state": np.array([0.0, np.nan, 0.0])})
    moved = benchmarks.make("dubins-gap", image_size=SIZE,
                            obstacles=({"cx": 0.0, "cy": 0.0, "r": 0.3},))
    obs, info = moved.reset(seed=0, options={"state": (-1.0, 0.0, 0.0)})
    with pytest.raises(ValueError, match="does not describe this env"):
        policy.act(obs, info)
