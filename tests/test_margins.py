"""Margins: losses worked by hand, conformal calibration, heads, runs, constraints, CLI, figures."""

import json
import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from latentshield import benchmarks
from latentshield.benchmarks import spec as benchmark_spec
from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.render import render, render_batch
from latentshield.checkpoint import CheckpointError
from latentshield.commands.margins import (
    calibrate_command,
    plot_margins_command,
    train_margin_command,
)
from latentshield.data import EpisodeStore, collect
from latentshield.margins import (
    ClassifierConfig,
    ConstraintLibrary,
    FailureProjector,
    MLPMargin,
    ProjectorConfig,
    SimilarityMargin,
    SmoothConfig,
    config_for,
    conformal_threshold,
    detection_rates,
    encode_observations,
    encode_states,
    episode_features,
    gradient_penalty,
    hinge_sign_loss,
    load_margin,
    nominal_delta,
    similarity_target,
    similarity_threshold,
    wgan_gp_loss,
)
from latentshield.margins.calibrate import calibrate_projector
from latentshield.margins.calibration import conformal_rank, pairs_within
from latentshield.margins.evaluate import margin_values
from latentshield.margins.metrics import (
    confusion,
    f1_from_confusion,
    max_step_changes,
    trajectory_metrics,
)
from latentshield.margins.smooth import interpolate
from latentshield.margins.train import (
    eval_episodes,
    fit_mlp_margin,
    fit_projector,
    train_margin,
)
from latentshield.worldmodels.registry import load_world_model
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.train import DataSplit, train_world_model


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny dubins-gap store (16² images) and a tiny world model trained on it."""
    root = tmp_path_factory.mktemp("margins")
    collect("dubins-gap", "random", episodes=40, out=root / "store", max_steps=30, seed=0,
            env_overrides={"image_size": 16})
    train_world_model(root / "store", root / "wm",
                      RSSMConfig.tiny(proprio_dim=2, action_dim=1, holdout_fraction=0.25))
    return root


@pytest.fixture(scope="module")
def wm(world):
    return load_world_model(world / "wm")


@pytest.fixture(scope="module")
def runs(world):
    """Tiny margin runs of every kind, trained once."""
    out = {}
    for cfg in (ClassifierConfig.tiny(), SmoothConfig.tiny(), ProjectorConfig.tiny()):
        path = world / f"margin-{cfg.kind}"
        metrics = train_margin(world / "wm", path, cfg, figure=cfg.kind != "gp")
        out[cfg.kind] = (path, metrics)
    return out


# ---------------------------------------------------------------- pure losses, by hand
def test_hinge_sign_loss_by_hand():
    l_safe = torch.tensor([0.5, 1.0])
    l_fail = torch.tensor([-0.25, 0.5])
    # safe: max(0, .75 − .5) = .25, max(0, .75 − 1) = 0 → .125
    # fail: max(0, .75 − .25) = .5, max(0, .75 + .5) = 1.25 → .875
    assert float(hinge_sign_loss(l_safe, l_fail, 0.75)) == pytest.approx(1.0)
    # δ = 0: only the wrong-signed samples count: safe 0, fail (0 + .5)/2 = .25
    assert float(hinge_sign_loss(l_safe, l_fail, 0.0)) == pytest.approx(0.25)
    # an empty class contributes nothing
    assert float(hinge_sign_loss(l_safe, torch.zeros(0), 0.75)) == pytest.approx(0.125)
    with pytest.raises(ValueError, match="non-negative"):
        hinge_sign_loss(l_safe, l_fail, -0.1)


def test_gradient_penalty_of_a_linear_margin_is_exact():
    w = torch.tensor([3.0, 4.0], requires_grad=True)  # ‖∇ℓ‖ = ‖w‖ = 5 everywhere

    def ell(z):
        return z @ w

    z_hat = torch.randn(7, 2)
    gp = gradient_penalty(ell, z_hat, beta=0.1)
    assert float(gp.detach()) == pytest.approx((5.0 - 0.1) ** 2)  # 24.01
    gp.backward()  # d/dw (‖w‖ − β)² = 2 (‖w‖ − β) w / ‖w‖ = 9.8 · (0.6, 0.8)
    torch.testing.assert_close(w.grad, torch.tensor([5.88, 7.84]))


def test_wgan_gp_loss_by_hand():
    w = torch.tensor([3.0, 4.0])
    z_safe = torch.tensor([[1.0, 0.0], [0.0, 1.0]])   # ℓ = 3, 4
    z_fail = torch.tensor([[-1.0, 0.0], [0.0, -1.0]])  # ℓ = −3, −4
    loss, parts = wgan_gp_loss(lambda z: z @ w, z_safe, z_fail, eta=torch.tensor([0.3, 0.9]))
    # W = E ℓ(z⁻) − E ℓ(z⁺) = −3.5 − 3.5 = −7; GP = 4.9² = 24.01; sign (δ = 0) = 0
    assert float(parts["wasserstein"]) == pytest.approx(-7.0)
    assert float(parts["gp"]) == pytest.approx(24.01)
    assert float(parts["sign"]) == 0.0
    assert float(loss) == pytest.approx(0.1 * -7.0 + 10 * 24.01)
    torch.testing.assert_close(interpolate(z_safe, z_fail, torch.tensor([0.25, 1.0])),
                               torch.tensor([[0.5, 0.0], [0.0, -1.0]]))


def test_similarity_target_by_hand():
    p1 = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    p2 = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.5], [3.0, 0.0]])
    want = torch.tensor([1.0, 1 - 1 / math.sqrt(2), 1 - 0.25 / math.sqrt(2), -1.0])
    torch.testing.assert_close(similarity_target(p1, p2), want)
    # δ(r) makes a perfect projector's failure set the disc of radius r
    r = 0.5
    assert nominal_delta(r) == pytest.approx(-float(similarity_target(torch.zeros(2),
                                                                      torch.tensor([r, 0.0]))))
    # in another benchmark's units: PushT's zone of 40 px, 512 / 3 px to the unit
    unit = 512 / 3
    assert nominal_delta(40.0, unit) == pytest.approx((40 / unit) ** 2 / math.sqrt(2) - 1)
    assert nominal_delta(r * unit, unit) == pytest.approx(nominal_delta(r))
    with pytest.raises(ValueError, match="unit must be positive"):
        nominal_delta(r, 0.0)


def test_similarity_units_come_from_the_benchmark_and_scale_pair_mse():
    from types import SimpleNamespace

    from latentshield import benchmarks
    from latentshield.margins.evaluate import pair_mse, workspace_point

    dubins, pusht = benchmarks.spec("dubins-anysafe"), benchmarks.spec("pusht-anysafe")
    assert benchmarks.get(dubins).similarity_unit(dubins) == 1.0
    assert benchmarks.get(pusht).similarity_unit(pusht) == pytest.approx(512 / 3)
    bench = benchmarks.get(dubins)
    assert workspace_point(bench, dubins, 0.5, 0.5) == (0.0, 0.0)
    assert workspace_point(bench, dubins, 0.75, 0.3) == pytest.approx((0.75, -0.6))
    assert workspace_point(benchmarks.get(pusht), pusht, 0.5, 0.5) == (256.0, 256.0)

    class Half:  # a "projector" whose similarity is 0.5 for every pair
        device = torch.device("cpu")
        projector = SimpleNamespace(similarity=lambda a, b: torch.full((len(a),), 0.5))

    pos = np.random.default_rng(0).uniform(-1, 1, (50, 2))
    base = pair_mse(Half(), _Sized(SimpleNamespace(positions=pos, features=torch.zeros(50, 3))),
                    n_pairs=256)
    scaled = _Sized(SimpleNamespace(positions=pos * 170.0, features=torch.zeros(50, 3)))
    assert pair_mse(Half(), scaled, n_pairs=256, unit=170.0) == pytest.approx(base)
    assert pair_mse(Half(), scaled, n_pairs=256) != pytest.approx(base)  # px read as metres


class _Sized:
    def __init__(self, data):
        self.positions, self.features = data.positions, data.features

    def __len__(self):
        return len(self.positions)


# ---------------------------------------------------------------- conformal calibration
def test_conformal_threshold_exact_index_and_refusal():
    scores = [5.0, 1.0, 4.0, 2.0, 3.0]
    assert conformal_threshold(scores, 0.2) == 5.0  # ⌈0.8 · 6⌉ = 5 → the 5th smallest
    assert conformal_threshold(scores, 0.5) == 3.0  # ⌈0.5 · 6⌉ = 3
    assert conformal_rank(9, 0.1) == 9               # ⌈0.9 · 10⌉ = 9, despite 9.000000000000002
    with pytest.raises(ValueError, match="too small for 5 calibration scores.*at least 9"):
        conformal_threshold(scores, 0.1)             # ⌈0.9 · 6⌉ = 6 > 5
    with pytest.raises(ValueError, match="at least one"):
        conformal_threshold([], 0.1)
    with pytest.raises(ValueError, match="alpha"):
        conformal_threshold(scores, 0.0)
    # similarity margins: nonconformity −sim
    assert similarity_threshold(torch.tensor([0.9, 0.8, 0.7, 0.95]), 0.2) == pytest.approx(-0.7)
    with pytest.raises(ValueError, match="no positive calibration pairs"):
        similarity_threshold([], 0.1)


def test_conformal_coverage_over_random_splits():
    """Exchangeable scores: the mean test coverage lies in [1 − α, 1 − α + 1/(N + 1)]."""
    rng = np.random.default_rng(0)
    n_cal, n_test, alpha, trials = 19, 200, 0.12, 4000
    scores = rng.standard_normal((trials, n_cal + n_test))
    k = conformal_rank(n_cal, alpha)  # ⌈0.88 · 20⌉ = 18 → exact coverage 18/20 = 0.9
    deltas = np.sort(scores[:, :n_cal], 1)[:, k - 1]
    assert deltas[0] == conformal_threshold(scores[0, :n_cal], alpha)
    coverage = (scores[:, n_cal:] <= deltas[:, None]).mean()
    assert 1 - alpha <= coverage <= 1 - alpha + 1 / (n_cal + 1)
    assert coverage == pytest.approx(k / (n_cal + 1), abs=0.006)


def test_detection_rates_and_pairs_by_hand():
    sims = np.array([0.9, 0.5, 0.95, 0.2])
    positive = np.array([True, True, False, False])
    r = detection_rates(sims, positive, delta=-0.8)  # flagged: sim ≥ 0.8 → 0.9, 0.95
    assert r["recall"] == 0.5 and r["fpr"] == 0.5 and r["precision"] == 0.5
    pos = np.array([[0.0, 0.0], [0.3, 0.0], [2.0, 0.0], [0.1, 0.0]])
    i, j, p = pairs_within(pos, groups=np.array([0, 1, 1, 0]), radius=0.5)
    # pairs within one group (0–3, 1–2) are left out
    assert list(zip(i.tolist(), j.tolist(), p.tolist(), strict=True)) == [
        (0, 1, True), (0, 2, False), (1, 3, True), (2, 3, False)]


# ---------------------------------------------------------------- metrics by hand
def test_trajectory_metrics_by_hand():
    margins = np.array([0.5, 0.2, -0.4, 0.1, 0.3, -0.2])
    failure = np.array([False, False, True, True, False, False])
    c = confusion(margins, failure)  # safe is the positive class (latent-cbf Table 8)
    assert c == {"tp": 3, "fp": 1, "tn": 1, "fn": 1}
    assert f1_from_confusion(c) == pytest.approx(6 / 8)
    assert f1_from_confusion(c, "failure") == pytest.approx(2 / 4)
    jumps = max_step_changes(margins, [3, 2, 1])  # the 1-step trajectory has no difference
    np.testing.assert_allclose(jumps, [0.6, 0.2])
    m = trajectory_metrics(margins, failure, [3, 2, 1])
    assert m["smoothness_mean"] == pytest.approx(0.4)
    assert m["smoothness_std"] == pytest.approx(0.2)
    assert m["abs_margin_mean"] == pytest.approx(np.abs(margins).mean())
    with pytest.raises(ValueError, match="split"):
        max_step_changes(margins, [3, 2])


# ---------------------------------------------------------------- heads and configs
def test_margins_are_bounded_with_the_right_shape_and_checked_inputs():
    torch.manual_seed(0)
    head = MLPMargin(6, (8, 8))
    z = 100 * torch.randn(11, 6)
    out = head(z)
    assert out.shape == (11,) and out.abs().max() <= 1
    with pytest.raises(ValueError, match=r"\(B, 6\)"):
        head(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="takes no constraint"):
        head(z, torch.zeros(11, 6))
    sim = SimilarityMargin(FailureProjector(6, 8, 4), delta=-0.9)
    assert sim.constraint_dim == 6
    v = sim(z, z[:1])  # a (1, C) constraint broadcasts
    assert v.shape == (11,) and v.abs().max() <= 1
    # ℓ = clip(−cos − δ, −1, 1): the constraint itself has cos = 1 → ℓ = −1 + 0.9
    with torch.no_grad():
        assert float(sim(z[:1], z[:1])) == pytest.approx(-0.1, abs=1e-5)
        assert float(sim(z[:1], z[:1], delta=0.0)) == pytest.approx(-1.0, abs=1e-5)
    per_row = sim(z[:2], z[:2], delta=torch.tensor([0.0, -0.5]))
    torch.testing.assert_close(per_row, torch.tensor([-1.0, -0.5]), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="needs a constraint"):
        sim(z)
    with pytest.raises(ValueError, match="constraint must be"):
        sim(z, torch.zeros(3, 6))


def test_configs_validate_and_round_trip():
    for kind in ("classifier", "gp", "projector"):
        for preset in ("tiny", "quick", "paper"):
            cfg = config_for(kind, preset)
            assert type(cfg).from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert SmoothConfig.paper().hidden == (512, 512)
    assert (SmoothConfig().lambda_w, SmoothConfig().lambda_sign, SmoothConfig().lambda_gp,
            SmoothConfig().beta) == (0.1, 1.0, 10.0, 0.1)
    # the quick preset's flatter gradient target; tiny and paper keep §9.2's
    assert (SmoothConfig.quick().beta, SmoothConfig.quick().lambda_gp) == (0.03, 30.0)
    over = SmoothConfig.quick(beta=0.1)
    assert (over.beta, over.lambda_gp) == (0.1, 30.0)
    for cfg in (SmoothConfig.tiny(), SmoothConfig.paper()):
        assert (cfg.beta, cfg.lambda_gp) == (0.1, 10.0)
    assert ClassifierConfig().delta == 0.75
    with pytest.raises(ValueError, match="unknown ClassifierConfig key"):
        ClassifierConfig.from_dict({"dleta": 0.5})
    with pytest.raises(TypeError, match="unknown SmoothConfig field"):
        SmoothConfig.tiny(lamda_gp=1.0)
    with pytest.raises(ValueError, match="SmoothConfig.beta"):
        SmoothConfig(beta=-1.0)
    with pytest.raises(ValueError, match="hidden"):
        ClassifierConfig(hidden=(0,))
    with pytest.raises(ValueError, match="unknown margin kind"):
        config_for("svm")


def test_separable_synthetic_features_reach_f1_one():
    gen = torch.Generator().manual_seed(0)
    n, f = 600, 8
    failure = torch.rand(n, generator=gen) < 0.2  # failures are the minority
    centre = torch.zeros(f)
    centre[0] = 2.0
    feats = torch.randn(n, f, generator=gen) * 0.5 + torch.where(failure[:, None], -centre,
                                                                 centre)
    for cfg in (ClassifierConfig.tiny(steps=150), SmoothConfig.tiny(steps=150)):
        head = fit_mlp_margin(feats[:400], failure[:400].numpy(), cfg)
        m = trajectory_metrics(margin_values(head, feats[400:]), failure[400:].numpy(), [200])
        assert m["f1"] >= 0.99 and m["f1_failure"] >= 0.95, (cfg.kind, m)
    with pytest.raises(ValueError, match="no failed states"):
        fit_mlp_margin(feats, np.zeros(n, bool), ClassifierConfig.tiny())


def test_projector_learns_position_similarity_on_synthetic_features():
    """Held-out near pairs (< 0.3 m) end up similar, far pairs (> 1 m) dissimilar.

    (The MSE itself cannot reach 0: unit vectors have a mean pairwise cosine ≥ −1/(N − 1),
    while the target's mean over uniform pairs in the 3 m square is about −0.35.)
    """
    gen = torch.Generator().manual_seed(0)
    pos = torch.rand(2000, 2, generator=gen) * 3 - 1.5
    mix = torch.randn(2, 12, generator=gen)
    feats = torch.cat([pos @ mix, torch.randn(2000, 4, generator=gen)], 1)  # + nuisance dims
    margin = fit_projector(feats[:1000], pos[:1000].numpy(), ProjectorConfig.tiny(steps=200))
    with torch.no_grad():
        z = torch.nn.functional.normalize(margin.projector(feats[1000:]), dim=-1)
    sim, dist = z @ z.T, torch.cdist(pos[1000:], pos[1000:])
    near, far = sim[(dist < 0.3) & (dist > 0)], sim[dist > 1.0]
    assert near.mean() > 0.9 and far.mean() < 0.0
    assert (near[::20, None] > far[None, ::400]).float().mean() > 0.99  # AUC near vs far


# ---------------------------------------------------------------- encoding
def test_history_follows_the_dynamics():
    spec = benchmark_spec("dubins-gap")
    s = np.array([[0.2, -0.3, 0.7], [-1.0, 1.0, -2.5]])
    hist = benchmarks.get(spec).history(spec, s, 4)
    assert hist.shape == (2, 4, 3)
    np.testing.assert_allclose(hist[:, -1], s)
    for k in range(3):
        np.testing.assert_allclose(dynamics.step(spec, hist[:, k], np.zeros(2)), hist[:, k + 1],
                                   atol=1e-12)


def test_encode_states_matches_encoding_the_rendered_frame(wm):
    spec = benchmark_spec("dubins-gap", image_size=16)
    states = np.array([[0.1, 0.2, 0.3], [-0.8, 1.0, 2.0], [1.0, -1.0, -1.0]])
    one = encode_states(wm, spec, states, history=1)
    goal = (spec.goal_x, float(np.mean(spec.goal_y_range)))
    frames = render_batch(spec, states, np.repeat([goal], 3, 0), size=16)
    proprio = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], -1)
    torch.testing.assert_close(one, encode_observations(wm, frames, proprio))
    many = encode_states(wm, spec, states, history=4, batch=2)
    assert many.shape == (3, wm.feature_dim) and torch.isfinite(many).all()
    torch.testing.assert_close(many[1:], encode_states(wm, spec, states[1:], history=4))


def test_episode_features_do_not_depend_on_batching(world, wm):
    store = EpisodeStore.open(world / "store")
    eps = np.array([0, 3, 5, 7])
    a = episode_features(wm, store, eps, batch=4)
    b = episode_features(wm, store, eps, batch=1)
    torch.testing.assert_close(a.features, b.features)
    assert a.lengths.tolist() == [int(store.lengths[i]) for i in eps]
    assert len(a) == a.lengths.sum() == len(a.failure) == len(a.state)
    np.testing.assert_array_equal(a.failure, np.concatenate(
        [store.episode(int(i), ["failure"])["failure"] for i in eps]))


# ---------------------------------------------------------------- runs end to end
def test_train_save_load_gives_the_same_outputs(world, wm, runs):
    store = EpisodeStore.open(world / "store")
    held = DataSplit.of(len(store), wm.config.holdout_fraction).heldout
    data = episode_features(wm, store, held)
    for kind, (path, _) in runs.items():
        cfg = json.loads((path / "config.json").read_text())
        assert cfg["format"] == "latentshield.margin" and cfg["kind"] == kind
        assert cfg["world_model"]["run"] == str((world / "wm").resolve())
        assert (path / "model.safetensors").is_file()
        saved = json.loads((path / "metrics.json").read_text())
        for key in ("f1", "confusion", "smoothness_mean", "smoothness_std", "abs_margin_mean"):
            assert key in saved, (kind, key)
        assert set(saved["confusion"]) == {"tp", "fp", "tn", "fn"}
        assert sum(saved["confusion"].values()) == len(data)
        margin = load_margin(path)
        assert margin.kind == kind
        zc = data.features[:1] if margin.constraint_dim else None
        v = margin_values(margin, data.features, zc)
        assert v.shape == (len(data),) and np.abs(v).max() <= 1
        again = margin_values(load_margin(path), data.features, zc)
        np.testing.assert_array_equal(v, again)
    assert "pair_mse" in runs["projector"][1] and runs["projector"][1]["pair_mse"] >= 0
    assert (runs["classifier"][0] / "margin_slices.png").stat().st_size > 1000
    assert (runs["projector"][0] / "margin_slices.png").stat().st_size > 1000
    with pytest.raises(FileExistsError):
        train_margin(world / "wm", runs["gp"][0], SmoothConfig.tiny())


def test_metrics_use_held_out_episodes_of_the_training_store_only(tmp_path):
    held, which = eval_episodes(tmp_path / "a", tmp_path / "a", 40, 0.25)
    assert which == "heldout" and held.tolist() == list(range(30, 40))
    every, which = eval_episodes(tmp_path / "b", tmp_path / "a", 7, 0.25)
    assert which == "all" and every.tolist() == list(range(7))


def test_bad_margin_runs_give_clear_errors(tmp_path, runs):
    with pytest.raises(CheckpointError, match="not a margin run"):
        load_margin(tmp_path)
    cfg = json.loads((runs["gp"][0] / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**cfg, "format": "something.else"}))
    with pytest.raises(CheckpointError, match="format"):
        load_margin(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({**cfg, "kind": "svm"}))
    with pytest.raises(CheckpointError, match="unknown margin kind"):
        load_margin(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="weights file missing"):
        load_margin(tmp_path)


def test_calibration_on_held_out_frames(world, wm, runs):
    """One score per held-out frame (the unit), δ on all of them, recall over random splits.

    (Was pair-based: `recall_bound` used the number of positive pairs; now it uses the
    calibration frames of one split, and `recall` is the mean held-out frame recall.)
    """
    store = EpisodeStore.open(world / "store")
    held = DataSplit.of(len(store), wm.config.holdout_fraction).heldout
    margin = load_margin(runs["projector"][0])
    r = calibrate_projector(wm, margin, store, held, alpha=0.1, radius=0.8, frames=100,
                            splits=5, seed=3)
    assert r["unit"] == "frame" and r["splits"] == 5 and len(r["split_recalls"]) == 5
    assert r["n_units"] <= r["n_frames"] <= 200 < r["n_pairs"]  # a frame in many pairs: one unit
    assert r["n_calibration_frames"] + r["n_test_frames"] == r["n_units"]
    assert r["n_calibration_frames"] == r["n_units"] // 2 >= 9
    assert r["recall"] == r["recall_mean"] == pytest.approx(np.mean(r["split_recalls"]))
    assert 0 <= r["recall_p5"] <= r["recall"] <= 1 and 0 <= r["fpr"] <= 1
    assert 0 <= r["pair_recall"] <= 1 and math.isfinite(r["delta"])
    assert r["recall_bound"] == pytest.approx([0.9, 0.9 + 1 / (r["n_calibration_frames"] + 1)])
    assert calibrate_projector(wm, margin, store, held, alpha=0.1, radius=0.8, frames=100,
                               splits=5, seed=3) == r  # deterministic under the seed
    with pytest.raises(ValueError, match="splits must be"):
        calibrate_projector(wm, margin, store, held, alpha=0.1, radius=0.8, splits=0)
    with pytest.raises(ValueError, match=r"alpha must be in \(0, 1\)"):
        calibrate_projector(wm, margin, store, held, alpha=1.0, radius=0.8)
    with pytest.raises(ValueError, match="at least two held-out episodes"):
        calibrate_projector(wm, margin, store, held[:1], alpha=0.1, radius=0.8)
    with pytest.raises(ValueError, match="no positive calibration pairs"):
        calibrate_projector(wm, margin, store, held, alpha=0.1, radius=1e-6)
    with pytest.raises(ValueError, match="too small"):
        calibrate_projector(wm, margin, store, held, alpha=1e-6, radius=0.8)


# ---------------------------------------------------------------- constraint library
def test_constraint_library_round_trip_and_errors(tmp_path, wm):
    spec = benchmark_spec("dubins-anysafe", image_size=16)
    lib = ConstraintLibrary.for_world_model(wm)
    image = render(spec, np.array([0.0, 0.0, 0.0]))
    emb = lib.register("centre", image, delta=-0.85, proprio=np.array([1.0, 0.0]))
    lib.register("corner", render(spec, np.array([1.0, -1.0, 1.0])), delta=-0.8)
    torch.testing.assert_close(emb, encode_observations(wm, image, np.array([1.0, 0.0]))[0])
    assert lib.names == ["centre", "corner"] and lib.delta("centre") == -0.85
    lib.save(tmp_path / "lib")
    back = ConstraintLibrary.load(tmp_path / "lib")
    assert back.names == lib.names
    for name in lib.names:
        torch.testing.assert_close(back.embedding(name), lib.embedding(name))
        assert back.delta(name) == lib.delta(name)
        np.testing.assert_array_equal(back.get(name).image, lib.get(name).image)
    embs, deltas = back.stack()
    assert embs.shape == (2, wm.feature_dim) and deltas.tolist() == pytest.approx([-0.85, -0.8])
    sim = SimilarityMargin(FailureProjector(wm.feature_dim, 16, 4))
    assert sim(embs, embs, delta=deltas).shape == (2,)

    with pytest.raises(KeyError, match=r"unknown constraint 'nope'; registered: \['centre'"):
        back.get("nope")
    with pytest.raises(ValueError, match="no world model"):
        back.register("x", image)
    with pytest.raises(ValueError, match=r"\(16, 16, 3\).*got shape \(32, 32, 3\)"):
        lib.register("big", render(spec, np.zeros(3), size=32))
    with pytest.raises(ValueError, match="uint8"):
        lib.register("float", image.astype(np.float32))
    with pytest.raises(ValueError, match="got shape"):
        lib.register("batch", image[None])
    with pytest.raises(ValueError, match="already registered"):
        lib.register("centre", image)
    with pytest.raises(ValueError, match="delta"):
        lib.register("nan", image, delta=float("nan"))
    with pytest.raises(ValueError, match="not a constraint library"):
        ConstraintLibrary.load(tmp_path)


# ---------------------------------------------------------------- CLI and figures
def test_cli_train_margin_calibrate_and_plot(world, runs, tmp_path):
    cli = CliRunner()
    res = cli.invoke(train_margin_command, ["--wm", str(world / "wm"), "--kind", "gp",
                                            "--preset", "tiny", "--steps", "5", "--no-figure",
                                            "--data", str(world / "store"),
                                            "--out", str(tmp_path / "gp")])
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "gp" / "metrics.json").read_text())
    assert metrics["eval"]["episodes"] == "heldout" and "smoothness_mean" in metrics
    res = cli.invoke(train_margin_command, ["--wm", str(world / "wm"), "--kind", "gp",
                                            "--preset", "tiny", "--out", str(tmp_path / "gp")])
    assert res.exit_code != 0 and "already holds a run" in res.output

    proj = runs["projector"][0]
    args = ["--wm", str(world / "wm"), "--projector", str(proj), "--radius", "0.8"]
    res = cli.invoke(calibrate_command, [*args, "--alpha", "0.1", "--out", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    cal = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert {"delta", "n_pairs", "recall", "fpr", "recall_mean", "recall_p5", "splits",
            "unit"} <= set(cal) and math.isfinite(cal["delta"]) and cal["splits"] == 20
    res = cli.invoke(calibrate_command, [*args, "--alpha", "0.1", "--splits", "0", "--out",
                                         str(tmp_path / "s")])
    assert res.exit_code != 0 and "--splits" in res.output
    res = cli.invoke(calibrate_command, [*args, "--alpha", "1e-5", "--out", str(tmp_path / "d")])
    assert res.exit_code != 0 and "too small" in res.output
    res = cli.invoke(calibrate_command, ["--wm", str(world / "wm"), "--projector",
                                         str(runs["gp"][0]), "--out", str(tmp_path / "e")])
    assert res.exit_code != 0 and "kind projector" in res.output

    res = cli.invoke(plot_margins_command, [
        "--wm", str(world / "wm"), "--margin", str(runs["classifier"][0]), "--margin",
        str(runs["gp"][0]), "--margin", str(proj), "--grid", "7", "--constraint", "0,0",
        "--constraint", "0.5,-0.5", "--out", str(tmp_path / "fig.png")])
    assert res.exit_code == 0, res.output
    assert len(json.loads(res.output)["panels"]) == 4
    assert (tmp_path / "fig.png").stat().st_size > 1000
