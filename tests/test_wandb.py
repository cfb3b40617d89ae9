"""W&B logging (issue 17 point 5): ``--wandb PROJECT`` on the training commands.

One smoke test runs the real ``wandb`` offline and reads the scalars back from the offline run's
record file; the others inject a fake ``wandb`` module that records ``init`` / ``log`` /
``finish`` calls, for the exact behaviour: a resumed run continues its W&B run, the figures go up
as images, rank ≠ 0 logs nothing, and without ``--wandb`` wandb is not even imported.
"""

from __future__ import annotations

import importlib.machinery
import json
import struct
import sys
import time
import types
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from latentshield.cli import main
from latentshield.logger import WANDB_RUN_FILE, WandbLogger
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.train import train_world_model


@pytest.fixture(autouse=True)
def wandb_offline(tmp_path, monkeypatch):
    """No network, and every file W&B writes under tmp_path."""
    for var, sub in (("WANDB_DIR", "wb"), ("WANDB_CACHE_DIR", "wb-cache"),
                     ("WANDB_CONFIG_DIR", "wb-config"), ("WANDB_DATA_DIR", "wb-data")):
        (tmp_path / sub).mkdir()
        monkeypatch.setenv(var, str(tmp_path / sub))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    return tmp_path / "wb"


# ---------------------------------------------------------------- a fake wandb
class FakeImage:
    def __init__(self, path: str) -> None:
        self.path = path


class FakeRun:
    def __init__(self, calls: list, kwargs: dict) -> None:
        self.calls, self.kwargs, self.summary = calls, kwargs, {}

    def log(self, data: dict, step: int) -> None:
        self.calls.append(("log", step, data))

    def finish(self, exit_code: int | None = None) -> None:
        self.calls.append(("finish", exit_code))


@pytest.fixture
def fake_wandb(monkeypatch):
    """A fake ``wandb`` in sys.modules; `.calls` lists ("init", kwargs), ("log", step, data),
    ("finish", exit_code); `.runs` the runs `init` returned."""
    mod = types.ModuleType("wandb")
    # libraries probe for wandb with importlib.util.find_spec (diffusers does), which needs one
    mod.__spec__ = importlib.machinery.ModuleSpec("wandb", None)
    mod.calls, mod.runs = [], []

    def init(**kwargs):
        mod.calls.append(("init", kwargs))
        mod.runs.append(FakeRun(mod.calls, kwargs))
        return mod.runs[-1]

    mod.init, mod.Image, mod.Settings = init, FakeImage, lambda **kw: kw
    monkeypatch.setitem(sys.modules, "wandb", mod)
    return mod


def _inits(mod) -> list[dict]:
    return [c[1] for c in mod.calls if c[0] == "init"]


def _logged(mod) -> dict[int, dict]:
    steps: dict[int, dict] = {}
    for c in mod.calls:
        if c[0] == "log":
            steps.setdefault(c[1], {}).update(c[2])
    return steps


def _jsonl(path: Path) -> dict[int, dict]:
    return {r.pop("step"): r for r in map(json.loads, path.read_text().splitlines())}


def _wm_args(store: Path, out: Path, *more: str) -> list[str]:
    return ["train-wm", "--data", str(store), "--out", str(out), "--preset", "tiny", *more]


def _cli_config() -> RSSMConfig:
    """The config `train-wm --preset tiny` builds for the tiny stores (P = 2, A = 1, 16²)."""
    return RSSMConfig.preset_named("tiny", seed=0, proprio_dim=2, action_dim=1, image_size=16)


# ---------------------------------------------------------------- the real wandb, offline
def _records(run_file: Path) -> list:
    """The protobuf records of an offline run's ``run-ID.wandb`` (W&B's leveldb-style log:
    a 7-byte header, 32 KiB blocks, records split into chunks with 7-byte headers)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data, pos, block, chunks, records = run_file.read_bytes(), 7, 32768, b"", []
    assert data[:4] == b":W&B"
    while pos + 7 <= len(data):
        left = block - pos % block
        _, n, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if left < 7 or (n == 0 and kind == 0):
            pos += left
            continue
        chunks += data[pos + 7:pos + 7 + n]
        pos += 7 + n
        if kind in (1, 4):  # a full record, or the last chunk of one
            records.append(pb.Record.FromString(chunks))
            chunks = b""
    return records


def _history(run_dir: Path) -> dict[int, dict]:
    """step → {key: value} of an offline run folder's history records."""
    steps: dict[int, dict] = {}
    (run_file,) = run_dir.glob("run-*.wandb")
    for record in _records(run_file):
        if record.WhichOneof("record_type") == "history":
            row: dict = {}
            for item in record.history.item:  # an image: nested keys (key, "_type"), …
                *parents, leaf = [item.key] if item.key else list(item.nested_key)
                node = row
                for name in parents:
                    node = node.setdefault(name, {})
                node[leaf] = json.loads(item.value_json)
            steps.setdefault(int(row.pop("_step")), {}).update(row)
    return steps


def test_offline_train_wm_logs_scalars_and_figure_and_resumes_the_same_run(
        anysafe40_store, tmp_path, wandb_offline):
    pytest.importorskip("wandb")
    out = tmp_path / "wm"
    config = _cli_config()
    first = WandbLogger("ls-test", out, config=config.to_dict(), resume=False)
    try:  # killed after step 3: its W&B run holds steps 2 and 3
        train_world_model(anysafe40_store, out, config, stop_after=3, extra_loggers=[first])
    finally:
        first.close()
    stored = json.loads((out / WANDB_RUN_FILE).read_text())
    run_id = stored["id"]
    assert stored == {"project": "ls-test", "id": run_id}
    # W&B names an offline run's folder by the second it started in: a resumed part that
    # starts in the same second would share the first part's folder (CI, stop 21)
    time.sleep(1.1)
    res = CliRunner().invoke(main, _wm_args(anysafe40_store, out, "--resume", "--wandb", "ls-test"))
    assert res.exit_code == 0, res.output
    assert json.loads((out / WANDB_RUN_FILE).read_text()) == stored  # the same W&B run

    runs = sorted((wandb_offline / "wandb").glob(f"offline-run-*-{run_id}"))
    assert len(runs) == 2  # the first part and the resumed part, one W&B run id
    logged = _jsonl(out / "log.jsonl")
    assert sorted(logged) == [2, 3, 4, 6]
    # wandb's service process may still be writing the resumed part's file: wait for it
    deadline = time.monotonic() + 30
    while True:
        history = _history(runs[0]) | _history(runs[1])
        if set(logged) <= set(history) or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    for step, row in logged.items():
        assert history[step]["wm/loss"] == pytest.approx(row["wm/loss"])
    image = history[config.steps]["wm/open_loop"]
    assert image["_type"] == "image-file"
    assert (runs[1] / "files" / image["path"]).stat().st_size > 1000


# ---------------------------------------------------------------- exact behaviour (fake wandb)
def test_train_wm_resume_continues_the_w_and_b_run(fake_wandb, anysafe40_store, tmp_path):
    out = tmp_path / "wm"
    res = CliRunner().invoke(main, _wm_args(anysafe40_store, out, "--wandb", "proj"))
    assert res.exit_code == 0, res.output
    (init,) = _inits(fake_wandb)
    run_id = init["id"]
    assert json.loads((out / WANDB_RUN_FILE).read_text()) == {"project": "proj", "id": run_id}
    assert init["project"] == "proj" and init["resume"] is None and init["name"] == "wm"
    assert init["config"]["command"] == "train-wm" and init["config"]["steps"] == 6
    assert init["settings"] == {"silent": True}
    logged = _logged(fake_wandb)
    jsonl = _jsonl(out / "log.jsonl")
    assert {s: {k: v for k, v in row.items() if k.startswith("wm/") and k != "wm/open_loop"}
            for s, row in logged.items()} == jsonl
    image = logged[6]["wm/open_loop"]  # the figure, at the last step
    assert isinstance(image, FakeImage) and Path(image.path) == out / "open_loop.png"
    assert "eval/recon_mse" in fake_wandb.runs[0].summary
    assert fake_wandb.calls[-1] == ("finish", 0)

    res = CliRunner().invoke(main, _wm_args(anysafe40_store, out, "--resume", "--wandb", "proj"))
    assert res.exit_code == 0, res.output  # nothing left to train; the evaluation logs
    again = _inits(fake_wandb)[1]
    assert again["id"] == run_id and again["resume"] == "allow"
    res = CliRunner().invoke(main, _wm_args(anysafe40_store, out, "--resume", "--no-eval",
                                            "--wandb", "other"))
    assert res.exit_code == 2 and "'proj'" in res.output
    # a new run (another folder) gets a new id; a refused command starts no W&B run
    res = CliRunner().invoke(main, _wm_args(anysafe40_store, tmp_path / "wm2", "--no-eval",
                                            "--wandb", "proj"))
    assert res.exit_code == 0, res.output
    assert _inits(fake_wandb)[2]["id"] != run_id
    res = CliRunner().invoke(main, _wm_args(anysafe40_store, out, "--no-eval", "--wandb", "proj"))
    assert res.exit_code != 0 and "already holds a run" in res.output
    assert len(_inits(fake_wandb)) == 3
    assert json.loads((out / WANDB_RUN_FILE).read_text())["id"] == run_id


def test_a_failed_run_is_finished_as_failed(fake_wandb, tmp_path):
    logger = WandbLogger("proj", tmp_path / "run", config={}, resume=False)
    logger.close()
    assert fake_wandb.calls == [] and not (tmp_path / "run").exists()  # never started
    logger.log(1, {"x/y": 2})
    logger.close(failed=True)
    assert fake_wandb.calls[-2:] == [("log", 1, {"x/y": 2.0}), ("finish", 1)]


def test_nothing_is_logged_on_rank_other_than_zero(fake_wandb, gap16_store, tmp_path,
                                                   monkeypatch):
    from latentshield.worldmodels import distributed

    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    # the library on rank 1 of 2, without a process group: collectives are no-ops
    monkeypatch.setattr(distributed, "init", lambda device, ranks: None)
    monkeypatch.setattr(distributed, "wrap", lambda model, device: model)
    monkeypatch.setattr(torch.distributed, "barrier", lambda: None)

    def all_gather_object(gathered, obj):
        gathered[:] = [obj] * len(gathered)

    monkeypatch.setattr(torch.distributed, "all_gather_object", all_gather_object)
    logger = WandbLogger("proj", tmp_path / "lib", config={}, resume=False)
    train_world_model(gap16_store, tmp_path / "lib", _cli_config(), extra_loggers=[logger])
    logger.close()
    assert fake_wandb.calls == [] and not (tmp_path / "lib").exists()

    # the command on rank 1 trains without W&B (rank 0 logs)
    from latentshield.worldmodels import train

    seen = []
    monkeypatch.setattr(train, "train_world_model", lambda *a, **kw: seen.append(kw))
    res = CliRunner().invoke(main, _wm_args(gap16_store, tmp_path / "cli", "--wandb", "proj"))
    assert res.exit_code == 0, res.output
    assert len(seen) == 1 and "extra_loggers" not in seen[0]
    assert fake_wandb.calls == [] and not (tmp_path / "cli" / WANDB_RUN_FILE).exists()


def test_without_wandb_nothing_imports_it(gap16_store, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # any `import wandb` now fails
    out = tmp_path / "wm"
    res = CliRunner().invoke(main, _wm_args(gap16_store, out, "--no-eval"))
    assert res.exit_code == 0, res.output
    assert not (out / WANDB_RUN_FILE).exists()
    assert not any(p.name == "wandb" for p in out.rglob("*"))
    res = CliRunner().invoke(main, _wm_args(gap16_store, tmp_path / "x", "--no-eval",
                                            "--wandb", "proj"))
    assert res.exit_code == 1 and "pip install 'latentshield[wandb]'" in res.output
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("command", ["train-wm", "train-margin", "train-value",
                                     "train-policy"])
def test_help_shows_the_option(command):
    res = CliRunner().invoke(main, [command, "--help"])
    assert res.exit_code == 0 and "--wandb PROJECT" in res.output


def test_train_margin_logs_scalars_and_the_figure(fake_wandb, gap16_wm, tmp_path):
    out = tmp_path / "margin"
    res = CliRunner().invoke(main, ["train-margin", "--wm", str(gap16_wm), "--kind",
                                    "classifier", "--preset", "tiny", "--out", str(out),
                                    "--wandb", "proj"])
    assert res.exit_code == 0, res.output
    (init,) = _inits(fake_wandb)
    assert init["resume"] is None and init["config"]["kind"] == "classifier"
    logged = _logged(fake_wandb)
    assert sorted(logged) == sorted(_jsonl(out / "log.jsonl")) == [20, 40, 60]
    assert Path(logged[60]["margin/slices"].path) == out / "margin_slices.png"
    assert "eval/f1" in fake_wandb.runs[0].summary
    assert json.loads((out / WANDB_RUN_FILE).read_text())["id"] == init["id"]


def test_train_value_resumed_continues_the_run(fake_wandb, anysafe40_wm, anysafe40_projector,
                                               tmp_path):
    from latentshield.reach.config import ValueConfig
    from latentshield.reach.train import train_value

    out = tmp_path / "value"
    config = ValueConfig.preset_named("tiny", mix=0.5, seed=0, bootstrap="actor")
    first = WandbLogger("proj", out, config={}, resume=False)
    train_value(anysafe40_wm, anysafe40_projector, out, config, fixed_constraint=(0.0, 0.0),
                stop_after=20, extra_loggers=[first])
    first.close()
    res = CliRunner().invoke(main, [
        "train-value", "--wm", str(anysafe40_wm), "--margin", str(anysafe40_projector),
        "--constraint", "0,0", "--preset", "tiny", "--out", str(out), "--grid", "5",
        "--headings", "1", "--starts", "4", "--resume", "--wandb", "proj"])
    assert res.exit_code == 0, res.output
    first_init, init = _inits(fake_wandb)
    assert init["id"] == first_init["id"] and init["resume"] == "allow"
    assert init["config"]["command"] == "train-value"
    logged = _logged(fake_wandb)
    jsonl = _jsonl(out / "log.jsonl")
    assert sorted(logged) == sorted(jsonl) == [10, 20, 30, 40]
    assert logged[40]["value/gamma"] == pytest.approx(jsonl[40]["value/gamma"])
    assert Path(logged[40]["value/slices"].path) == out / "value_slices.png"
    assert "eval/safe_rate" in fake_wandb.runs[1].summary


def test_train_policy_resumed_continues_the_run(fake_wandb, gap16_store, tmp_path):
    from latentshield.policies.diffusion import DiffusionPolicyConfig, train_diffusion_policy

    out = tmp_path / "policy"
    config = DiffusionPolicyConfig.preset_named("tiny", seed=0, proprio_dim=2, action_dim=1,
                                                image_size=16, steps=4)
    first = WandbLogger("proj", out, config={}, resume=False)
    train_diffusion_policy(gap16_store, out, config, stop_after=2, extra_loggers=[first])
    first.close()
    res = CliRunner().invoke(main, ["train-policy", "--data", str(gap16_store), "--preset",
                                    "tiny", "--steps", "4", "--out", str(out), "--resume",
                                    "--wandb", "proj"])
    assert res.exit_code == 0, res.output
    first_init, init = _inits(fake_wandb)
    assert init["id"] == first_init["id"] and init["resume"] == "allow"
    assert init["config"]["command"] == "train-policy"
    logged = _logged(fake_wandb)
    jsonl = _jsonl(out / "log.jsonl")
    assert sorted(logged) == sorted(jsonl) == [2, 4]
    assert logged[4]["policy/loss"] == pytest.approx(jsonl[4]["policy/loss"])
