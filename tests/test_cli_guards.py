"""Commands refuse what they must not do (issue 18, points 3, 7 and 8): writing into another
run's folder, tracebacks where a message belongs, and wrong input they used to accept."""

import json
import pathlib

import pytest
import torch
from click.testing import CliRunner

from latentshield.cli import main
from latentshield.data import collect
from latentshield.margins import ClassifierConfig
from latentshield.margins.train import train_margin
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.train import train_world_model

GT = ["gt", "--env", "dubins-gap", "--grid", "5", "--n-theta", "3", "--max-iters", "20"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("guards")
    collect("dubins-gap", "random", episodes=8, out=root / "store", max_steps=12, seed=0,
            env_overrides={"image_size": 16})
    train_world_model(root / "store", root / "wm",
                      RSSMConfig.tiny(proprio_dim=2, action_dim=1, holdout_fraction=0.25))
    (root / "wm" / "metrics.json").write_text(json.dumps({"probe_r2": {"x": 0.9}}))
    train_margin(root / "wm", root / "cls", ClassifierConfig.tiny(steps=5), figure=False)
    return root


def _refused(res, *needles):
    """A clean click error (exit 1 or 2, no traceback) whose message holds every needle."""
    assert res.exit_code in (1, 2), res.output
    assert isinstance(res.exception, SystemExit), repr(res.exception)
    for needle in needles:
        assert needle in res.output, res.output


# ---------------------------------------------------------------- output folders (point 3)
def test_output_kinds(world, tmp_path):
    from latentshield.outputs import OutputError, check_output, claim_output, folder_kind

    assert folder_kind(world / "wm") == "latentshield.world-model"
    assert folder_kind(world / "cls") == "latentshield.margin"
    assert folder_kind(world / "store") == "latentshield.episodes"
    assert folder_kind(tmp_path / "missing") is None and folder_kind(tmp_path) is None
    claim_output(tmp_path / "gt", "latentshield.ground-truth")
    assert folder_kind(tmp_path / "gt") == "latentshield.ground-truth"
    claim_output(tmp_path / "gt", "latentshield.ground-truth")  # same kind: fine
    check_output(world / "wm", "latentshield.world-model")
    with pytest.raises(OutputError, match="holds a world-model run.*ground-truth"):
        check_output(world / "wm", "latentshield.ground-truth")
    with pytest.raises(OutputError, match="holds a ground-truth solve.*margin run"):
        check_output(tmp_path / "gt", "latentshield.margin")
    with pytest.raises(OutputError, match="holds an? episode store"):
        check_output(world / "store", "latentshield.world-model")
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        check_output(tmp_path / "file", "latentshield.ground-truth")


def test_gt_refuses_a_world_model_folder(world):
    before = (world / "wm" / "metrics.json").read_bytes()
    res = CliRunner().invoke(main, [*GT, "--out", str(world / "wm")])
    _refused(res, str(world / "wm"), "world-model run")
    assert (world / "wm" / "metrics.json").read_bytes() == before
    assert not (world / "wm" / "value.npz").exists()


def test_gt_refuses_another_commands_results_and_reruns_into_its_own(world, tmp_path):
    cal = tmp_path / "cal"
    res = CliRunner().invoke(main, [*GT, "--out", str(tmp_path / "gt")])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, [*GT, "--out", str(tmp_path / "gt")])
    assert res.exit_code == 0, res.output  # its own folder: replaced
    cal.mkdir()
    (cal / "output.json").write_text(json.dumps({"format": "latentshield.output",
                                                 "kind": "latentshield.calibration"}))
    (cal / "metrics.json").write_text('{"delta": -0.5}')
    res = CliRunner().invoke(main, [*GT, "--out", str(cal)])
    _refused(res, "calibration")
    assert json.loads((cal / "metrics.json").read_text()) == {"delta": -0.5}


def test_calibrate_and_eval_filter_refuse_a_run_folder(world):
    before = (world / "wm" / "metrics.json").read_bytes()
    res = CliRunner().invoke(main, ["calibrate", "--wm", str(world / "wm"), "--projector",
                                    str(world / "cls"), "--out", str(world / "wm")])
    _refused(res, "world-model run", "calibration")
    from latentshield.reach.config import ValueConfig
    from latentshield.reach.run import networks, save_value_run
    from latentshield.worldmodels.registry import load_world_model

    config = ValueConfig.tiny()
    wm = load_world_model(world / "wm")
    record = {"config": config.to_dict(), "feature_dim": wm.feature_dim, "action_dim": 1,
              "constraint_dim": 0, "conditioned": False,
              "world_model": {"run": str(world / "wm")},
              "margin": {"run": str(world / "cls"), "kind": "classifier"},
              "margin_delta": 0.0, "fixed_constraint": None, "spec": None}
    value = save_value_run(world / "value", networks(wm.feature_dim, 1, 0, config.hidden),
                           record)
    res = CliRunner().invoke(main, ["eval-filter", "--value", str(value), "--filters", "lr",
                                    "--episodes", "1", "--out", str(world / "wm")])
    _refused(res, "world-model run", "filter evaluation")
    assert (world / "wm" / "metrics.json").read_bytes() == before


def test_train_wm_refuses_a_store_as_its_run_folder(world):
    manifest = (world / "store" / "zarr.json").read_bytes()
    res = CliRunner().invoke(main, ["train-wm", "--data", str(world / "store"), "--out",
                                    str(world / "store"), "--preset", "tiny", "--steps", "2",
                                    "--no-eval"])
    _refused(res, "episode store", "world-model run")
    assert not (world / "store" / "config.json").exists()
    assert (world / "store" / "zarr.json").read_bytes() == manifest


def test_collect_refuses_a_run_folder(world):
    res = CliRunner().invoke(main, ["collect", "--env", "dubins-gap", "--episodes", "1",
                                    "--size", "16", "--overwrite", "--out", str(world / "cls")])
    _refused(res, "margin run", "episode store")
    assert (world / "cls" / "config.json").is_file()


def test_file_outputs_refuse_a_run_folder(world):
    res = CliRunner().invoke(main, ["render", "--env", "dubins-gap", "--state", "0,0,0",
                                    "--out", str(world / "wm" / "frame.png")])
    _refused(res, "world-model run")
    assert not (world / "wm" / "frame.png").exists()


# ---------------------------------------------------------------- messages (point 7)
def test_read_only_out_is_a_message(tmp_path, monkeypatch):
    out = tmp_path / "ro" / "gt"
    real_mkdir = pathlib.Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self == out or out in self.parents:
            raise PermissionError(13, "Permission denied", str(self))
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "mkdir", mkdir)
    res = CliRunner().invoke(main, [*GT, "--out", str(out)])
    _refused(res, str(out), "read-only")


def test_read_only_out_is_a_message_without_root(tmp_path):
    import os

    if os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        res = CliRunner().invoke(main, [*GT, "--out", str(ro / "gt")])
    finally:
        ro.chmod(0o700)
    _refused(res, "read-only")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch without CUDA")
def test_gt_on_cuda_without_cuda_is_a_message(tmp_path):
    res = CliRunner().invoke(main, [*GT, "--device", "cuda", "--out", str(tmp_path / "g")])
    _refused(res, "--device", "CUDA is not available")
    res = CliRunner().invoke(main, [*GT, "--device", "gpu:0", "--out", str(tmp_path / "g")])
    _refused(res, "not a torch device")
    assert not (tmp_path / "g").exists()


@pytest.mark.parametrize("name, needle", [("noext", "no extension"), ("frame.foo", "'.foo'")])
def test_render_without_an_image_extension_is_a_message(tmp_path, name, needle):
    res = CliRunner().invoke(main, ["render", "--env", "dubins-gap", "--state", "0,0,0",
                                    "--out", str(tmp_path / name)])
    _refused(res, "--out", needle, ".png")
    assert not (tmp_path / name).exists()
    res = CliRunner().invoke(main, ["render", "--env", "dubins-gap", "--state", "0,0,0",
                                    "--size", "16", "--out", str(tmp_path / "f.png")])
    assert res.exit_code == 0, res.output


# ---------------------------------------------------------------- refused input (point 8)
def test_merge_data_refuses_duplicate_sources(world, tmp_path):
    from latentshield.data import merge_stores

    store = world / "store"
    for sources in ([store, store], [store, store.parent / "." / "store"]):
        res = CliRunner().invoke(main, ["merge-data", *map(str, sources), "--out",
                                        str(tmp_path / "m")])
        _refused(res, "duplicate source")
        assert not (tmp_path / "m").exists()
    with pytest.raises(ValueError, match="duplicate source"):
        merge_stores([store, store], tmp_path / "m2")
    with pytest.raises(ValueError, match="is one of the sources"):
        merge_stores([store], store, overwrite=True)


def test_delta_is_refused_for_a_classifier_margin(world, tmp_path):
    from latentshield.reach.config import ValueConfig
    from latentshield.reach.train import train_value

    res = CliRunner().invoke(main, ["train-value", "--wm", str(world / "wm"), "--margin",
                                    str(world / "cls"), "--delta", "-0.5", "--preset", "tiny",
                                    "--updates", "2", "--no-eval", "--out", str(tmp_path / "v")])
    _refused(res, "--delta", "classifier margin")
    assert not (tmp_path / "v").exists()
    with pytest.raises(ValueError, match="classifier margin .* has none"):
        train_value(world / "wm", world / "cls", tmp_path / "v2", ValueConfig.tiny(updates=2),
                    margin_delta=-0.5)
    res = CliRunner().invoke(main, ["plot-margins", "--wm", str(world / "wm"), "--margin",
                                    str(world / "cls"), "--delta", "-0.5", "--grid", "3",
                                    "--out", str(tmp_path / "p.png")])
    _refused(res, "--delta", "classifier margin")
    assert not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("command", [
    ["render", "--state", "0,0,0", "--out", "{tmp}/f.png"],
    ["collect", "--episodes", "1", "--size", "16", "--out", "{tmp}/s"],
    ["gt", "--grid", "5", "--n-theta", "3", "--max-iters", "2", "--out", "{tmp}/g"],
])
def test_constraint_is_refused_for_dubins_gap(tmp_path, command):
    args = [a.replace("{tmp}", str(tmp_path)) for a in command]
    res = CliRunner().invoke(main, [*args, "--env", "dubins-gap", "--constraint", "0,0"])
    _refused(res, "--constraint", "dubins-gap")
    assert list(tmp_path.iterdir()) == []
