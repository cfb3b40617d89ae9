"""Run provenance (issue 18, point 2): every run that depends on another records its digest
and refuses a replaced upstream run, naming both runs; older runs load with a warning."""

import contextlib
import json
import shutil
import warnings

import pytest
from click.testing import CliRunner

from latentshield.cli import main
from latentshield.margins import ClassifierConfig, ProjectorConfig
from latentshield.margins.run import load_margin
from latentshield.margins.train import train_margin
from latentshield.reach.config import ValueConfig
from latentshield.reach.run import load_value_run
from latentshield.reach.train import train_value
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.train import train_world_model


@pytest.fixture(scope="module")
def world(tmp_path_factory, tiny_worlds, gap16_store, gap16_wm):
    """dubins-gap, 16² images: world models A (a copy of the session's, conftest, since tests
    replace it) and B (same sizes, other seed), a classifier margin and a projector on A, a
    short value run on A with the classifier."""
    root = tmp_path_factory.mktemp("integrity")
    cfg = RSSMConfig.tiny(proprio_dim=2, action_dim=1, holdout_fraction=0.25)
    tiny_worlds.copy(gap16_wm, root / "wmA")
    train_world_model(gap16_store, root / "wmB", cfg.replace(seed=1))
    train_margin(root / "wmA", root / "cls", ClassifierConfig.tiny(steps=10), figure=False)
    train_margin(root / "wmA", root / "proj", ProjectorConfig.tiny(steps=10), figure=False)
    train_value(root / "wmA", root / "cls", root / "value", ValueConfig.tiny(updates=8))
    return root


@contextlib.contextmanager
def replaced(folder, by):
    """`folder` holds a copy of the run `by` inside the block; restored byte for byte after."""
    backup = folder.with_name(folder.name + ".orig")
    folder.rename(backup)
    shutil.copytree(by, folder)
    try:
        yield
    finally:
        shutil.rmtree(folder)
        backup.rename(folder)


# ---------------------------------------------------------------- the digest
def test_run_digest_covers_config_and_weights_only(world, tmp_path):
    from latentshield.checkpoint import CheckpointError
    from latentshield.provenance import digest_files, run_digest

    d = run_digest(world / "wmA")
    assert len(d) == 64 and int(d, 16) >= 0
    assert [p.name for p in digest_files(world / "wmA")] == ["config.json", "model.safetensors"]
    copy = tmp_path / "copy"
    shutil.copytree(world / "wmA", copy)
    assert run_digest(copy) == d  # content, not location
    (copy / "metrics.json").write_text("{}")  # results are not covered
    (copy / "log.jsonl").write_text("")
    assert run_digest(copy) == d
    assert run_digest(world / "wmB") != d
    raw = bytearray((copy / "model.safetensors").read_bytes())
    raw[-1] ^= 1
    (copy / "model.safetensors").write_bytes(bytes(raw))
    assert run_digest(copy) != d
    shutil.copy(world / "wmA" / "model.safetensors", copy / "model.safetensors")
    assert run_digest(copy) == d
    cfg = json.loads((copy / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({**cfg, "note": 1}, indent=2))
    assert run_digest(copy) != d
    # a run without final weights: the last complete checkpoint's (step_N.tmp is debris)
    (copy / "model.safetensors").unlink()
    last = max((copy / "checkpoints").glob("step_*"), key=lambda p: int(p.name[5:]))
    (copy / "checkpoints" / "step_99999999.tmp").mkdir()
    assert digest_files(copy)[1] == last / "model.safetensors"
    with pytest.raises(CheckpointError, match="config.json missing"):
        run_digest(tmp_path / "nothing")


def test_runs_record_their_upstream_digests(world):
    from latentshield.provenance import run_digest

    margin = json.loads((world / "cls" / "config.json").read_text())
    assert margin["world_model"]["digest"] == run_digest(world / "wmA")
    value = json.loads((world / "value" / "config.json").read_text())
    assert value["world_model"]["digest"] == run_digest(world / "wmA")
    assert value["margin"]["digest"] == run_digest(world / "cls")
    assert value["nominal_run"] is None


def test_check_upstream_names_both_runs(world):
    from latentshield.checkpoint import CheckpointError
    from latentshield.provenance import (
        ProvenanceWarning,
        UpstreamMismatchError,
        check_upstream,
        run_digest,
    )

    assert issubclass(UpstreamMismatchError, CheckpointError)
    check_upstream(run_digest(world / "wmA"), world / "wmA", what="world-model",
                   downstream="run X")
    with pytest.raises(UpstreamMismatchError, match=r"run X was built from the world-model "
                                                    r"run .*wmB"):
        check_upstream(run_digest(world / "wmA"), world / "wmB", what="world-model",
                       downstream="run X")
    with pytest.warns(ProvenanceWarning, match="records no digest"):
        check_upstream(None, world / "wmB", what="world-model", downstream="run X")


# ---------------------------------------------------------------- refusals on load
def test_value_run_refuses_a_replaced_world_model(world):
    from latentshield.provenance import UpstreamMismatchError

    load_value_run(world / "value")
    with replaced(world / "wmA", world / "wmB"):
        with pytest.raises(UpstreamMismatchError) as err:
            load_value_run(world / "value")
        message = str(err.value)
        assert str(world / "value") in message and str(world / "wmA") in message
        assert "world-model" in message
    load_value_run(world / "value")  # restored: loads again


def test_eval_filter_refuses_a_replaced_world_model(world, tmp_path):
    """The issue's repro: a world model replaced by another of the same size."""
    args = ["eval-filter", "--value", str(world / "value"), "--filters", "lr", "--episodes",
            "1", "--max-steps", "3", "--policy", "random", "--no-gif"]
    with replaced(world / "wmA", world / "wmB"):
        res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "ef")])
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit), res.output
    assert "world-model run" in res.output and str(world / "value") in res.output
    assert not (tmp_path / "ef" / "metrics.json").exists()


def test_value_run_refuses_a_replaced_margin(world):
    from latentshield.provenance import UpstreamMismatchError

    with replaced(world / "cls", world / "proj"), \
            pytest.raises(UpstreamMismatchError, match=r"margin run .*cls"):
        load_value_run(world / "value")


def test_margin_refuses_a_replaced_world_model(world):
    from latentshield.provenance import UpstreamMismatchError

    load_margin(world / "cls")
    with pytest.raises(UpstreamMismatchError, match=r"margin run .*cls.*world-model run .*wmB"):
        load_margin(world / "cls", world_model_run=world / "wmB")
    with replaced(world / "wmA", world / "wmB"), \
            pytest.raises(UpstreamMismatchError, match=r"margin run .*cls"):
        load_margin(world / "cls")


def test_train_value_refuses_a_margin_of_another_world_model(world, tmp_path):
    from latentshield.provenance import UpstreamMismatchError

    with pytest.raises(UpstreamMismatchError, match=r"margin run .*cls"):
        train_value(world / "wmB", world / "cls", tmp_path / "v", ValueConfig.tiny(updates=8))
    assert not (tmp_path / "v" / "config.json").exists()


def test_resume_refuses_other_upstream_runs(world, tmp_path):
    from latentshield.provenance import UpstreamMismatchError

    train_margin(world / "wmA", tmp_path / "cls2", ClassifierConfig.tiny(steps=5, seed=1),
                 figure=False)
    out = tmp_path / "v"
    train_value(world / "wmA", world / "cls", out, ValueConfig.tiny(updates=16), stop_after=8)
    with pytest.raises(UpstreamMismatchError, match=r"cannot resume value run .*margin run"):
        train_value(world / "wmA", tmp_path / "cls2", out, ValueConfig.tiny(updates=16),
                    resume=True)


def test_calibrate_refuses_a_projector_of_another_world_model(world, tmp_path):
    res = CliRunner().invoke(main, ["calibrate", "--wm", str(world / "wmB"), "--projector",
                                    str(world / "proj"), "--alpha", "0.3", "--frames", "40",
                                    "--splits", "2", "--out", str(tmp_path / "cal")])
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit), res.output
    assert "world-model run" in res.output and str(world / "proj") in res.output


def test_calibrations_record_digests_and_must_match_the_value_run(world, tmp_path):
    import click

    from latentshield.commands.filters import _deltas
    from latentshield.provenance import ProvenanceWarning, run_digest

    out = tmp_path / "cal"
    res = CliRunner().invoke(main, ["calibrate", "--wm", str(world / "wmA"), "--projector",
                                    str(world / "proj"), "--alpha", "0.3", "--radius", "0.6",
                                    "--frames", "60", "--splits", "2", "--confidence", "0.5",
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    cal = json.loads((out / "metrics.json").read_text())
    assert cal["projector_digest"] == run_digest(world / "proj")
    assert cal["world_model_digest"] == run_digest(world / "wmA")
    with_proj = {"world_model": {"run": str(world / "wmA"),
                                 "digest": run_digest(world / "wmA")},
                 "margin": {"run": str(world / "proj"), "digest": run_digest(world / "proj")}}
    assert _deltas((out,), None, with_proj) == {0.6: pytest.approx(cal["delta"])}
    with_cls = {**with_proj, "margin": {"run": str(world / "cls"),
                                        "digest": run_digest(world / "cls")}}
    with pytest.raises(click.BadParameter, match="another projector"):
        _deltas((out,), None, with_cls)
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"radius": 0.6, "delta": -0.5}))
    with pytest.warns(ProvenanceWarning, match="cannot be checked"):
        _deltas((old,), None, with_proj)


# ---------------------------------------------------------------- runs from before digests
def test_runs_without_digests_load_with_a_warning(world, tmp_path):
    from latentshield.provenance import ProvenanceWarning

    shutil.copytree(world / "value", tmp_path / "value")
    cfg = json.loads((tmp_path / "value" / "config.json").read_text())
    for key in ("world_model", "margin"):
        cfg[key].pop("digest")
    cfg.pop("nominal_run")
    (tmp_path / "value" / "config.json").write_text(json.dumps(cfg, indent=2))
    with pytest.warns(ProvenanceWarning, match="records no digest") as record:
        run = load_value_run(tmp_path / "value")
    assert run.critic is not None
    texts = " ".join(str(w.message) for w in record)
    assert "world-model" in texts and "margin" in texts


def test_identical_runs_have_identical_digests(world, tmp_path):
    """A rerun that writes the same bytes records the same digests (the demo's caching and
    bit-identical reruns stay as they were)."""
    from latentshield.provenance import run_digest

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to warn about for fresh runs
        train_margin(world / "wmA", tmp_path / "again", ClassifierConfig.tiny(steps=10),
                     figure=False)
    a = json.loads((world / "cls" / "config.json").read_text())
    b = json.loads((tmp_path / "again" / "config.json").read_text())
    assert a["world_model"] == b["world_model"]
    assert run_digest(world / "cls") == run_digest(tmp_path / "again")


def test_constraint_library_refuses_a_replaced_world_model(world, tmp_path):
    import numpy as np

    from latentshield.margins.constraints import ConstraintLibrary
    from latentshield.provenance import UpstreamMismatchError, run_digest
    from latentshield.worldmodels.registry import load_world_model

    lib = ConstraintLibrary.for_world_model(load_world_model(world / "wmA"), world / "wmA")
    lib.register("c", np.zeros((16, 16, 3), np.uint8))
    lib.save(tmp_path / "lib")
    meta = json.loads((tmp_path / "lib" / "constraints.json").read_text())
    assert meta["world_model_digest"] == run_digest(world / "wmA")
    assert ConstraintLibrary.load(tmp_path / "lib").names == ["c"]
    with replaced(world / "wmA", world / "wmB"), \
            pytest.raises(UpstreamMismatchError, match=r"constraint library .*lib"):
        ConstraintLibrary.load(tmp_path / "lib")
