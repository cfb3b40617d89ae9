"""Reachability training loop, value runs, ground-truth evaluation and the train/eval-value CLI."""

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from latentshield.checkpoint import CheckpointError, OptimizerGroup
from latentshield.cli import main
from latentshield.reach.config import ValueConfig
from latentshield.reach.evaluate import auroc, evaluate_value, grid_states, sign_metrics
from latentshield.reach.nominal import extend_chunk
from latentshield.reach.run import load_value_run
from latentshield.reach.train import train_value


@pytest.fixture(scope="module")
def world(tmp_path_factory, tiny_worlds, anysafe40_wm, anysafe40_projector, anysafe40_classifier):
    """Tiny anysafe world model with a projector margin and a classifier margin: copies of the
    session's (conftest), since tests write value runs beside them."""
    root = tmp_path_factory.mktemp("value")
    tiny_worlds.copy(anysafe40_wm, root / "wm")
    tiny_worlds.copy(anysafe40_projector, root / "proj")
    tiny_worlds.copy(anysafe40_classifier, root / "cls")
    return root


class ConstantNominal:
    """A nominal policy whose chunks are a constant action (to check mixing and a′)."""

    name = "constant"

    def __init__(self, value: float, length: int = 3) -> None:
        self.value, self.length, self.calls = value, length, 0

    def __call__(self, window):
        self.calls += 1
        n = window["image"].shape[0]
        assert window["image"].ndim == 5 and "state" in window
        return np.full((n, self.length, 1), self.value, np.float32)


# ---------------------------------------------------------------- pure pieces, by hand
def test_sign_metrics_by_hand():
    value = np.array([0.5, 0.2, -0.1, -0.3, 0.1, -0.2])
    truth = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])
    m = sign_metrics(value, truth)
    # safe positive: tp = 2 (0.5, 0.2), fn = 1 (-0.1), fp = 1 (0.1), tn = 2
    assert m["confusion"] == {"tp": 2, "fp": 1, "tn": 2, "fn": 1}
    assert m["recall"] == pytest.approx(2 / 3) and m["fpr"] == pytest.approx(1 / 3)
    assert m["precision"] == pytest.approx(2 / 3) and m["f1"] == pytest.approx(2 / 3)
    assert m["balanced_accuracy"] == pytest.approx(2 / 3)


def test_auroc_by_hand():
    assert auroc(np.array([0.1, 0.2, 0.3, 0.4]), np.array([0, 0, 1, 1], bool)) == 1.0
    assert auroc(np.array([0.4, 0.3, 0.2, 0.1]), np.array([0, 0, 1, 1], bool)) == 0.0
    # one inversion out of four pairs; a tie counts half
    assert auroc(np.array([0.1, 0.3, 0.2, 0.4]), np.array([0, 0, 1, 1], bool)) == 0.75
    assert auroc(np.array([0.5, 0.5]), np.array([0, 1], bool)) == 0.5
    assert np.isnan(auroc(np.array([0.1, 0.2]), np.array([1, 1], bool)))


def test_grid_states_cover_the_bounds():
    from latentshield.benchmarks import spec

    s = grid_states(spec("dubins-anysafe"), n=5, headings=3)
    assert s.shape == (75, 3)
    lo, hi = spec("dubins-anysafe").bounds
    assert s[:, 0].min() == lo and s[:, 0].max() == hi
    assert np.allclose(np.unique(s[:, 2]), [-np.pi, -np.pi / 3, np.pi / 3])


def test_extend_chunk():
    c = np.arange(6, dtype=np.float32).reshape(1, 3, 2)
    assert extend_chunk(c, 2).shape == (1, 2, 2)
    out = extend_chunk(c, 5)
    assert out.shape == (1, 5, 2) and (out[0, 3:] == c[0, -1]).all()
    with pytest.raises(ValueError):
        extend_chunk(c[0], 3)


def test_optimizer_group_round_trip():
    a, b = torch.nn.Linear(2, 3), torch.nn.Linear(3, 1)
    oa, ob = torch.optim.Adam(a.parameters(), lr=1e-3), torch.optim.Adam(b.parameters(), lr=3e-4)
    for opt, mod in ((oa, a), (ob, b)):
        mod(torch.randn(4, mod.in_features)).sum().backward()
        opt.step()
    sd = OptimizerGroup(oa, ob).state_dict()
    oa2 = torch.optim.Adam(a.parameters(), lr=0.1)
    ob2 = torch.optim.Adam(b.parameters(), lr=0.1)
    OptimizerGroup(oa2, ob2).load_state_dict(sd)
    assert oa2.param_groups[0]["lr"] == 1e-3 and ob2.param_groups[0]["lr"] == 3e-4
    for o1, o2 in ((oa, oa2), (ob, ob2)):
        for p in o1.state:
            assert torch.equal(o1.state[p]["exp_avg"], o2.state[p]["exp_avg"])


# ---------------------------------------------------------------- training
def test_conditioned_and_fixed_runs_load_and_score(world):
    cfg = ValueConfig.tiny()
    train_value(world / "wm", world / "proj", world / "v-cond", cfg, conditioned=True)
    train_value(world / "wm", world / "proj", world / "v-fixed", cfg, fixed_constraint=(0, 0))
    vc, vf = load_value_run(world / "v-cond"), load_value_run(world / "v-fixed")
    assert vc.conditioned and vc.critic.constraint_dim == vc.world_model.feature_dim
    assert not vf.conditioned and vf.critic.constraint_dim == 0
    assert vf.margin_constraint.shape == (1, vf.world_model.feature_dim)
    assert vc.record["train"]["updates"] == cfg.updates
    f = torch.randn(7, vc.world_model.feature_dim)
    v = vc.value(f, f[:1])
    assert v.shape == (7,) and torch.all(v <= vc.margin(f, f[:1]) + 1e-6)
    assert vf.value(f).shape == (7,)
    with pytest.raises(ValueError, match="conditioned"):
        vc.value(f)
    with pytest.raises(ValueError, match="no constraint"):
        vf.value(f, f[:1])


def test_mixing_stores_the_nominal_chunk_and_its_next_action(world, tmp_path):
    cfg = ValueConfig.tiny(mix=1.0, updates=8, warmup_transitions=16, checkpoint_every=8)
    nominal = ConstantNominal(0.5)
    train_value(world / "wm", world / "cls", tmp_path / "v", cfg, nominal=nominal,
                nominal_name="constant")
    assert nominal.calls >= 1
    ckpt = sorted((tmp_path / "v" / "checkpoints").glob("step_*"))[-1]
    replay = load_file(str(ckpt / "replay.safetensors"))
    assert torch.all(replay["action"] == 0.5) and torch.all(replay["next_action"] == 0.5)
    assert not replay["done"].any()  # imagined time limits bootstrap
    assert replay["nominal"].dtype == torch.bool and replay["nominal"].all()
    cfg0 = ValueConfig.tiny(mix=0.0, updates=8, warmup_transitions=16, checkpoint_every=8)
    train_value(world / "wm", world / "cls", tmp_path / "v0", cfg0, nominal=nominal)
    ckpt = sorted((tmp_path / "v0" / "checkpoints").glob("step_*"))[-1]
    replay = load_file(str(ckpt / "replay.safetensors"))
    assert not torch.all(replay["action"] == 0.5)
    assert not replay["nominal"].any()
    # the actor's stored next action is the action it took at the next step
    n = cfg0.num_envs
    assert torch.equal(replay["next_action"][:n], replay["action"][n:2 * n])


def test_replay_flags_the_nominal_driven_transitions(world, tmp_path):
    cfg = ValueConfig.tiny(mix=0.5, updates=16, updates_per_iter=8, warmup_transitions=16,
                           checkpoint_every=16, bootstrap="paper")
    train_value(world / "wm", world / "cls", tmp_path / "v", cfg, nominal=ConstantNominal(0.5),
                nominal_name="constant")
    ckpt = sorted((tmp_path / "v" / "checkpoints").glob("step_*"))[-1]
    replay = load_file(str(ckpt / "replay.safetensors"))
    n, h = cfg.num_envs, cfg.horizon
    assert replay["nominal"].shape == (2 * n * h,)  # two iterations of n episodes × h steps
    # the flag marks exactly the rows of the constant nominal (the actor's noisy actions are
    # never exactly 0.5), and it is constant along each imagined episode
    assert torch.equal(replay["nominal"], replay["action"][:, 0] == 0.5)
    per_episode = replay["nominal"].reshape(2, h, n)
    assert torch.equal(per_episode, per_episode[:, :1].expand(-1, h, -1))
    frac = float(replay["nominal"].float().mean())
    assert 0.25 <= frac <= 0.75  # mix = 0.5 over 32 episodes


def test_resume_continues_exactly(world, tmp_path):
    # "paper": the per-row nominal flag must survive the checkpoint
    cfg = ValueConfig.tiny(updates=32, updates_per_iter=8, checkpoint_every=8, mix=0.5,
                           bootstrap="paper")
    kw = {"conditioned": True, "nominal": ConstantNominal(0.5), "nominal_name": "constant"}
    train_value(world / "wm", world / "proj", tmp_path / "full", cfg, **kw)
    train_value(world / "wm", world / "proj", tmp_path / "part", cfg, stop_after=16, **kw)
    assert not (tmp_path / "part" / "model.safetensors").exists()
    ckpt = sorted((tmp_path / "part" / "checkpoints").glob("step_*"))[-1]
    flags = load_file(str(ckpt / "replay.safetensors"))["nominal"]
    assert flags.any() and not flags.all()
    train_value(world / "wm", world / "proj", tmp_path / "part", cfg, resume=True, **kw)
    a = load_file(str(tmp_path / "full" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_resume_of_a_checkpoint_without_the_nominal_flag(world, tmp_path):
    """Checkpoints written before replay rows carried the flag: refused under "paper" with
    nominal mixing, exact under "stored" (the old default), which never reads the flag."""
    from safetensors.torch import save_file

    cfg = ValueConfig.tiny(updates=16, updates_per_iter=8, checkpoint_every=8, mix=0.5,
                           bootstrap="stored")
    kw = {"nominal": ConstantNominal(0.5), "nominal_name": "constant"}
    train_value(world / "wm", world / "cls", tmp_path / "full", cfg, **kw)
    train_value(world / "wm", world / "cls", tmp_path / "old", cfg, stop_after=8, **kw)
    ckpt = sorted((tmp_path / "old" / "checkpoints").glob("step_*"))[-1]
    replay = load_file(str(ckpt / "replay.safetensors"))
    save_file({k: v for k, v in replay.items() if k != "nominal"},
              str(ckpt / "replay.safetensors"))
    with pytest.raises(ValueError, match="'nominal' flag.*bootstrap='stored'"):
        train_value(world / "wm", world / "cls", tmp_path / "old", cfg.replace(bootstrap="paper"),
                    resume=True, **kw)
    train_value(world / "wm", world / "cls", tmp_path / "old", cfg, resume=True, **kw)
    a = load_file(str(tmp_path / "full" / "model.safetensors"))
    b = load_file(str(tmp_path / "old" / "model.safetensors"))
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_bad_configurations_are_refused(world, tmp_path):
    cfg = ValueConfig.tiny()
    with pytest.raises(ValueError, match="needs a constraint"):
        train_value(world / "wm", world / "proj", tmp_path / "a", cfg)
    with pytest.raises(ValueError, match="takes no constraint"):
        train_value(world / "wm", world / "cls", tmp_path / "b", cfg, conditioned=True)
    with pytest.raises(ValueError, match="not both"):
        train_value(world / "wm", world / "proj", tmp_path / "c", cfg, conditioned=True,
                    fixed_constraint=(0, 0))
    train_value(world / "wm", world / "cls", tmp_path / "d", cfg)
    with pytest.raises(FileExistsError):
        train_value(world / "wm", world / "cls", tmp_path / "d", cfg)
    with pytest.raises(CheckpointError):
        load_value_run(tmp_path / "nothing")
    with pytest.raises(ValueError):
        ValueConfig.tiny(mix=1.5)
    with pytest.raises(ValueError):
        ValueConfig.preset_named("huge")


# ---------------------------------------------------------------- evaluation
def test_evaluation_keys_ranges_and_figure(world, tmp_path):
    vr = load_value_run(world / "v-cond") if (world / "v-cond").exists() else None
    if vr is None:
        train_value(world / "wm", world / "proj", world / "v-cond", ValueConfig.tiny(),
                    conditioned=True)
        vr = load_value_run(world / "v-cond")
    m = evaluate_value(vr, n=7, headings=2, n_constraints=2, n_starts=6, gt_grid=21,
                       figure=tmp_path / "slices.png")
    g = m["grid"]
    assert g["n"] == 7 * 7 * 2 * 2 and sum(g["confusion"].values()) == g["n"]
    for key in ("fpr", "recall", "precision", "f1", "balanced_accuracy", "auroc"):
        assert key in g
    assert 0.0 <= m["safe_rate"] <= 1.0 and m["n_starts"] == 6 and m["n_problems"] == 2
    assert (tmp_path / "slices.png").stat().st_size > 1000


def test_cli_train_and_eval_value(world, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli-run"
    res = runner.invoke(main, ["train-value", "--wm", str(world / "wm"), "--margin",
                               str(world / "proj"), "--constraint", "0,0", "--preset", "tiny",
                               "--out", str(out), "--grid", "5", "--headings", "1",
                               "--starts", "4"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["fixed_constraint"] == [0.0, 0.0] and "grid" in metrics
    assert (out / "value_slices.png").is_file()
    res = runner.invoke(main, ["eval-value", "--value", str(out), "--grid", "4", "--headings",
                               "1", "--starts", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "metrics.json").read_text())["grid"]["n"] == 16
    res = runner.invoke(main, ["train-value", "--wm", str(world / "wm"), "--margin",
                               str(world / "proj"), "--preset", "tiny", "--out",
                               str(tmp_path / "x"), "--no-eval"])
    assert res.exit_code != 0 and "needs a constraint" in res.output
    res = runner.invoke(main, ["train-value", "--wm", str(world / "wm"), "--margin",
                               str(world / "cls"), "--nominal", "/no/such/policy", "--preset",
                               "tiny", "--out", str(tmp_path / "y")])
    assert res.exit_code != 0 and "unknown nominal policy" in res.output


def test_without_a_nominal_paper_and_actor_bootstraps_are_the_same_run(world, tmp_path):
    """With no nominal every transition is a safety transition, so "paper" bootstraps with the
    target actor exactly like "actor" (the anysafe values do not depend on the choice)."""
    cfg = ValueConfig.tiny(updates=16, updates_per_iter=8, checkpoint_every=16)
    train_value(world / "wm", world / "cls", tmp_path / "a", cfg.replace(bootstrap="actor"))
    train_value(world / "wm", world / "cls", tmp_path / "p", cfg.replace(bootstrap="paper"))
    a = load_file(str(tmp_path / "a" / "model.safetensors"))
    p = load_file(str(tmp_path / "p" / "model.safetensors"))
    assert a.keys() == p.keys()
    for k in a:
        assert torch.equal(a[k], p[k]), k
