"""Hindsight constraints of a conditioned value: windows at given positions, the relabelled
constraints lie later on their start's own episode, nothing changes at hindsight 0, resume."""

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from latentshield.cli import main
from latentshield.data import EpisodeStore, WindowSampler
from latentshield.reach.config import ValueConfig
from latentshield.reach.constraints import ConstraintSampler
from latentshield.reach.train import train_value
from latentshield.worldmodels.registry import load_world_model
from latentshield.worldmodels.train import DataSplit

CONTEXT = 2


@pytest.fixture(scope="module")
def world(tmp_path_factory, tiny_worlds, anysafe40_store, anysafe40_wm, anysafe40_projector):
    root = tmp_path_factory.mktemp("hindsight")
    tiny_worlds.copy(anysafe40_wm, root / "wm")
    tiny_worlds.copy(anysafe40_projector, root / "proj")
    store = EpisodeStore.open(anysafe40_store)
    return {"root": root, "store": store, "wm": load_world_model(root / "wm", "cpu"),
            "train": DataSplit.of(len(store), 0.25).train}


def test_windows_at_reads_what_sample_drew(world):
    store = world["store"]
    s = WindowSampler(store, 9, CONTEXT, seed=3, keys=("image", "state"))
    drawn = s.sample()
    again = s.windows_at(drawn["episode"], drawn["offset"])
    for k in ("image", "state", "episode", "offset"):
        np.testing.assert_array_equal(again[k], drawn[k])
    # by hand: the first window's rows of the store
    e, o = int(drawn["episode"][0]), int(drawn["offset"][0])
    first = store.starts[e] + o
    np.testing.assert_array_equal(again["state"][0], store.read("state", first, first + CONTEXT))
    last = int(store.lengths[e]) - CONTEXT  # the last start that fits
    assert s.windows_at([e], [last])["state"].shape == (1, CONTEXT, store.shape("state")[0])
    with pytest.raises(ValueError, match="does not fit"):
        s.windows_at([e], [last + 1])
    with pytest.raises(ValueError, match="same length"):
        s.windows_at([e, e], [0])
    only = WindowSampler(store, 2, CONTEXT, seed=0, episodes=[0, 1])
    with pytest.raises(ValueError, match="not among"):
        only.windows_at([5], [0])


def _sampler(world, **kw):
    return ConstraintSampler(world["wm"], world["store"], world["train"], num=32,
                             context=CONTEXT, seed=1, **kw)


def test_hindsight_constraints_lie_later_on_the_start_episode(world):
    store, steps = world["store"], 5
    starts = WindowSampler(store, 32, CONTEXT, seed=11, episodes=world["train"]).sample()
    sampler = _sampler(world, hindsight=1.0, hindsight_steps=steps)
    w = sampler._relabel(sampler._windows(), starts)
    images = store.read("image")
    relabelled = 0
    for i in range(32):
        e, o = int(starts["episode"][i]), int(starts["offset"][i])
        base = store.starts[e]
        last = int(store.lengths[e]) - CONTEXT
        if last == o:  # no later frame: the random constraint stays
            continue
        later = [k for k in range(o + 1, min(o + steps, last) + 1)
                 if np.array_equal(w["image"][i], images[base + k: base + k + CONTEXT])]
        assert later, f"row {i}: the constraint is not 1..{steps} steps later in episode {e}"
        relabelled += 1
    assert relabelled >= 16
    # at hindsight 0 the draws are the random ones, the RNG state as it always was
    plain, zero = _sampler(world), _sampler(world, hindsight=0.0)
    torch.testing.assert_close(zero.sample(starts), plain.sample())
    assert set(zero.get_state()) == set(plain.get_state()) and "windows" not in zero.get_state()
    with pytest.raises(ValueError, match="start windows"):
        _sampler(world, hindsight=0.5).sample()
    with pytest.raises(ValueError, match="fraction"):
        _sampler(world, hindsight=1.5)


def test_hindsight_state_resumes_the_same_draws(world):
    starts = WindowSampler(world["store"], 32, CONTEXT, seed=4, episodes=world["train"]).sample()
    a = _sampler(world, hindsight=0.5)
    a.sample(starts)
    state = a.get_state()
    b = _sampler(world, hindsight=0.5)
    b.set_state(state)
    torch.testing.assert_close(a.sample(starts), b.sample(starts))


def test_config_records_hindsight_only_where_set():
    assert "hindsight" not in ValueConfig.quick().to_dict()
    cfg = ValueConfig.quick(hindsight=0.5)
    assert cfg.to_dict()["hindsight"] == 0.5
    assert ValueConfig.from_dict(cfg.to_dict()) == cfg
    assert ValueConfig.from_dict(ValueConfig.quick().to_dict()).hindsight == 0.0


def test_a_conditioned_run_with_hindsight_trains_and_resumes_exactly(world, tmp_path):
    root = world["root"]
    cfg = ValueConfig.tiny(updates=24, updates_per_iter=8, checkpoint_every=8, hindsight=0.5,
                           hindsight_steps=4)
    train_value(root / "wm", root / "proj", tmp_path / "full", cfg, conditioned=True)
    train_value(root / "wm", root / "proj", tmp_path / "part", cfg, conditioned=True,
                stop_after=8)
    train_value(root / "wm", root / "proj", tmp_path / "part", cfg, conditioned=True,
                resume=True)
    a = load_file(str(tmp_path / "full" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "model.safetensors"))
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # a run without hindsight trains on other constraints, so other weights
    train_value(root / "wm", root / "proj", tmp_path / "none", cfg.replace(hindsight=0.0),
                conditioned=True)
    c = load_file(str(tmp_path / "none" / "model.safetensors"))
    assert any(not torch.equal(a[k], c[k]) for k in a)
    with pytest.raises(ValueError, match="not conditioned"):
        train_value(root / "wm", root / "proj", tmp_path / "x", cfg, fixed_constraint=(0, 0))


def test_cli_hindsight_needs_a_conditioned_value(world, tmp_path):
    root = world["root"]
    r = CliRunner().invoke(main, ["train-value", "--wm", str(root / "wm"), "--margin",
                                  str(root / "proj"), "--constraint", "0,0", "--hindsight",
                                  "0.5", "--preset", "tiny", "--out", str(tmp_path / "v")])
    assert r.exit_code == 2 and "--conditioned" in r.output
