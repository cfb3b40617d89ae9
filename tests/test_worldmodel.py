"""World models: protocol contract, RSSM training, checkpoints, resume, DDP, evaluation, errors."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from latentshield.checkpoint import CheckpointError
from latentshield.cli import main
from latentshield.data import EpisodeStore, WindowSampler
from latentshield.worldmodels import WorldModel, index_state
from latentshield.worldmodels.evaluate import evaluate_world_model, r2_score
from latentshield.worldmodels.registry import BACKENDS, load_world_model, read_run_config
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.train import (
    BATCH_KEYS,
    DataMismatchError,
    DataSplit,
    to_batch,
    train_world_model,
)

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def store_path(anysafe40_store):
    """The session's dubins-anysafe store (conftest), read only."""
    return anysafe40_store


def _batch(store_path, b=3, t=6, seed=0):
    store = EpisodeStore.open(store_path)
    return WindowSampler(store, b, t, seed=seed, keys=(*BATCH_KEYS, "state")).sample()


# ---------------------------------------------------------------- the protocol contract
@pytest.mark.parametrize("backend", sorted(BACKENDS))
def test_world_model_contract(backend, store_path):
    config_cls, model_cls = BACKENDS[backend]
    torch.manual_seed(0)
    model = model_cls(config_cls.tiny()).eval()
    assert isinstance(model, WorldModel)
    arrays = _batch(store_path)
    batch = to_batch(arrays, torch.device("cpu"))
    b, t = batch["is_first"].shape
    obs = {"image": batch["image"], "proprio": batch["proprio"]}
    with torch.no_grad():
        init = model.initial(b)
        feats0 = model.features(init)
        assert feats0.shape == (b, model.feature_dim)
        post = model.observe(obs, batch["action"], batch["is_first"])
        feats = model.features(post)
        assert feats.shape == (b, t, model.feature_dim) and torch.isfinite(feats).all()
        # observe over a sequence == iterating step one observation at a time
        state = init
        for k in range(t):
            state = model.step(state, batch["action"][:, k],
                               {"image": obs["image"][:, k], "proprio": obs["proprio"][:, k]},
                               batch["is_first"][:, k])
            torch.testing.assert_close(model.features(state), feats[:, k])
        nxt = model.imagine(index_state(post, (slice(None), -1)), batch["action"][:, -1])
        assert model.features(nxt).shape == (b, model.feature_dim)
        dec = model.decode(feats)
        assert dec["image"].shape == (b, t, model.image_size, model.image_size, 3)
        assert dec["image"].min() >= 0 and dec["image"].max() <= 1
        # is_first resets: the same observation after any history gives the same posterior
        first = torch.ones(b, dtype=torch.bool)
        o0 = {"image": obs["image"][:, 0], "proprio": obs["proprio"][:, 0]}
        a = model.step(state, batch["action"][:, 0], o0, first)
        c = model.step(model.initial(b), torch.zeros_like(batch["action"][:, 0]), o0, first)
        torch.testing.assert_close(model.features(a), model.features(c))
    with pytest.raises(ValueError, match="actions must be"):
        model.imagine(init, torch.zeros(b, model.action_dim + 1))
    with pytest.raises(ValueError, match="images must be"):
        model.step(init, torch.zeros(b, 1), {"image": torch.zeros(b, 8, 8, 3, dtype=torch.uint8),
                                             "proprio": torch.zeros(b, 2)})


# ---------------------------------------------------------------- training
def test_training_reduces_the_loss(store_path):
    torch.manual_seed(0)
    cfg = RSSMConfig.tiny(steps=40, lr=1e-3)
    model = BACKENDS["rssm"][1](cfg)
    batch = to_batch(_batch(store_path, 8, 8), torch.device("cpu"))
    losses = [float(m["loss"]) for m in _fit(model, batch, cfg.steps, cfg.lr)]
    assert losses[-1] < 0.5 * losses[0]


def _fit(model, batch, steps, lr):
    """`steps` Adam steps of the model's loss on one batch; the metrics of every step."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    history = []
    for _ in range(steps):
        loss, metrics = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(metrics)
    return history


def _params(run):
    return load_file(str(Path(run) / "model.safetensors"))


def test_resume_after_a_kill_matches_an_uninterrupted_run(store_path, tmp_path):
    cfg = RSSMConfig.tiny(steps=6, checkpoint_every=2)
    straight = train_world_model(store_path, tmp_path / "a", cfg)
    # "killed" after step 4 (its last checkpoint), then resumed
    train_world_model(store_path, tmp_path / "b", cfg, stop_after=4)
    assert not (tmp_path / "b" / "model.safetensors").exists()
    train_world_model(store_path, tmp_path / "b", cfg, resume=True)
    pa, pb = _params(straight), _params(tmp_path / "b")
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    steps = [json.loads(line)["step"] for line in (tmp_path / "b" / "log.jsonl").open()]
    assert steps == sorted(set(steps)) and steps[-1] == 6  # no step logged twice


def test_run_folder_is_self_describing_and_loads_without_pickle(store_path, tmp_path):
    run = train_world_model(store_path, tmp_path / "run", RSSMConfig.tiny())
    cfg = read_run_config(run)
    assert cfg["backend"] == "rssm" and cfg["config"]["preset"] == "tiny"
    assert "library_version" in cfg and cfg["data"]["episodes"] == 40
    ckpt = sorted((run / "checkpoints").iterdir())[-1]
    state = json.loads((ckpt / "state.json").read_text())
    assert state["step"] == 6 and "sampler" in state["extra"]
    assert {p.name for p in ckpt.iterdir()} == {"model.safetensors", "optimizer.safetensors",
                                                "state.json"}
    model = load_world_model(run)
    assert model.feature_dim == RSSMConfig.tiny().feature_dim and not model.training


def test_bad_runs_give_clear_errors(store_path, tmp_path):
    run = train_world_model(store_path, tmp_path / "run", RSSMConfig.tiny())
    cfg = json.loads((run / "config.json").read_text())
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({**cfg, "backend": "dino"}))
    with pytest.raises(CheckpointError, match="unknown world-model backend 'dino'"):
        load_world_model(other)
    (other / "config.json").write_text(json.dumps({**cfg, "version": 99}))
    with pytest.raises(CheckpointError, match="newer"):
        load_world_model(other)
    (other / "config.json").write_text("{broken")
    with pytest.raises(CheckpointError, match="corrupted"):
        load_world_model(other)
    with pytest.raises(CheckpointError, match="config.json missing"):
        load_world_model(tmp_path / "nothing")
    with pytest.raises(ValueError, match="cannot resume with a different config.*lr"):
        train_world_model(store_path, run, RSSMConfig.tiny(lr=1.0), resume=True)


def test_mismatched_store_and_existing_run_write_nothing(store_path, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(DataMismatchError, match="image size 16 in the store vs 32"):
        train_world_model(store_path, out, RSSMConfig.tiny(image_size=32))
    with pytest.raises(DataMismatchError, match="action dimension 1 in the store vs 2"):
        train_world_model(store_path, out, RSSMConfig.tiny(action_dim=2))
    assert not out.exists()
    run = train_world_model(store_path, tmp_path / "run", RSSMConfig.tiny())
    before = (run / "model.safetensors").read_bytes()
    with pytest.raises(FileExistsError, match="already holds a run"):
        train_world_model(store_path, run, RSSMConfig.tiny())
    assert (run / "model.safetensors").read_bytes() == before


def test_non_finite_batch_is_refused(store_path):
    arrays = _batch(store_path)
    arrays["proprio"] = arrays["proprio"].copy()
    arrays["proprio"][0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite value in batch key 'proprio'"):
        to_batch(arrays, torch.device("cpu"))


# ---------------------------------------------------------------- distributed
def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_processes_match_one_process_on_the_combined_batch(store_path, tmp_path):
    sys.path.insert(0, str(HERE))
    from ddp_worker import ddp_config, fixed_windows

    steps = 3
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(HERE)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
           str(HERE / "ddp_worker.py"), str(store_path), str(tmp_path / "ddp"), str(steps)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]

    cfg = ddp_config(steps)
    w0 = fixed_windows(store_path, 100, cfg.batch_size, cfg.seq_len, steps)
    w1 = fixed_windows(store_path, 101, cfg.batch_size, cfg.seq_len, steps)
    combined = [{k: np.concatenate([a[k], b[k]]) for k in BATCH_KEYS}
                for a, b in zip(w0, w1, strict=True)]
    single = train_world_model(store_path, tmp_path / "single",
                               cfg.replace(batch_size=2 * cfg.batch_size), batches=iter(combined))
    pd, ps = _params(tmp_path / "ddp"), _params(single)
    for k in pd:
        torch.testing.assert_close(pd[k], ps[k], rtol=1e-4, atol=1e-5, msg=k)
    moved = load_file(str(next((tmp_path / "ddp" / "checkpoints").iterdir()) / "model.safetensors"))
    assert moved.keys() == pd.keys()


# ---------------------------------------------------------------- evaluation and CLI
def test_r2_score_by_hand():
    y = np.array([[1.0, 0.0], [2.0, 1.0], [3.0, 2.0]])
    np.testing.assert_allclose(r2_score(y, y), [1.0, 1.0])
    # column 2: SSE = 4 + 1 + 0 = 5, SST = 1 + 0 + 1 = 2 → 1 − 5/2 = −1.5
    np.testing.assert_allclose(r2_score(y, np.full_like(y, 2.0)), [0.0, -1.5])


def test_probe_targets_of_a_store_without_a_spec_are_its_state_components():
    from types import SimpleNamespace

    from latentshield.worldmodels.evaluate import probe_targets

    states = np.arange(6.0).reshape(3, 2)  # e.g. an imported LeRobot dataset's state
    got = probe_targets(SimpleNamespace(spec=None), states)
    assert list(got) == ["state_0", "state_1"]
    np.testing.assert_array_equal(got["state_1"], [1.0, 3.0, 5.0])


def test_evaluation_metrics_and_figure(store_path, tmp_path):
    run = train_world_model(store_path, tmp_path / "run", RSSMConfig.tiny())
    store = EpisodeStore.open(store_path)
    split = DataSplit.of(len(store), 0.25)
    m = evaluate_world_model(load_world_model(run), store, train_episodes=split.train,
                             heldout_episodes=split.heldout, context=3, horizons=(1, 4),
                             n_windows=8, probe_windows=16, probe_length=6,
                             figure=tmp_path / "ol.png")
    assert set(m["open_loop_mse"]) == {"1", "4"} and set(m["probe_r2"]) == {"x", "y", "cos",
                                                                             "sin"}
    assert 0 <= m["recon_mse"] < 1 and all(np.isfinite(list(m["probe_r2"].values())))
    assert (tmp_path / "ol.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_train_wm_resume_and_errors(store_path, tmp_path):
    out = tmp_path / "cli"
    args = ["train-wm", "--data", str(store_path), "--out", str(out), "--preset", "tiny",
            "--no-eval"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    again = CliRunner().invoke(main, args)
    assert again.exit_code != 0 and "already holds a run" in again.output
    resumed = CliRunner().invoke(main, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    wrong = CliRunner().invoke(main, ["train-wm", "--data", str(store_path), "--out",
                                      str(tmp_path / "q"), "--preset", "quick", "--no-eval"])
    assert wrong.exit_code != 0 and "image size 16 in the store vs 64" in wrong.output


def test_tensorboard_scalars_on_request(store_path, tmp_path):
    pytest.importorskip("tensorboard")
    run = train_world_model(store_path, tmp_path / "tb", RSSMConfig.tiny(), tensorboard=True)
    events = list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0


# ---------------------------------------------------------------- autoencoder pre-training
def test_pretrain_autoencoder_trains_only_the_image_networks(store_path):
    from latentshield.worldmodels.rssm.pretrain import pretrain_autoencoder

    torch.manual_seed(0)
    cfg = RSSMConfig.tiny()
    model = BACKENDS["rssm"][1](cfg)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    batch = _batch(store_path, 8, 4)
    frames = {"image": torch.as_tensor(batch["image"].reshape(-1, 16, 16, 3)),
              "proprio": torch.as_tensor(batch["proprio"].reshape(32, -1))}
    first, logged, ticks = [], [], []

    def batches():
        while True:
            yield frames

    pretrain_autoencoder(model, batches(), 1, lr=3e-3, log=lambda s, v: first.append(v))
    last = pretrain_autoencoder(model, batches(), 100, lr=3e-3,
                                log=lambda s, v: logged.append(s), progress=ticks.append)
    assert last < 0.5 * first[0]  # the same 32 frames: the autoencoder fits them
    assert logged == [50, 100] and ticks == [1] * 100
    for name, value in model.state_dict().items():
        changed = not torch.equal(value, before[name])
        assert changed == name.startswith(("encoder.", "proprio_encoder.", "post_head.",
                                           "image_decoder.")), name
    with pytest.raises(ValueError, match="steps"):
        pretrain_autoencoder(model, batches(), 0, lr=1e-3)


def test_pretraining_runs_once_is_logged_and_resumes_exactly(store_path, tmp_path):
    cfg = RSSMConfig.tiny(steps=6, checkpoint_every=2, ae_pretrain_steps=60)
    assert cfg.total_steps == 66
    ticks = []
    straight = train_world_model(store_path, tmp_path / "a", cfg, progress=ticks.append)
    assert sum(ticks) == cfg.total_steps
    rows = [json.loads(line) for line in (straight / "pretrain_log.jsonl").open()]
    assert [r["step"] for r in rows] == [50, 60] and all("ae/image_loss" in r for r in rows)
    plain = train_world_model(store_path, tmp_path / "c", RSSMConfig.tiny(steps=6))
    assert not torch.equal(_params(straight)["encoder.net.0.weight"],
                           _params(plain)["encoder.net.0.weight"])
    # killed after step 4, resumed: the checkpoint holds the pre-trained weights, no second
    # pre-training, and the result is bit-identical to the uninterrupted run
    train_world_model(store_path, tmp_path / "b", cfg, stop_after=4)
    ticks = []
    train_world_model(store_path, tmp_path / "b", cfg, resume=True, progress=ticks.append)
    assert sum(ticks) == 2
    pa, pb = _params(straight), _params(tmp_path / "b")
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    for bad in ({"ae_pretrain_steps": -1}, {"ae_pretrain_batch": 0}, {"ae_pretrain_lr": 0.0}):
        with pytest.raises(ValueError, match="ae_pretrain"):
            RSSMConfig.tiny(**bad)


# ---------------------------------------------------------------- auxiliary (training-only) target
def test_auxiliary_state_head_trains_and_is_not_needed_to_observe(store_path, tmp_path):
    cfg = RSSMConfig.tiny(steps=40, lr=3e-3, aux_key="state", aux_dim=3, aux_angle_dims=[2])
    assert cfg.aux_angle_dims == (2,) and cfg.aux_target_dim == 4
    assert RSSMConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    torch.manual_seed(0)
    model = BACKENDS["rssm"][1](cfg)
    arrays = _batch(store_path, 8, 8)
    # targets by hand: x, y, cos θ, sin θ
    got = model.aux_targets(torch.as_tensor(arrays["state"][0, :2]))
    s = arrays["state"][0, :2]
    want = np.stack([s[:, 0], s[:, 1], np.cos(s[:, 2]), np.sin(s[:, 2])], -1)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-6)
    batch = to_batch(arrays, torch.device("cpu"), ("state",))
    aux = [float(m["aux_loss"]) for m in _fit(model, batch, cfg.steps, cfg.lr)]
    assert aux[-1] < 0.5 * aux[0]
    with pytest.raises(KeyError):
        model.loss(to_batch(arrays, torch.device("cpu")))  # training needs the key ...
    post = model.observe({"image": batch["image"], "proprio": batch["proprio"]},
                         batch["action"], batch["is_first"])  # ... observing does not
    assert post["deter"].shape[:2] == (8, 8)
    run = train_world_model(store_path, tmp_path / "aux", RSSMConfig.tiny(
        steps=4, log_every=2, aux_key="state", aux_dim=3, aux_angle_dims=(2,)))
    rows = [json.loads(line) for line in (run / "log.jsonl").open()]
    assert all("wm/aux_loss" in r for r in rows)
    assert load_world_model(run).aux_decoder is not None
    for bad in ({"aux_key": "state"}, {"aux_dim": 3}, {"aux_key": "state", "aux_dim": 3,
                                                       "aux_angle_dims": (3,)},
                {"aux_key": "state", "aux_dim": 3, "aux_scale": 0.0}):
        with pytest.raises(ValueError, match="aux"):
            RSSMConfig.tiny(**bad)
