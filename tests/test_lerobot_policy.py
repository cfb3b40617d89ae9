"""LeRobot-style policies as the nominal (`policies.lerobot`) and the filter as a LeRobot
processor step (`filters.lerobot_step`), with the fake policy of `lerobot_fake` (no lerobot
import): observation conversion, both normalisation styles by hand, chunk mode, the queue reset,
refused out-of-range actions, the step on a transition dict, and a closed loop through
``eval-filter --policy lerobot:lerobot_fake:make_fake`` on a tiny value run."""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from latentshield.commands.filters import eval_filter_command
from latentshield.data import EpisodeStore
from latentshield.filters import NoFilter, SafetyFilter
from latentshield.filters.base import Decision
from latentshield.filters.evaluate import evaluate_filters, nominal_policy, standard_filters
from latentshield.filters.lerobot_step import SafetyFilterStep, to_library_observation
from latentshield.margins import SmoothConfig
from latentshield.policies.lerobot import (
    LeRobotNominal,
    LeRobotStats,
    lerobot_nominal,
    load_lerobot_policy,
    observation_to_batch,
)
from latentshield.provenance import upstream
from latentshield.reach.config import ValueConfig
from latentshield.reach.run import load_value_run, networks, save_value_run
from latentshield.worldmodels.registry import load_world_model

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from lerobot_fake import FakeLeRobotPolicy  # noqa: E402

GAP = ("dubins-gap", 16, 20)  # conftest.GAP_16x20, the shared tiny world


def _obs(size: int = 16, bright_col: int = 12, proprio=(0.25, -0.5)) -> dict[str, np.ndarray]:
    image = np.zeros((size, size, 3), dtype=np.uint8)
    image[..., 0] = np.arange(size, dtype=np.uint8)[None, :] * 4  # a red ramp along x
    image[3, bright_col] = 255
    return {"image": image, "proprio": np.asarray(proprio, dtype=np.float32)}


# ---------------------------------------------------------------- conversion
def test_observation_becomes_a_channels_first_float_batch():
    obs = _obs()
    batch = observation_to_batch(obs, image_keys=("observation.images.top",))
    img = batch["observation.images.top"]
    assert img.shape == (1, 3, 16, 16) and img.dtype == torch.float32
    assert float(img.min()) >= 0.0 and float(img.max()) == 1.0
    # channel 0 is the red ramp: pixel (y, x) of channel c is image[y, x, c] / 255
    assert torch.allclose(img[0, 0, 5], torch.arange(16) * 4 / 255.0)
    assert float(img[0, 1, 3, 12]) == 1.0 and float(img[0, 1, 5, 12]) == 0.0
    state = batch["observation.state"]
    assert state.shape == (1, 2) and state.dtype == torch.float32
    assert state.tolist() == [[0.25, -0.5]]
    small = observation_to_batch(obs, image_keys=("a", "b"), image_size=(8, 8))
    assert small["a"].shape == (1, 3, 8, 8) and small["a"] is small["b"]
    with pytest.raises(ValueError, match="uint8"):
        observation_to_batch({"image": obs["image"] / 255.0, "proprio": obs["proprio"]},
                             image_keys=("a",))


def test_the_image_key_rule():
    assert LeRobotNominal(FakeLeRobotPolicy()).image_keys == ("observation.images.top",)
    side = FakeLeRobotPolicy(cameras=("observation.images.side",))
    assert LeRobotNominal(side).image_keys == ("observation.images.side",)
    undeclared = FakeLeRobotPolicy(declare=False)
    assert LeRobotNominal(undeclared).image_keys == ("observation.images.top",)
    two = FakeLeRobotPolicy(cameras=("observation.images.a", "observation.images.b"))
    with pytest.raises(ValueError, match="2 cameras"):
        LeRobotNominal(two)
    nominal = LeRobotNominal(two, image_key=["observation.images.a", "observation.images.b"])
    nominal.reset(0)
    assert nominal(_obs()).shape == (1,)  # both cameras got the frame (the fake checks)
    with pytest.raises(TypeError, match="lacks"):
        LeRobotNominal(object())


def test_images_are_resized_to_the_declared_shape():
    policy = FakeLeRobotPolicy(image_shape=(3, 8, 8))
    nominal = LeRobotNominal(policy)
    assert nominal.image_size == (8, 8)
    nominal.reset(0)
    nominal(_obs())
    assert policy.batches[-1]["observation.images.top"].shape == (1, 3, 8, 8)


# ---------------------------------------------------------------- normalisation
def test_mean_std_and_min_max_by_hand():
    stats = LeRobotStats({"observation.state": {"mean": [1.0, 2.0], "std": [2.0, 4.0]},
                          "action": {"min": [-2.0], "max": [2.0]}})
    x = torch.tensor([3.0, 10.0])
    assert torch.allclose(stats.normalize("observation.state", x), torch.tensor([1.0, 2.0]))
    assert torch.allclose(stats.unnormalize("observation.state", torch.tensor([1.0, 2.0])), x)
    # 2 (1 − (−2)) / 4 − 1 = 0.5, and back (0.5 + 1) / 2 · 4 − 2 = 1
    assert torch.allclose(stats.normalize("action", torch.tensor([1.0])), torch.tensor([0.5]))
    assert torch.allclose(stats.unnormalize("action", torch.tensor([0.5])), torch.tensor([1.0]))
    assert stats.normalize("other", x) is x  # no stats: unchanged
    both = {"action": {"mean": [0.0], "std": [1.0], "min": [-4.0], "max": [4.0]}}
    with pytest.raises(ValueError, match="both mean/std and min/max"):
        LeRobotStats(both)
    picked = LeRobotStats(both, {"ACTION": "MIN_MAX"})  # by feature type, as LeRobot maps them
    assert torch.allclose(picked.unnormalize("action", torch.tensor([0.5])), torch.tensor([2.0]))
    assert "action" not in LeRobotStats(both, {"action": "IDENTITY"})
    with pytest.raises(ValueError, match="need 'mean' and 'std'"):
        LeRobotStats({"action": {"mean": [0.0]}})
    with pytest.raises(ValueError, match="unknown normalisation mode"):
        LeRobotStats(both, {"action": "QUANTILES"})


def test_the_nominal_normalises_the_state_and_unnormalises_the_action():
    policy = FakeLeRobotPolicy(mode="constant", constant=0.25)
    policy.config.normalization_mapping = {"STATE": "MEAN_STD", "ACTION": "MIN_MAX"}
    stats = {"observation.state": {"mean": [1.0, 2.0], "std": [2.0, 4.0], "min": [0, 0],
                                   "max": [9, 9]},
             "action": {"mean": [5.0], "std": [5.0], "min": [-2.0], "max": [2.0]}}
    nominal = LeRobotNominal(policy, stats=stats)
    nominal.reset(0)
    action = nominal({"image": _obs()["image"], "proprio": np.array([3.0, 10.0], np.float32)})
    assert torch.allclose(policy.batches[-1]["observation.state"], torch.tensor([[1.0, 2.0]]))
    # min/max chosen by the config: (0.25 + 1) / 2 · 4 − 2 = 0.5
    assert action.dtype == np.float32 and action.shape == (1,)
    assert action.tolist() == pytest.approx([0.5])


def test_actions_outside_the_box_are_refused():
    far = LeRobotNominal(FakeLeRobotPolicy(mode="constant", constant=0.5),
                         stats={"action": {"mean": [0.0], "std": [4.0]}})  # 0.5 · 4 = 2
    far.reset(0)
    with pytest.raises(ValueError, match=r"outside \[-1, 1\].*after unnormalising"):
        far(_obs())
    raw = LeRobotNominal(FakeLeRobotPolicy(mode="constant", constant=1.5))
    raw.reset(0)
    with pytest.raises(ValueError, match="no stats"):
        raw(_obs())
    mapped = LeRobotNominal(FakeLeRobotPolicy(mode="constant", constant=1.5),
                            stats={"action": {"min": [-3.0], "max": [3.0]}})
    mapped.reset(0)  # (1.5 + 1) / 2 · 6 − 3 = 4.5 − 3 = 1.5: still out
    with pytest.raises(ValueError, match="outside"):
        mapped(_obs())
    inside = LeRobotNominal(FakeLeRobotPolicy(mode="constant", constant=1.5),
                            stats={"action": {"mean": [0.0], "std": [0.5]}})
    inside.reset(0)
    assert inside(_obs()).tolist() == pytest.approx([0.75])


# ---------------------------------------------------------------- queue and chunks
def test_select_action_uses_the_queue_and_reset_clears_it():
    policy = FakeLeRobotPolicy(n_action_steps=2, ramp=0.1)
    nominal = LeRobotNominal(policy)
    nominal.reset(0)
    # bright column 12 of 16: 0.8 · (2 · 12 / 15 − 1) = 0.48, then + 0.1 from the queue
    first, second = nominal(_obs()), nominal(_obs(bright_col=0))
    assert first.tolist() == pytest.approx([0.48]) and second.tolist() == pytest.approx([0.58])
    assert policy.chunk_calls == 1
    third = nominal(_obs(bright_col=0))  # queue empty: a new chunk from this frame
    assert third.tolist() == pytest.approx([-0.8]) and policy.chunk_calls == 2
    nominal(_obs())
    assert len(policy._action_queue) == 0
    nominal(_obs())
    assert len(policy._action_queue) == 1
    nominal.reset(1)
    assert len(policy._action_queue) == 0
    assert nominal(_obs(bright_col=15)).tolist() == pytest.approx([0.8])  # fresh chunk
    assert policy.chunk_calls == 4


def test_chunk_mode_returns_the_chunk_and_filters_take_it():
    policy = FakeLeRobotPolicy(chunk_size=4, ramp=0.1)
    nominal = LeRobotNominal(policy, chunked=True)
    nominal.reset(0)
    chunk = nominal(_obs())
    assert chunk.shape == (4, 1) and chunk.dtype == np.float32
    assert chunk[:, 0].tolist() == pytest.approx([0.48, 0.58, 0.68, 0.78])
    nominal(_obs())
    assert policy.chunk_calls == 2  # re-planned every step, no queue
    action, info = NoFilter(1)(_obs(), chunk)
    assert action.tolist() == pytest.approx([0.48]) and info.chunk_length == 4


# ---------------------------------------------------------------- loading
def test_loading_a_factory(tmp_path):
    assert isinstance(load_lerobot_policy("lerobot_fake:make_fake"), FakeLeRobotPolicy)
    made = load_lerobot_policy("lerobot_fake:FakeLeRobotPolicy", mode="constant")
    assert made.mode == "constant"
    nominal = lerobot_nominal("lerobot:lerobot_fake:make_fake")
    assert isinstance(nominal, LeRobotNominal) and nominal.name == "lerobot:lerobot_fake:make_fake"
    ready = lerobot_nominal("lerobot_fake:make_fake_chunked")
    assert ready.chunked and "action" in ready.stats
    file = tmp_path / "my_policy.py"
    file.write_text(f"import sys\nsys.path.insert(0, {str(HERE)!r})\n"
                    "from lerobot_fake import FakeLeRobotPolicy\n"
                    "def make():\n    return FakeLeRobotPolicy(mode='constant', constant=0.3)\n")
    from_file = lerobot_nominal(f"lerobot:{file}:make")
    from_file.reset(0)
    assert from_file(_obs()).tolist() == pytest.approx([0.3])
    with pytest.raises(ValueError, match="MODULE:FACTORY"):
        load_lerobot_policy("lerobot_fake")
    with pytest.raises(ValueError, match="cannot import"):
        load_lerobot_policy("no_such_module_xyz:make")
    with pytest.raises(ValueError, match="has no"):
        load_lerobot_policy("lerobot_fake:nope")
    with pytest.raises(TypeError, match="not a LeRobot-style policy"):
        load_lerobot_policy("lerobot_fake:Feature", type="x", shape=(1,))
    assert isinstance(nominal_policy("lerobot:lerobot_fake:make_fake", None, None),
                      LeRobotNominal)


# ---------------------------------------------------------------- the processor step
class Clamp(SafetyFilter):
    """A hand-made filter: actions beyond ±0.5 are clamped; records what it was reset with."""

    kind = "clamp"

    def __init__(self) -> None:
        self.reset_obs: list[dict] = []
        self.seen: list[dict] = []

    @property
    def action_dim(self) -> int:
        return 1

    @property
    def image_size(self) -> int:
        return 16

    def _reset(self, obs: dict[str, np.ndarray]) -> None:
        self.reset_obs.append(obs)

    def _decide(self, obs: Mapping[str, Any], nominal: torch.Tensor) -> Decision:
        self.seen.append(dict(obs))
        return Decision(action=nominal.clamp(-0.5, 0.5), fallback=bool(nominal.abs() > 0.5))


def _transition(action: Any, size: int = 16) -> dict[str, Any]:
    batch = observation_to_batch(_obs(size), image_keys=("observation.images.top",))
    return {"observation": batch, "action": action, "complementary_data": {"task": ["go"]}}


def test_the_step_filters_a_transition():
    filt = Clamp()
    step = SafetyFilterStep(filt, action_stats={"mean": [0.0], "std": [2.0]})
    # normalised 0.1 → 0.2 in the env's units: inside, written back exactly as it came
    a = torch.tensor([[0.1]], dtype=torch.float64)
    out = step(_transition(a))
    assert out["action"] is a
    info = out["complementary_data"]["safety_filter"]
    assert info["intervened"] is False and info["nominal"] == pytest.approx([0.2])
    assert out["complementary_data"]["task"] == ["go"]
    # the filter was reset with the first observation, converted: uint8 (S, S, 3)
    (first,) = filt.reset_obs
    assert first["image"].dtype == np.uint8 and first["image"].shape == (16, 16, 3)
    assert np.array_equal(first["image"], _obs()["image"])
    assert first["proprio"].tolist() == [0.25, -0.5]
    # normalised 0.4 → 0.8: clamped to 0.5, re-normalised to 0.25 in the policy's space
    b = torch.tensor([[0.4]], dtype=torch.float64)
    out = step(_transition(b))
    assert out["action"].dtype == torch.float64 and out["action"].shape == (1, 1)
    assert out["action"].flatten().tolist() == pytest.approx([0.25])
    info = out["complementary_data"]["safety_filter"]
    assert info["intervened"] and info["action"] == pytest.approx([0.5]) and info["fallback"]
    assert step.last_info.filter == "clamp"
    assert len(filt.reset_obs) == 1
    step.reset()  # LeRobot's reset(): the next call resets the filter with its observation
    step(_transition(np.array([0.0], dtype=np.float32)))
    assert len(filt.reset_obs) == 2
    step.reset(_transition(None)["observation"])
    assert len(filt.reset_obs) == 3


def test_the_step_without_stats_and_its_refusals():
    filt = Clamp()
    step = SafetyFilterStep(filt)
    out = step(_transition(np.array([0.9], dtype=np.float32)))  # env units
    assert isinstance(out["action"], np.ndarray) and out["action"].tolist() == [0.5]
    # a larger image is resized to the filter's 16²
    step(_transition(torch.tensor([0.0]), size=32))
    assert filt.seen[-1]["image"].shape == (16, 16, 3)
    with pytest.raises(ValueError, match="batch of 2"):
        step(_transition(torch.zeros(2, 1)))
    bad = _transition(torch.zeros(1))
    bad["observation"]["observation.images.top"] = bad["observation"][
        "observation.images.top"] * 2 - 1  # normalised to [-1, 1]
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        step(bad)
    with pytest.raises(ValueError, match="'observation' and 'action'"):
        step({"observation": _transition(None)["observation"]})
    two = _transition(torch.zeros(1))
    two["observation"]["observation.images.side"] = two["observation"]["observation.images.top"]
    with pytest.raises(ValueError, match="2 camera images"):
        step(two)
    picked = SafetyFilterStep(filt, observation_key_map={"image": "observation.images.side",
                                                         "proprio": "observation.state"})
    picked(two)
    normalised = {"observation.state": {"min": [-1.0, -1.0], "max": [1.0, 3.0]}}
    obs = to_library_observation(
        {"observation.images.top": torch.zeros(1, 3, 16, 16),
         "observation.state": torch.tensor([[0.0, 0.0]])},
        {"image": None, "proprio": "observation.state"}, stats=LeRobotStats(normalised))
    assert obs["proprio"].tolist() == pytest.approx([0.0, 1.0])


# ---------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def value_dir(tmp_path_factory, tiny_worlds, gap16_store, gap16_wm):
    """A tiny dubins-gap value run on the session's shared 16² world (untrained networks)."""
    root = tmp_path_factory.mktemp("lerobot")
    margin = tiny_worlds.margin(GAP, SmoothConfig.tiny(steps=10))
    wm = load_world_model(gap16_wm)
    with EpisodeStore.open(gap16_store) as store:
        spec = store.spec
    config = ValueConfig.tiny()
    torch.manual_seed(0)
    nets = networks(wm.feature_dim, 1, 0, config.hidden)
    record = {"config": config.to_dict(), "feature_dim": wm.feature_dim, "action_dim": 1,
              "constraint_dim": 0, "conditioned": False, "world_model": upstream(gap16_wm),
              "margin": {**upstream(margin), "kind": "gp"}, "margin_delta": 0.0,
              "fixed_constraint": None, "spec": spec}
    return save_value_run(root / "value", nets, record)


def test_eval_filter_runs_a_lerobot_policy_closed_loop(value_dir, tmp_path):
    out = tmp_path / "eval"
    res = CliRunner().invoke(eval_filter_command, [
        "--env", "dubins-gap", "--value", str(value_dir), "--policy",
        "lerobot:lerobot_fake:make_fake", "--filters", "none,lr", "--episodes", "2",
        "--seed", "0", "--max-steps", "6", "--no-gif", "--out", str(out)])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["policy"] == "lerobot:lerobot_fake:make_fake"
    assert set(metrics["filters"]) == {"none", "lr"}
    for row in metrics["filters"].values():
        assert row["episodes"] == 2 and 1 <= row["mean_steps"] <= 6
    assert metrics["filters"]["none"]["intervention_rate"] == 0.0


def test_evaluate_filters_with_a_chunked_nominal(value_dir):
    from lerobot_fake import make_fake_chunked

    nominal = make_fake_chunked()
    run = load_value_run(value_dir)
    rows = standard_filters(run, ["none", "lr"], eps=0.1)
    result = evaluate_filters("dubins-gap", run, nominal, rows, 2, seed=0, max_steps=5)
    assert result.policy.startswith("lerobot:")
    ep = result.trajectories["none"][0]
    assert ep["nominal"].shape == (ep["steps"], 1)
    assert np.all(np.abs(ep["nominal"]) <= 0.55 + 1e-6)  # ±1.1 normalised → ±0.55
    assert nominal.policy.chunk_calls == sum(
        e["steps"] for r in result.trajectories.values() for e in r)


@pytest.mark.parametrize("policy, message", [
    ("lerobot:no_such_module_xyz:make", "cannot import the policy module"),
    ("lerobot:lerobot_fake", "MODULE:FACTORY"),
    ("lerobot:lerobot_fake:make_out_of_range", "outside [-1, 1]"),
])
def test_eval_filter_refuses_a_bad_lerobot_policy(value_dir, tmp_path, policy, message):
    res = CliRunner().invoke(eval_filter_command, [
        "--value", str(value_dir), "--policy", policy, "--filters", "none", "--episodes", "1",
        "--max-steps", "3", "--no-gif", "--out", str(tmp_path / "o")])
    assert res.exit_code != 0 and message in res.output, res.output
    assert not (tmp_path / "o").exists()
