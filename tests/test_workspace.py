"""The workspace variant (``fail_outside_bounds``): margins by hand, env labels, the default
spec unchanged, ground truth at the arena's edge, relabelling stores and margin runs."""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from latentshield import benchmarks
from latentshield.benchmarks.dubins import DubinsSpec, dynamics
from latentshield.benchmarks.dubins.groundtruth import dubins_exits, dubins_grid
from latentshield.benchmarks.dubins.labels import state_labels, store_labels
from latentshield.commands.margins import train_margin_command
from latentshield.data import EpisodeStore
from latentshield.groundtruth import fixed_point, solve, solved_spec
from latentshield.margins import ClassifierConfig, ProjectorConfig
from latentshield.margins.train import train_margin
from latentshield.reach.evaluate import _spec_of, margin_label_spec

GAP = benchmarks.spec("dubins-gap")
WORKSPACE = benchmarks.spec("dubins-gap", fail_outside_bounds=True)

# dubins-gap's spec dict before the field existed (cache keys and run records depend on it).
GAP_JSON = (
    '{"format": "latentshield.dubins-spec", "name": "dubins-gap", "version": 1, '
    '"integrator": "rk4", "dt": 0.1, "speed": 1.0, "max_turn_rate": 2.0, '
    '"bounds": [-1.5, 1.5], "obstacles": [{"cx": 0.25, "cy": 0.65, "r": 0.5}, '
    '{"cx": 0.25, "cy": -0.65, "r": 0.5}], "show_obstacles": true, "constraint": null, '
    '"constraint_radius": 0.5, "goal_x": 1.3, "goal_y_range": [-0.6, 0.6], '
    '"goal_radius": 0.1, "init_x": [-1.5, 1.5], "init_y": [-1.5, 1.5], '
    '"init_theta": [-3.141592653589793, 3.141592653589793], "max_steps": 100, '
    '"terminate_on_failure": false, "image_size": 64, "car_length": 0.36, "car_width": 0.24}'
)


# ---------------------------------------------------------------- spec
def test_default_spec_dict_is_unchanged_and_old_dicts_load():
    assert json.dumps(GAP.to_dict()) == GAP_JSON
    assert "fail_outside_bounds" not in benchmarks.spec("dubins-anysafe").to_dict()
    old = DubinsSpec.from_dict(json.loads(GAP_JSON))
    assert old == GAP and not old.fail_outside_bounds
    d = WORKSPACE.to_dict()
    assert d["fail_outside_bounds"] is True
    assert {k: v for k, v in d.items() if k != "fail_outside_bounds"} == GAP.to_dict()
    assert DubinsSpec.from_dict(json.loads(json.dumps(d))) == WORKSPACE


def test_option_via_overrides_registry_and_validation():
    assert WORKSPACE.fail_outside_bounds and WORKSPACE.name == "dubins-gap"
    assert GAP.replace(fail_outside_bounds=True) == WORKSPACE
    named = benchmarks.spec("dubins-gap-workspace")
    assert named == GAP.replace(name="dubins-gap-workspace", fail_outside_bounds=True)
    env = benchmarks.make("dubins-gap", fail_outside_bounds=True)
    assert env.unwrapped.spec_ == WORKSPACE
    with pytest.raises(ValueError, match="fail_outside_bounds must be a bool"):
        benchmarks.spec("dubins-gap", fail_outside_bounds=1)
    bare = GAP.replace(obstacles=())
    assert not bare.has_failure_set and bare.replace(fail_outside_bounds=True).has_failure_set


# ---------------------------------------------------------------- margins by hand
# dubins-gap: bounds [-1.5, 1.5]², discs (0.25, ±0.65) r 0.5.
HAND = [
    # (x, y), default margin (disc distance), workspace margin
    ((1.4, 0.0), math.hypot(1.15, 0.65) - 0.5, 0.1),      # inside, 0.1 from the east wall
    ((1.6, 0.2), math.hypot(1.35, 0.45) - 0.5, -0.1),     # outside, 0.1 beyond it
    ((1.7, -1.6), math.hypot(1.45, 0.95) - 0.5, -0.2),    # beyond a corner: larger excess
    ((0.25, 0.0), 0.15, 0.15),                            # in the gap: the discs are nearer
    ((0.25, 1.2), 0.05, 0.05),                            # disc 0.05 away, wall 0.3
    ((0.25, 1.45), 0.3, 0.05),                            # disc 0.3 away, wall 0.05
    ((0.25, 0.5), -0.35, -0.35),                          # inside a disc
]


def test_margins_by_hand_numpy_and_torch():
    xy = np.array([p for p, _, _ in HAND])
    states = np.concatenate([xy, np.full((len(HAND), 1), 0.3)], 1)
    want_default = np.array([d for _, d, _ in HAND])
    want_ws = np.array([w for _, _, w in HAND])
    np.testing.assert_allclose(dynamics.margin(GAP, states), want_default, atol=1e-12)
    np.testing.assert_allclose(dynamics.margin(WORKSPACE, states), want_ws, atol=1e-12)
    for dtype in (torch.float32, torch.float64):
        t = torch.tensor(states, dtype=dtype)
        out = dynamics.margin(WORKSPACE, t)
        assert out.dtype == dtype and out.shape == (len(HAND),)
        np.testing.assert_allclose(out.numpy(), want_ws, atol=1e-6)
    # a single state (3,) and a batch (2, N, 3)
    assert float(dynamics.margin(WORKSPACE, states[0])) == pytest.approx(0.1)
    assert dynamics.margin(WORKSPACE, np.stack([states, states])).shape == (2, len(HAND))
    # no failure discs: the arena alone
    bare = GAP.replace(obstacles=(), fail_outside_bounds=True)
    np.testing.assert_allclose(dynamics.margin(bare, states[:3]), [0.1, -0.1, -0.2], atol=1e-12)
    assert np.isinf(dynamics.margin(bare.replace(fail_outside_bounds=False), states[:1])).all()
    np.testing.assert_allclose(dynamics.bounds_margin(xy[:2], (-1.5, 1.5)), [0.1, -0.1],
                               atol=1e-12)


def test_env_labels_leaving_the_arena_as_failure():
    start = np.array([1.45, 0.0, 0.0])  # 0.05 from the east wall, heading east
    for name, overrides, failed in (("dubins-gap", {}, False),
                                    ("dubins-gap", {"fail_outside_bounds": True}, True),
                                    ("dubins-gap-workspace", {}, True)):
        env = benchmarks.make(name, **overrides)
        _, info = env.reset(seed=0, options={"state": start})
        assert not info["failure"] and info["margin"] > 0
        _, reward, terminated, _, info = env.step(np.array([0.0], np.float32))
        assert info["out_of_bounds"] and terminated
        assert info["failure"] is failed and (info["margin"] < 0) is failed
        assert reward == (-1.0 if failed else 0.0)
        if failed:
            assert info["margin"] == pytest.approx(1.5 - info["state"][0])


# ---------------------------------------------------------------- ground truth
def test_fixed_point_exits_by_hand():
    # Two states, one action: state 0 moves to state 1, state 1 stays (or exits at value -1).
    ell = torch.tensor([1.0, 2.0], dtype=torch.float64)
    idx = torch.tensor([[[1], [1]]])
    w = torch.ones(1, 2, 1, dtype=torch.float64)
    v, _, _ = fixed_point(ell, idx, w, 1.0)
    assert v.tolist() == [1.0, 2.0]
    exits = (torch.tensor([[False, True]]), torch.tensor([[0.0, -1.0]], dtype=torch.float64))
    v, _, _ = fixed_point(ell, idx, w, 1.0, exits=exits)
    assert v.tolist() == [-1.0, -1.0]
    # γ = 0.5: V1 = 0.5·2 + 0.5·min(2, -1) = 0.5; V0 = 0.5·1 + 0.5·min(1, 0.5) = 0.75
    v, _, _ = fixed_point(ell, idx, w, 0.5, tol=1e-12, exits=exits)
    assert v.tolist() == pytest.approx([0.75, 0.5])
    with pytest.raises(ValueError, match="exits must be"):
        fixed_point(ell, idx, w, 1.0, exits=(exits[0][:, :1], exits[1]))
    with pytest.raises(ValueError, match="bool"):
        fixed_point(ell, idx, w, 1.0, exits=(exits[0].double(), exits[1]))


def test_default_solution_is_unchanged():
    # Pinned from the solver before the workspace option existed.
    vf = solve(GAP, n=11, n_theta=8, gamma=0.9, dtype=torch.float64, tol=1e-10)
    assert vf.iterations == 51 and vf.spec == json.loads(GAP_JSON)
    assert float(vf.V.sum()) == pytest.approx(430.8912926876514, rel=1e-12)
    pinned = {(0, 0, 0): 1.445507645834372, (10, 5, 0): 0.5408971771649693,
              (5, 5, 4): 0.1630450338551614, (2, 8, 3): 0.5137116206347098,
              (10, 10, 7): 0.8851841677347979, (3, 5, 2): 0.49505518838306634}
    for node, value in pinned.items():
        assert float(vf.V[node]) == pytest.approx(value, rel=1e-12), node


def test_ground_truth_fails_states_that_must_leave_the_arena():
    q = torch.tensor([[1.45, 0.0, 0.0],        # at the east wall heading out
                      [1.45, 0.0, math.pi],    # same place heading in
                      [-0.9, 0.0, math.pi / 2]], dtype=torch.float64)
    default = solve(GAP, n=21, n_theta=16, gamma=0.9, dtype=torch.float64)
    ws = solve(WORKSPACE, n=21, n_theta=16, gamma=0.9, dtype=torch.float64)
    vd, vw = default.query(q), ws.query(q)
    assert (vd > 0).all()
    assert vw[0] < 0 and vw[1] > 0 and vw[2] > 0
    assert solved_spec(ws) == WORKSPACE
    # V ≤ ℓ, and the workspace's unsafe set contains the default's
    ell = dynamics.margin(WORKSPACE, ws.grid.states()).reshape(ws.grid.shape)
    assert bool((ws.V <= ell + 1e-9).all())
    assert bool(((default.V < 0) <= (ws.V < 0)).all())
    # exits: a node on the east wall heading east leaves; its exit value is its margin there
    grid = dubins_grid(WORKSPACE, 5, 4)  # x = -1.5, -0.75, 0, 0.75, 1.5; θ_2 = 0
    mask, value = dubins_exits(WORKSPACE, grid, torch.tensor([0.0]), dtype=torch.float64)
    node = (4 * 5 + 2) * 4 + 2  # (x = 1.5, y = 0, θ = 0)
    assert bool(mask[0, node]) and float(value[0, node]) == pytest.approx(-0.1)
    assert not bool(mask[0, (2 * 5 + 2) * 4 + 2])  # the centre does not leave


# ---------------------------------------------------------------- relabelling stored data
@pytest.fixture(scope="module")
def store_path(gap16_store):
    """A tiny default dubins-gap store (16² images) collected with random actions: the
    session's (conftest), read only."""
    return gap16_store


def test_relabelling_a_store(store_path):
    store = EpisodeStore.open(store_path)
    states = store.read("state")
    own = store_labels(store, GAP)
    np.testing.assert_array_equal(own.failure, store.read("failure"))
    np.testing.assert_array_equal(own.margin, store.read("margin"))
    ws = store_labels(store, WORKSPACE)
    outside = ~dynamics.in_bounds(GAP, states)
    assert outside.any(), "the fixture should hold episodes that leave the arena"
    np.testing.assert_array_equal(ws.failure, store.read("failure") | outside)
    assert ws.failure.sum() > own.failure.sum()
    np.testing.assert_allclose(
        ws.margin, np.minimum(store.read("margin"), dynamics.bounds_margin(states, GAP.bounds)),
        atol=1e-6)
    # per episode, in the order asked
    sub = store_labels(store, WORKSPACE, [3, 1])
    want = np.concatenate([state_labels(WORKSPACE, store.episode(i, ["state"])["state"]).failure
                           for i in (3, 1)])
    np.testing.assert_array_equal(sub.failure, want)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        state_labels(WORKSPACE, states[:, :2])


@pytest.fixture(scope="module")
def wm_run(gap16_wm):
    """The tiny world model on `store_path`: the session's (conftest), read only."""
    return gap16_wm


def test_train_margin_with_workspace_labels(store_path, wm_run, tmp_path):
    cfg = ClassifierConfig.tiny(steps=5)
    metrics = train_margin(wm_run, tmp_path / "m", cfg, label_spec=WORKSPACE, figure=False)
    assert metrics["label_spec"] == WORKSPACE.to_dict()
    run_cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    assert run_cfg["data"]["label_spec"] == WORKSPACE.to_dict()
    assert run_cfg["data"]["spec"] == json.loads(json.dumps(GAP.replace(image_size=16,
                                                                        max_steps=20).to_dict()))
    assert run_cfg["data"]["failure_fraction"] > run_cfg["data"]["stored_failure_fraction"]
    # the default path records no label spec
    plain = train_margin(wm_run, tmp_path / "p", cfg, figure=False)
    assert "label_spec" not in plain
    plain_cfg = json.loads((tmp_path / "p" / "config.json").read_text())
    assert "label_spec" not in plain_cfg["data"]
    with pytest.raises(ValueError, match="projector"):
        train_margin(wm_run, tmp_path / "q", ProjectorConfig.tiny(), label_spec=WORKSPACE)
    with pytest.raises(TypeError, match="DubinsSpec"):
        train_margin(wm_run, tmp_path / "q", cfg, label_spec=WORKSPACE.to_dict())

    # a value run trained on that margin is evaluated against the workspace ground truth
    vr = SimpleNamespace(path=tmp_path / "v", spec=GAP.to_dict(),
                         record={"margin": {"run": str((tmp_path / "m").resolve())}})
    assert margin_label_spec(vr) == WORKSPACE.to_dict() and _spec_of(vr) == WORKSPACE
    vr.record["margin"]["run"] = str(tmp_path / "p")
    assert margin_label_spec(vr) is None and _spec_of(vr) == GAP

    # the CLI flag builds the label spec from the training store's spec
    res = CliRunner().invoke(train_margin_command, [
        "--wm", str(wm_run), "--kind", "classifier", "--preset", "tiny", "--steps", "5",
        "--no-figure", "--fail-outside-bounds", "--out", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    got = json.loads((tmp_path / "c" / "metrics.json").read_text())["label_spec"]
    assert got == GAP.replace(image_size=16, max_steps=20, fail_outside_bounds=True).to_dict()
