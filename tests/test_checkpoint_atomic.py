"""Atomic checkpoints and readable-or-refused weights (issue 18, points 4 and 7).

The kill tests run training in a subprocess whose driver (written below) wraps the file writes
of `safetensors.torch.save_file` and `os.replace` so the process dies with ``os._exit(9)`` at a
chosen moment of a checkpoint write; resuming must then reach the uninterrupted weights bit for
bit. The library has no test hooks: the driver patches the functions before importing it.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file
from torch import nn

from latentshield.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_module,
    save_checkpoint,
    save_module,
)
from latentshield.cli import main
from latentshield.data import collect
from latentshield.worldmodels.registry import latest_checkpoint, load_world_model
from latentshield.worldmodels.rssm import RSSMConfig

DRIVER = textwrap.dedent('''
    """Run one training job; die (exit 9) at the chosen moment of a checkpoint write."""
    import json
    import os
    import sys
    from pathlib import Path

    import safetensors.torch as st
    import torch

    event, nth, job = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3])
    torch.set_num_threads(job["threads"])
    seen = {"write": 0, "rename": 0}
    real_save, real_replace = st.save_file, os.replace

    def in_checkpoints(path):
        return "checkpoints" in Path(path).parts

    def save_file(tensors, filename, metadata=None):
        real_save(tensors, filename, metadata)
        if in_checkpoints(filename):
            seen["write"] += 1
            if event == "write" and seen["write"] == nth:  # half the file reached the disk
                size = os.path.getsize(filename)
                os.truncate(filename, size // 2)
                os._exit(9)

    def replace(src, dst):
        moving = in_checkpoints(dst) and Path(dst).name.startswith("step_")
        if moving:
            seen["rename"] += 1
            if event == "before-rename" and seen["rename"] == nth:
                os._exit(9)
        real_replace(src, dst)
        if moving and event == "after-rename" and seen["rename"] == nth:
            os._exit(9)

    st.save_file = save_file
    os.replace = replace

    if job["kind"] == "value":
        from latentshield.reach.config import ValueConfig
        from latentshield.reach.train import train_value

        train_value(job["wm"], job["margin"], job["out"], ValueConfig.from_dict(job["config"]))
    else:
        from latentshield.cli import main

        main(job["args"], standalone_mode=False)
    sys.exit(0)  # reached only when the kill did not happen
''')


def _killed(tmp_path, event, nth, job):
    """Run `job` in a subprocess killed at the `nth` checkpoint `event`; assert it was."""
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    job = {**job, "threads": torch.get_num_threads()}
    proc = subprocess.run([sys.executable, str(driver), event, str(nth), json.dumps(job)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 9, f"the job was not killed at {event} {nth}: {proc.stderr}"


def _same_weights(a, b):
    ta, tb = load_file(str(a)), load_file(str(b))
    assert ta.keys() == tb.keys()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), k


# ---------------------------------------------------------------- unreadable weights
def test_truncated_or_empty_weights_give_a_checkpoint_error_naming_the_file(tmp_path):
    net = nn.Linear(4, 3)
    path = tmp_path / "model.safetensors"
    save_module(net, path)
    data = path.read_bytes()
    for broken in (data[: len(data) // 2], b"", data[:5]):
        path.write_bytes(broken)
        with pytest.raises(CheckpointError, match=r"model\.safetensors.*(corrupted|truncated)"
                           ) as info:
            load_module(net, path)
        assert str(path) in str(info.value)


def test_a_truncated_checkpoint_gives_a_checkpoint_error(tmp_path):
    net = nn.Linear(4, 3)
    opt = torch.optim.Adam(net.parameters())
    net(torch.ones(2, 4)).sum().backward()
    opt.step()
    folder = save_checkpoint(tmp_path / "step_00000001", model=net, optimizer=opt, step=1)
    for name in ("optimizer.safetensors", "model.safetensors"):
        (folder / name).write_bytes(b"")
        with pytest.raises(CheckpointError, match=str(folder / name)):
            load_checkpoint(folder, model=net, optimizer=opt)


def test_a_world_model_run_with_truncated_weights_is_refused_with_the_file_named(tmp_path):
    collect("dubins-anysafe", "random", episodes=6, out=tmp_path / "store", max_steps=10,
            env_overrides={"image_size": 16})
    run = tmp_path / "wm"
    r = CliRunner().invoke(main, ["train-wm", "--data", str(tmp_path / "store"), "--out",
                                  str(run), "--preset", "tiny", "--no-eval"])
    assert r.exit_code == 0, r.output
    weights = run / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(CheckpointError, match=str(weights)):
        load_world_model(run)


# ---------------------------------------------------------------- the checkpoint folder
def test_extra_files_are_inside_the_checkpoint_before_its_rename(tmp_path, monkeypatch):
    net = nn.Linear(2, 2)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    present = []
    real_replace = os.replace

    def replace(src, dst):
        present.append(sorted(p.name for p in Path(src).iterdir()))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    folder = save_checkpoint(tmp_path / "step_00000003", model=net, optimizer=opt, step=3,
                             files={"replay.safetensors": {"x": torch.arange(5)}})
    assert present == [["model.safetensors", "optimizer.safetensors", "replay.safetensors",
                        "state.json"]]
    assert torch.equal(load_file(str(folder / "replay.safetensors"))["x"], torch.arange(5))
    with pytest.raises(ValueError, match="plain"):
        save_checkpoint(tmp_path / "x", model=net, optimizer=opt, step=1,
                        files={"../escape.safetensors": {}})


def test_latest_checkpoint_ignores_tmp_leftovers(tmp_path):
    net = nn.Linear(2, 2)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    ckpts = tmp_path / "checkpoints"
    for step in (2, 10):
        save_checkpoint(ckpts / f"step_{step:08d}", model=net, optimizer=opt, step=step)
    # a complete-looking folder a kill left before its rename, and other debris
    save_checkpoint(ckpts / "step_00000012", model=net, optimizer=opt, step=12)
    os.rename(ckpts / "step_00000012", ckpts / "step_00000012.tmp")
    (ckpts / "step_00000014").mkdir()  # no state.json: not a checkpoint
    assert latest_checkpoint(tmp_path) == ckpts / "step_00000010"


# ---------------------------------------------------------------- kill during a checkpoint
def _wm_args(store, out, *more):
    return ["train-wm", "--data", str(store), "--out", str(out), "--preset", "tiny",
            "--no-eval", *more]


@pytest.fixture(scope="module")
def wm_world(tmp_path_factory):
    """A store and the uninterrupted tiny run on it."""
    root = tmp_path_factory.mktemp("atomic-wm")
    collect("dubins-anysafe", "random", episodes=12, out=root / "store", max_steps=20, seed=0,
            env_overrides={"image_size": 16})
    straight = CliRunner().invoke(main, _wm_args(root / "store", root / "straight"))
    assert straight.exit_code == 0, straight.output
    return root


@pytest.mark.parametrize("event,nth", [("before-rename", 2),
                                       pytest.param("write", 3, marks=pytest.mark.slow)])
def test_train_wm_killed_during_a_checkpoint_resumes_to_the_uninterrupted_weights(
        wm_world, tmp_path, event, nth):
    """tiny: 6 steps, checkpoints after steps 3 and 6 (two tensor files each); killed while
    writing the second, the run resumes from the first."""
    run = tmp_path / "killed"
    _killed(tmp_path, event, nth, {"kind": "wm", "args": _wm_args(wm_world / "store", run)})
    assert not (run / "model.safetensors").exists()
    resumed = CliRunner().invoke(main, _wm_args(wm_world / "store", run, "--resume"))
    assert resumed.exit_code == 0, resumed.output
    _same_weights(wm_world / "straight" / "model.safetensors", run / "model.safetensors")
    assert not list((run / "checkpoints").glob("*.tmp"))


@pytest.fixture(scope="module")
def value_world(tmp_path_factory):
    from latentshield.margins import ClassifierConfig
    from latentshield.margins.train import train_margin
    from latentshield.worldmodels.train import train_world_model

    root = tmp_path_factory.mktemp("atomic-value")
    collect("dubins-anysafe", "random", episodes=24, out=root / "store", max_steps=20, seed=0,
            env_overrides={"image_size": 16})
    train_world_model(root / "store", root / "wm",
                      RSSMConfig.tiny(proprio_dim=2, action_dim=1, holdout_fraction=0.25))
    train_margin(root / "wm", root / "cls", ClassifierConfig.tiny(), figure=False)
    from latentshield.reach.train import train_value

    train_value(root / "wm", root / "cls", root / "straight", _value_config())
    return root


def _value_config():
    """16 updates, checkpoints after updates 8 and 16."""
    from latentshield.reach.config import ValueConfig

    return ValueConfig.tiny(updates=16, updates_per_iter=8, checkpoint_every=8)


@pytest.mark.parametrize("event,nth", [("write", 6), ("before-rename", 2),
                                       pytest.param("after-rename", 2,
                                                    marks=pytest.mark.slow)])
def test_train_value_killed_during_a_checkpoint_resumes_to_the_uninterrupted_weights(
        value_world, tmp_path, event, nth):
    """16 updates, checkpoints after updates 8 and 16; each writes the networks, the
    optimizers and the replay buffer (writes 4–6 belong to the second)."""
    from latentshield.reach.train import train_value

    cfg = _value_config()
    wm, margin = value_world / "wm", value_world / "cls"
    run = tmp_path / "killed"
    _killed(tmp_path, event, nth, {"kind": "value", "wm": str(wm), "margin": str(margin),
                                   "out": str(run), "config": cfg.to_dict()})
    assert not (run / "model.safetensors").exists()
    train_value(wm, margin, run, cfg, resume=True)
    _same_weights(value_world / "straight" / "model.safetensors", run / "model.safetensors")
    assert not list((run / "checkpoints").glob("*.tmp"))
