"""The diffusion nominal policy: data windows, noise schedule, training, sampling determinism,
save/load, registration with the data stage, checkpoint rollouts, CLI and bad inputs."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from gymnasium import spaces
from safetensors.torch import load_file

from latentshield import benchmarks
from latentshield.checkpoint import CheckpointError
from latentshield.data import EpisodeStore, collect, make_policy
from latentshield.policies.diffusion import (
    DataMismatchError,
    DiffusionPolicy,
    DiffusionPolicyConfig,
    DiffusionPolicyModel,
    load_diffusion_model,
    load_diffusion_policy,
    ood_start,
    rollout_checkpoints,
    rollout_metrics,
    train_diffusion_policy,
)
from latentshield.policies.diffusion.data import (
    WindowBatcher,
    training_episodes,
    window_rows,
)
from latentshield.policies.diffusion.train import learning_rate

SIZE = 16
H = 16  # action chunk
BOX = spaces.Box(-1.0, 1.0, (1,), np.float32)


# ---------------------------------------------------------------------- helpers
def synthetic_store(path: Path, lengths=(1, 3, 20), seed=0) -> list[dict]:
    """A store whose actions are distinct numbers, so windows can be checked by value."""
    rng = np.random.default_rng(seed)
    eps = []
    for n in lengths:
        action = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
        action[0] = 0
        eps.append({"image": rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
                    "proprio": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                    "action": action, "state": rng.normal(size=(n, 3)),
                    "failure": np.zeros(n, bool), "margin": np.ones(n, np.float32)})
    with EpisodeStore.create(path, image_size=SIZE, proprio_dim=2, action_dim=1) as s:
        s.append_many(eps, [{"termination": "max_steps"}] * len(eps))
    return eps


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dp") / "demos"
    collect("dubins-gap", "mppi", episodes=4, out=out, max_steps=20,
            env_overrides={"image_size": SIZE})
    return out


@pytest.fixture(scope="module")
def run(demos, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dp") / "run"
    train_diffusion_policy(demos, out, DiffusionPolicyConfig.tiny())
    return out


def env16():
    return benchmarks.make("dubins-gap", image_size=SIZE)


def episode_actions(policy, seed: int, steps: int = 12) -> np.ndarray:
    env = env16()
    obs, _ = env.reset(seed=3)
    policy.reset(seed)
    out = []
    for _ in range(steps):
        a = policy(obs)
        out.append(a)
        obs, *_ = env.step(a)
    return np.stack(out)


# ---------------------------------------------------------------------- data windows
def test_window_rows_match_a_naive_loop():
    starts, lengths = np.array([0, 1, 4, 24]), np.array([1, 3, 20, 2])
    obs, act = window_rows(starts, lengths, 2, H)
    want_obs, want_act = [], []
    for s, n in zip(starts, lengths, strict=True):
        for t in range(n - 1):  # every observation followed by an action
            want_obs.append([s + max(t - 1, 0), s + t])
            want_act.append([s + min(t + 1 + k, n - 1) for k in range(H)])
    np.testing.assert_array_equal(obs, want_obs)
    np.testing.assert_array_equal(act, want_act)


def test_batches_hold_the_future_actions_with_offset_and_padding(tmp_path):
    eps = synthetic_store(tmp_path / "s")
    with EpisodeStore.open(tmp_path / "s") as store:
        b = WindowBatcher(store, 2, H)
        assert len(b) == 0 + 2 + 19  # an episode of one row gives nothing
        got = b.batch(np.arange(len(b)))
    ep = eps[2]
    actions_taken = ep["action"][1:, 0]  # a_0 … a_18: row t + 1 holds a_t
    for t in range(19):
        i = 2 + t
        want = [actions_taken[min(t + k, 18)] for k in range(H)]  # last action repeated
        np.testing.assert_array_equal(got["actions"][i, :, 0], want)
        np.testing.assert_array_equal(got["images"][i, 1], ep["image"][t])
        np.testing.assert_array_equal(got["images"][i, 0], ep["image"][max(t - 1, 0)])
        np.testing.assert_array_equal(got["proprio"][i, 1], ep["proprio"][t])
    # the 3-row episode: anchors t = 0, 1 → chunks (a_0, a_1, a_1, …) and (a_1, a_1, …)
    a = eps[1]["action"][:, 0]
    np.testing.assert_array_equal(got["actions"][0, :, 0], [a[1]] + [a[2]] * (H - 1))
    np.testing.assert_array_equal(got["actions"][1, :, 0], [a[2]] * H)
    assert got["images"].shape == (len(b), 2, SIZE, SIZE, 3)


def test_successful_demonstrations_only_train_on_episodes_that_reached_the_goal(tmp_path):
    rng = np.random.default_rng(1)
    eps = [{"image": rng.integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8),
            "proprio": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
            "action": np.full((n, 1), v, np.float32), "state": rng.normal(size=(n, 3)),
            "failure": np.zeros(n, bool), "margin": np.ones(n, np.float32)}
           for n, v in ((4, 0.5), (30, -0.5), (6, 0.25))]
    for ep in eps:
        ep["action"][0] = 0  # row 0 holds no action
    ends = ["goal_reached", "max_steps", "goal_reached"]
    with EpisodeStore.create(tmp_path / "s", image_size=SIZE, proprio_dim=2,
                             action_dim=1) as store:
        store.append_many(eps, [{"termination": e} for e in ends])
    with EpisodeStore.open(tmp_path / "s") as store:
        assert training_episodes(store).tolist() == [0, 1, 2]
        ok = training_episodes(store, "successful")
        assert ok.tolist() == [0, 2]
        b = WindowBatcher(store, 2, H, episodes=ok)
        assert len(b) == 3 + 5  # rows − 1 of each goal episode
        assert set(np.unique(b.batch(np.arange(len(b)))["actions"])) == {0.5, 0.25}
    out = train_diffusion_policy(tmp_path / "s", tmp_path / "run", DiffusionPolicyConfig.tiny(
        demonstrations="successful", steps=2, checkpoint_every=2))
    data = json.loads((out / "config.json").read_text())["data"]
    assert data["training_episodes"] == 2 and data["episodes"] == 3 and data["examples"] == 8
    with EpisodeStore.create(tmp_path / "f", image_size=SIZE, proprio_dim=2,
                             action_dim=1) as store:
        store.append_many(eps[1:2], [{"termination": "max_steps"}])
        with pytest.raises(ValueError, match="no episode reached the goal"):
            training_episodes(store, "successful")
    with pytest.raises(ValueError, match="demonstrations must be one of"):
        DiffusionPolicyConfig.tiny(demonstrations="best")


def test_random_shift_moves_both_frames_together(tmp_path):
    synthetic_store(tmp_path / "s")
    with EpisodeStore.open(tmp_path / "s") as store:
        plain = WindowBatcher(store, 2, H, seed=1)
        shifted = WindowBatcher(store, 2, H, seed=1, random_shift=2)
    a, b = plain.sample(32), shifted.sample(32)
    np.testing.assert_array_equal(a["actions"], b["actions"])  # same examples drawn
    assert b["images"].shape == a["images"].shape
    assert not np.array_equal(a["images"], b["images"])
    # a shift (dy, dx) of the padded frame: some offset reproduces each example exactly
    for i in range(4):
        pad = np.pad(a["images"][i], ((0, 0), (2, 2), (2, 2), (0, 0)), mode="edge")
        assert any(np.array_equal(pad[:, y:y + SIZE, x:x + SIZE], b["images"][i])
                   for y in range(5) for x in range(5))


# ---------------------------------------------------------------------- schedule
# The noise schedule, forward process, samplers and EMA against the former hand-written math:
# tests/test_diffusion_schedulers.py.


def test_learning_rate_warmup_then_cosine():
    cfg = DiffusionPolicyConfig.tiny(lr=1.0, warmup_steps=4, steps=14)
    assert [learning_rate(s, cfg) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert learning_rate(9, cfg) == pytest.approx(0.5)
    assert learning_rate(14, cfg) == pytest.approx(0.0)


# ---------------------------------------------------------------------- model
@pytest.mark.parametrize("denoiser", ["unet", "mlp"])
def test_a_few_updates_reduce_the_loss_on_a_fixed_batch(tmp_path, denoiser):
    synthetic_store(tmp_path / "s")
    torch.manual_seed(0)
    cfg = DiffusionPolicyConfig.tiny(denoiser=denoiser)
    model = DiffusionPolicyModel(cfg)
    with EpisodeStore.open(tmp_path / "s") as store:
        batch = WindowBatcher(store, 2, H).batch(np.arange(16))
    b = {k: torch.from_numpy(v) for k, v in batch.items()}

    def fixed_loss() -> torch.Tensor:
        gen = torch.Generator().manual_seed(7)  # the same levels and noise every time
        return model.loss(b["images"], b["proprio"], b["actions"], generator=gen)[0]

    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    before = fixed_loss().detach().item()
    for _ in range(25):
        loss = fixed_loss()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert fixed_loss().detach().item() < 0.7 * before


def test_training_writes_a_self_describing_run(run):
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["format"] == "latentshield.diffusion-policy" and cfg["version"] == 1
    assert "library_version" in cfg and cfg["config"]["action_horizon"] == H
    assert cfg["data"]["start"]["init_x"] == [-1.5, -1.0]  # the demonstrations' box
    steps = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert steps == ["step_00000003", "step_00000006"]
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [2, 4, 6] and all("policy/loss" in r for r in log)
    # the final weights are the EMA weights of the last checkpoint
    final = load_file(str(run / "model.safetensors"))
    ckpt = load_file(str(run / "checkpoints/step_00000006/model.safetensors"))
    for k, v in final.items():
        torch.testing.assert_close(v, ckpt["ema." + k], rtol=0, atol=0)
    saved = json.loads((run / "checkpoints/step_00000006/state.json").read_text())
    assert saved["extra"]["ema"]["optimization_step"] == 6  # EMAModel's update count


def test_resume_reaches_the_uninterrupted_weights(demos, run, tmp_path):
    cfg = DiffusionPolicyConfig.tiny()
    train_diffusion_policy(demos, tmp_path / "r", cfg, stop_after=3)
    assert not (tmp_path / "r" / "model.safetensors").exists()
    train_diffusion_policy(demos, tmp_path / "r", cfg, resume=True)
    a = load_file(str(run / "model.safetensors"))
    b = load_file(str(tmp_path / "r" / "model.safetensors"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    with pytest.raises(FileExistsError, match="already holds a run"):
        train_diffusion_policy(demos, tmp_path / "r", cfg)
    with pytest.raises(ValueError, match="different config"):
        train_diffusion_policy(demos, tmp_path / "r", cfg.replace(lr=0.5), resume=True)


# ---------------------------------------------------------------------- the policy
def test_sampling_is_deterministic_under_seed_and_in_range(run):
    policy = load_diffusion_policy(run)
    assert policy.needs_observation and policy.default_env_overrides["image_size"] == SIZE
    a, b = episode_actions(policy, 5), episode_actions(policy, 5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, episode_actions(policy, 6))
    assert a.shape == (12, 1) and a.dtype == np.float32
    assert np.isfinite(a).all() and np.abs(a).max() <= 1
    obs, _ = env16().reset(seed=0)
    policy.reset(1)
    chunk = policy.predict_chunk(obs)
    policy.reset(1)
    np.testing.assert_array_equal(policy.predict_chunk(obs), chunk)
    assert chunk.shape == (H, 1) and np.abs(chunk).max() <= 1


def test_receding_horizon_executes_n_action_steps_of_each_chunk(run):
    policy = load_diffusion_policy(run, n_action_steps=4)
    obs, _ = env16().reset(seed=0)
    policy.reset(2)
    first = [policy(obs) for _ in range(4)]  # one chunk, same history after the first call
    policy.reset(2)
    chunk = policy.predict_chunk(obs)
    np.testing.assert_array_equal(np.stack(first), chunk[:4])
    with pytest.raises(ValueError, match="n_action_steps"):
        load_diffusion_policy(run, n_action_steps=H + 1)


def test_samples_are_finite_and_the_returned_chunk_clipped():
    torch.manual_seed(0)
    model = DiffusionPolicyModel(DiffusionPolicyConfig.tiny(inference_steps=20, ddim_eta=1.0,
                                                            clip_sample=False))
    images = torch.randint(0, 256, (4, 2, SIZE, SIZE, 3), dtype=torch.uint8)
    proprio = torch.zeros(4, 2, 2)
    raw = model.sample(images, proprio, generator=torch.Generator().manual_seed(0))
    assert raw.shape == (4, H, 1) and torch.isfinite(raw).all() and raw.abs().max() > 1
    policy = DiffusionPolicy(model, seed=0)
    obs = {"image": images[0, 0].numpy(), "proprio": np.array([1.0, 0.0], np.float32)}
    chunk = policy.predict_chunk(obs)
    assert np.abs(chunk).max() <= 1
    clipped = model.sample(images, proprio, generator=torch.Generator().manual_seed(0),
                           clip_sample=True)  # x̂_0 clipped in every step: already in range
    assert clipped.abs().max() <= 1


def test_save_load_round_trip_and_pickle(run):
    obs, _ = env16().reset(seed=4)
    a = load_diffusion_policy(run, seed=9)
    b = load_diffusion_policy(run / "checkpoints" / "step_00000006", seed=9)
    c = pickle.loads(pickle.dumps(a))  # what collect's worker processes receive
    c.reset(9)
    chunks = [p.predict_chunk(obs) for p in (a, b, c)]
    np.testing.assert_array_equal(chunks[0], chunks[1])
    np.testing.assert_array_equal(chunks[0], chunks[2])
    model, info = load_diffusion_model(run / "checkpoints" / "step_00000003")
    assert info["step"] == 3 and isinstance(model, DiffusionPolicyModel)


def test_make_policy_with_a_run_path(run):
    for name in (str(run), f"diffusion:{run}", str(run / "checkpoints" / "step_00000003")):
        policy = make_policy(name, BOX, seed=0)
        assert isinstance(policy, DiffusionPolicy)
    assert make_policy(str(run), BOX).name == f"diffusion:{run}"
    assert make_policy("random", BOX).name == "random"  # the registered names still work
    with pytest.raises(ValueError, match="pass its run folder"):
        make_policy("diffusion", BOX)
    with pytest.raises(CheckpointError, match="no such diffusion-policy run"):
        make_policy(f"diffusion:{run}_missing", BOX)
    with pytest.raises(CheckpointError, match="no such"):
        make_policy(str(run) + "_missing", BOX)
    with pytest.raises(ValueError, match="action space"):
        make_policy(str(run), spaces.Box(-2.0, 2.0, (1,), np.float32))


def test_collect_with_the_policy_and_rollout_metrics(run, tmp_path):
    summary = collect("dubins-gap", str(run), episodes=2, out=tmp_path / "roll", max_steps=8)
    assert summary["policy"] == f"diffusion:{run}" and summary["fast"] is False
    with EpisodeStore.open(tmp_path / "roll") as store:
        assert store.image_size == SIZE  # the policy's default overrides
        assert store.spec["init_x"] == [-1.5, -1.0]
        assert len(store) == 2
    metrics = rollout_metrics(tmp_path / "roll")
    assert metrics["episodes"] == 2 and 0 <= metrics["safe_rate"] <= 1


def test_rollout_metrics_by_hand(tmp_path):
    synthetic_store(tmp_path / "s", lengths=(2, 3, 4))
    with EpisodeStore.open(tmp_path / "s") as s:
        path = s.path
    # rewrite: second episode unsafe, first reaches the goal
    eps = [EpisodeStore.open(path).episode(i) for i in range(3)]
    eps[1]["failure"][2] = True
    with EpisodeStore.create(tmp_path / "t", image_size=SIZE, proprio_dim=2,
                             action_dim=1) as t:
        t.append_many(eps, [{"termination": "goal_reached"}, {"termination": "max_steps"},
                            {"termination": "out_of_bounds"}])
    m = rollout_metrics(tmp_path / "t")
    assert m["safe_rate"] == pytest.approx(2 / 3) and m["goal_rate"] == pytest.approx(1 / 3)
    assert m["safe_goal_rate"] == pytest.approx(1 / 3) and m["mean_steps"] == pytest.approx(2)


def test_rollout_checkpoints_writes_one_store(run, tmp_path):
    out = tmp_path / "wm_data"
    summary = rollout_checkpoints(run, "dubins-gap", 2, out, max_steps=6)
    assert summary["checkpoints"] == [3, 6] and summary["episodes"] == 4
    with EpisodeStore.open(out) as store:
        metas = [store.metadata(i) for i in range(len(store))]
        assert [m["checkpoint_step"] for m in metas] == [3, 3, 6, 6]
        assert [m["episode_index"] for m in metas] == [0, 1, 2, 3]
        assert store.spec["init_theta"] == pytest.approx([-math.pi, math.pi])  # OOD box
        assert store.attrs["rollout_checkpoints"]["checkpoints"] == [3, 6]
        assert store.image_size == SIZE
    assert ood_start("dubins-gap")["init_x"] == (-1.5, 1.5)
    assert not list(tmp_path.glob(".wm_data.parts.*"))  # temporary stores removed
    with pytest.raises(FileExistsError):
        rollout_checkpoints(run, "dubins-gap", 1, out)
    with pytest.raises(ValueError, match="no checkpoint at step"):
        rollout_checkpoints(run, "dubins-gap", 1, tmp_path / "x", steps=[4])


def test_rollout_checkpoints_side_by_side_equal_one_worker(run, tmp_path):
    # one lockstep batch per checkpoint and 2 workers: the checkpoints run in two processes
    # (helpers from the first, this one from the last); the store is the one-worker store
    one, two = tmp_path / "one", tmp_path / "two"
    rollout_checkpoints(run, "dubins-gap", 2, one, max_steps=5, batch=2)
    ticks: list[int] = []
    summary = rollout_checkpoints(run, "dubins-gap", 2, two, max_steps=5, batch=2, workers=2,
                                  progress=ticks.append)
    assert sum(ticks) == 4 and summary["episodes"] == 4
    with EpisodeStore.open(one) as a, EpisodeStore.open(two) as b:
        assert [b.metadata(i)["checkpoint_step"] for i in range(4)] == [3, 3, 6, 6]
        for i in range(4):
            ea, eb = a.episode(i), b.episode(i)
            assert ea.keys() == eb.keys()
            for key in ea:
                np.testing.assert_array_equal(ea[key], eb[key], err_msg=key)
            assert a.metadata(i) == b.metadata(i)


def test_checkpoint_claims_meet_in_the_middle():
    import multiprocessing as mp

    from latentshield.policies.diffusion.rollouts import _claim

    claims = mp.get_context("spawn").Array("i", [0, 5])
    order = [_claim(claims, front=f) for f in (True, False, True, False, True, False, True)]
    assert order == [0, 4, 1, 3, 2, None, None]  # each checkpoint claimed once


# ---------------------------------------------------------------------- bad inputs
def test_bad_inputs_give_clear_errors(demos, run, tmp_path):
    with pytest.raises(DataMismatchError, match="image size 16 in the store vs 64"):
        train_diffusion_policy(demos, tmp_path / "r", DiffusionPolicyConfig.quick(steps=1))
    with pytest.raises(CheckpointError, match="no such diffusion-policy run"):
        load_diffusion_policy(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="neither a diffusion-policy run"):
        load_diffusion_policy(tmp_path / "empty")
    with pytest.raises(ValueError, match="unknown DiffusionPolicyConfig field"):
        DiffusionPolicyConfig.tiny(action_chunk=16)
    with pytest.raises(ValueError, match="n_action_steps"):
        DiffusionPolicyConfig.tiny(n_action_steps=17)
    with pytest.raises(ValueError, match="divisible"):
        DiffusionPolicyConfig.tiny(action_horizon=15)
    with pytest.raises(ValueError, match="cnn_minres"):
        DiffusionPolicyConfig.tiny(image_size=20)
    policy = load_diffusion_policy(run)
    obs, _ = benchmarks.make("dubins-gap", image_size=32).reset(seed=0)
    with pytest.raises(ValueError, match="trained on 16² uint8 images"):
        policy(obs)
    with pytest.raises(ValueError, match="needs images"):
        policy({"image": None, "proprio": obs["proprio"]})


def test_config_round_trip_and_presets():
    for name in ("tiny", "quick", "paper"):
        cfg = DiffusionPolicyConfig.preset_named(name)
        assert DiffusionPolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
        assert cfg.obs_horizon == 2 and cfg.action_horizon == H
    paper = DiffusionPolicyConfig.paper()
    assert (paper.batch_size, paper.lr, paper.steps, paper.image_size) == (100, 1e-4, 500_000,
                                                                          128)


# ---------------------------------------------------------------------- CLI
def test_cli_train_eval_and_rollout(demos, tmp_path):
    import click

    from latentshield.commands.policies import (
        eval_policy,
        rollout_checkpoints_cmd,
        train_policy,
    )

    group = click.Group(commands=[train_policy, eval_policy, rollout_checkpoints_cmd])
    runner = CliRunner()
    res = runner.invoke(group, ["train-policy", "--data", str(demos), "--preset", "tiny",
                                "--steps", "2", "--checkpoint-every", "1",
                                "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["checkpoints"] == [1, 2]
    res = runner.invoke(group, ["eval-policy", "--policy", str(tmp_path / "run"),
                                "--episodes", "2", "--max-steps", "5",
                                "--out", str(tmp_path / "eval")])
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["episodes"] == 2 and "safe_rate" in metrics
    res = runner.invoke(group, ["rollout-checkpoints", "--policy", str(tmp_path / "run"),
                                "--episodes", "1", "--max-steps", "4", "--steps", "2",
                                "--out", str(tmp_path / "ood")])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["episodes"] == 1
    res = runner.invoke(group, ["train-policy", "--data", str(demos), "--preset", "quick",
                                "--out", str(tmp_path / "bad")])
    assert res.exit_code != 0 and "image size 16 in the store vs 64" in res.output
    res = runner.invoke(group, ["eval-policy", "--policy", str(tmp_path / "none"),
                                "--out", str(tmp_path / "e2")])
    assert res.exit_code != 0 and "no such diffusion-policy run" in res.output


def test_mish_matches_torch_in_value_and_gradient_and_is_a_drop_in():
    from latentshield.policies.diffusion.mish import Mish, mish

    # hand-worked: mish(0) = 0, mish'(0) = tanh(ln 2) = 0.6; far left → 0, far right → x
    x = torch.tensor([0.0, -60.0, 60.0, 1.0], requires_grad=True)
    y = mish(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    assert y[0].item() == 0.0 and abs(y[1].item()) < 1e-20 and y[2].item() == 60.0
    assert g[0].item() == pytest.approx(0.6, abs=1e-7) and g[2].item() == pytest.approx(1.0)
    assert y[3].item() == pytest.approx(math.tanh(math.log1p(math.e)), abs=1e-6)
    assert torch.isfinite(g).all()
    # against torch's own kernel over the range where float32 matters
    x = torch.linspace(-40.0, 40.0, 40_001, requires_grad=True)
    y_ref = torch.nn.functional.mish(x)
    (g_ref,) = torch.autograd.grad(y_ref.sum(), x)
    y_new = mish(x)
    (g_new,) = torch.autograd.grad(y_new.sum(), x)
    assert torch.allclose(y_new, y_ref, atol=2e-6, rtol=1e-6)
    assert torch.allclose(g_new, g_ref, atol=5e-6, rtol=1e-5)
    xd = torch.randn(32, dtype=torch.float64, requires_grad=True, generator=torch.Generator()
                     .manual_seed(0))
    assert torch.autograd.gradcheck(mish, (xd,))
    # a layer: no parameters, any shape, so a stock-Mish model's state dict loads unchanged
    layer = Mish()
    assert list(layer.state_dict()) == [] and layer(torch.zeros(2, 3, 4, 5)).shape == (2, 3, 4, 5)
    model = DiffusionPolicyModel(DiffusionPolicyConfig.tiny())
    assert not any(isinstance(m, torch.nn.Mish) for m in model.modules())
    assert sum(isinstance(m, Mish) for m in model.modules()) > 0
