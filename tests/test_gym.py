"""gymnasium: every benchmark registered (`benchmarks.gym_id`), `check_env` on every benchmark and
on `SafetyFilterWrapper`, ``info["cost"]``, the wrapper's chunk action space (issue 17 point 1)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from latentshield import benchmarks
from latentshield.filters import LeastRestrictiveFilter, NoFilter, SafetyFilterWrapper
from latentshield.filters.observation import FilterInputError

IDS = {"dubins-gap": "latentshield/DubinsGap-v0",
       "dubins-gap-workspace": "latentshield/DubinsGapWorkspace-v0",
       "dubins-anysafe": "latentshield/DubinsAnysafe-v0"}
# gym-pusht's benchmarks (the extra latentshield[pusht]; tests/test_pusht.py makes and checks them)
PUSHT_IDS = {"pusht-keepout": "latentshield/PushTKeepout-v0",
             "pusht-anysafe": "latentshield/PushTAnysafe-v0"}


def _check(env: gym.Env) -> list[str]:
    """`check_env` (raises on a failed check) → the warnings it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught]


def test_every_benchmark_has_a_gymnasium_id():
    assert {n: benchmarks.gym_id(n) for n in benchmarks.names()} == {**IDS, **PUSHT_IDS}
    for name, gid in IDS.items():
        env = gym.make(gid, image_size=16)
        assert env.spec.id == gid
        assert env.unwrapped.spec_ == benchmarks.spec(name, image_size=16)
        obs, _ = env.reset(seed=0)
        assert obs["image"].shape == (16, 16, 3)
        env.close()


def test_the_module_prefixed_id_imports_the_registry_itself():
    env = gym.make("latentshield.benchmarks:latentshield/DubinsAnysafe-v0", image_size=16)
    assert env.spec.id == "latentshield/DubinsAnysafe-v0"


def test_a_registered_benchmark_gets_an_id_too():
    name = "dubins-gap-gymtest"
    benchmarks.register(name, lambda: benchmarks.spec("dubins-gap").replace(name=name),
                        lambda spec, render_mode=None: benchmarks.make("dubins-gap"))
    assert benchmarks.gym_id(name) == "latentshield/DubinsGapGymtest-v0"
    assert gym.make("latentshield/DubinsGapGymtest-v0").spec.id.endswith("Gymtest-v0")


@pytest.mark.parametrize("gid", sorted(IDS.values()))
def test_check_env_passes_on_every_benchmark(gid):
    messages = _check(gym.make(gid, image_size=16).unwrapped)
    assert not [m for m in messages if "not equivalent" in m or "determin" in m.lower()]


def test_cost_is_the_failure_flag():
    env = benchmarks.make("dubins-gap", image_size=16)
    _, info = env.reset(seed=0, options={"state": (-0.6, 0.65, 0.0)})  # headed into an obstacle
    costs, failures = [info["cost"]], [info["failure"]]
    for _ in range(8):
        _, _, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        costs.append(info["cost"])
        failures.append(info["failure"])
        if terminated or truncated:
            break
    assert all(isinstance(c, float) for c in costs)
    assert costs == [float(f) for f in failures]
    assert 0.0 in costs and 1.0 in costs  # the car drives from safety into the disc


class _Heading:
    """A deterministic toy world model: features = proprio (cos θ, sin θ)."""

    feature_dim, action_dim, image_size, proprio_dim = 2, 1, 16, 2
    device = torch.device("cpu")

    def initial(self, batch_size):
        return {"f": torch.zeros(batch_size, 2)}

    def observe(self, obs, prev_actions, is_first, state=None):
        return {"f": obs["proprio"].float()}

    def step(self, state, prev_action, obs, is_first=None):
        return {"f": obs["proprio"].float()}

    def imagine(self, state, action):
        return state

    def features(self, state):
        return state["f"]

    def decode(self, state):
        raise NotImplementedError


class _Critic:
    """Unsafe while the car heads right (cos θ > 0)."""

    def q(self, features, actions, constraint=None):
        return -features[:, 0] - 0.0 * actions[:, 0]


class _Actor:
    action_dim = 1

    def action(self, features, constraint=None):
        return torch.full((features.shape[0], 1), 0.5)


def _lr_filter():
    return LeastRestrictiveFilter(_Heading(), _Critic(), _Actor(), eps=0.0)


@pytest.mark.parametrize("make_filter", [lambda: NoFilter(1), _lr_filter])
def test_check_env_passes_on_the_wrapper(make_filter):
    env = SafetyFilterWrapper(benchmarks.make("dubins-gap", image_size=16), make_filter())
    messages = _check(env)
    assert not [m for m in messages if "not equivalent" in m]
    env.reset(seed=1)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert "latency_ms" not in info["filter"] and env.last_latency_ms > 0


def test_a_chunk_wrapper_declares_a_chunk_action_space():
    inner = benchmarks.make("dubins-gap", image_size=16)
    env = SafetyFilterWrapper(inner, NoFilter(1), chunk=4)
    assert env.action_space.shape == (4, 1)
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    env.reset(seed=0, options={"state": (-1.0, 0.0, 0.0)})
    chunk = np.array([[0.25], [-1.0], [1.0], [0.0]], np.float32)
    _, _, _, _, info = env.step(chunk)
    assert info["filter"]["action"] == [0.25] and info["filter"]["chunk_length"] == 4
    with pytest.raises(FilterInputError, match=r"\(4, 1\)"):
        env.step(np.array([0.25], np.float32))
    _check(SafetyFilterWrapper(benchmarks.make("dubins-gap", image_size=16), NoFilter(1),
                               chunk=4))


def test_a_plain_wrapper_refuses_chunks_and_says_how():
    env = SafetyFilterWrapper(benchmarks.make("dubins-gap", image_size=16), NoFilter(1))
    env.reset(seed=0)
    with pytest.raises(FilterInputError, match="chunk=3"):
        env.step(np.zeros((3, 1), np.float32))
    with pytest.raises(ValueError, match="chunk"):
        SafetyFilterWrapper(benchmarks.make("dubins-gap", image_size=16), NoFilter(1), chunk=0)
