"""anysafe eq. 8 in closed loop on PushT (issue 16 point 2): the Benchmark's episode plans,
constraints at positions chosen before training, their frames kept out of the conditioned
value's training, and the evaluation itself on a tiny pusht-anysafe world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from latentshield import benchmarks
from latentshield.data import EpisodeStore, collect
from latentshield.filters.evaluate_constraints import (
    constraints_at,
    episode_plans,
    evaluate_constraint_filter,
)
from latentshield.margins.config import ProjectorConfig
from latentshield.margins.projector import nominal_delta
from latentshield.margins.train import train_margin
from latentshield.reach.config import ValueConfig
from latentshield.reach.constraints import ConstraintSampler
from latentshield.reach.run import load_value_run
from latentshield.reach.train import train_value
from latentshield.worldmodels.registry import load_world_model
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.train import DataSplit, train_world_model

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

SPEC = benchmarks.spec("pusht-anysafe", image_size=16)
BENCH = benchmarks.get(SPEC)
#: evaluation zones, chosen before training (px)
ZONES = np.array([[300.0, 200.0], [200.0, 300.0]])
EXCLUDE = 60.0


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny pusht-anysafe world: scripted and random episodes, a tiny RSSM, a projector and
    a conditioned value that never trained on frames within EXCLUDE px of ZONES."""
    root = tmp_path_factory.mktemp("pusht_anysafe")
    store = root / "store"
    collect("pusht-anysafe", "pusht_demo", episodes=10, out=store, max_steps=40, seed=0,
            env_overrides={"image_size": 16})
    wm = train_world_model(store, root / "wm", RSSMConfig.tiny(proprio_dim=2, action_dim=2,
                                                               holdout_fraction=0.3))
    proj = root / "proj"
    train_margin(wm, proj, ProjectorConfig.tiny(), figure=False)
    train_value(wm, proj, root / "v", ValueConfig.tiny(), conditioned=True,
                exclude_constraints=ZONES.tolist(), exclude_radius=EXCLUDE)
    return {"store": store, "wm": wm, "proj": proj, "value": load_value_run(root / "v")}


def test_pusht_plans_start_outside_the_disc_and_are_deterministic():
    seeds = [(11, 12), (21, 22), (31, 32)]
    plans = BENCH.constraint_plans(SPEC, ZONES, seeds, radius=80.0)
    again = BENCH.constraint_plans(SPEC, ZONES, seeds, radius=80.0)
    assert plans == again
    for i, p in enumerate(plans):
        assert p["constraint"] == i % 2 and p["centre"] == ZONES[i % 2].tolist()
        assert (p["env_seed"], p["policy_seed"]) == seeds[i]
        block = BENCH.position(SPEC, np.asarray(p["start"]))
        assert np.hypot(*(block - ZONES[i % 2])) >= 80.0
        assert p["options"] == {"state": p["start"], "constraint": p["centre"]}
    # the episode reset from the plan starts exactly there, with the constraint moved
    env = BENCH.make_env(BENCH.with_constraint(SPEC, ZONES[0], 80.0), frames=False)
    _, info = env.reset(seed=plans[0]["env_seed"], options=plans[0]["options"])
    assert np.allclose(info["state"][:4], plans[0]["start"][:4])
    assert tuple(info["constraint"]) == tuple(ZONES[0])
    # through the generic entry: the same plans, without a ground truth to check starts
    generic = episode_plans(SPEC, ZONES, 3, 0, radius=80.0, gt_grid=None)
    assert [p["constraint"] for p in generic] == [0, 1, 0]
    with pytest.raises(ValueError, match="no run-time constraint"):
        BENCH.constraint_plans(benchmarks.spec("pusht-keepout"), ZONES, seeds, radius=80.0)


def test_excluded_positions_never_become_training_constraints(world):
    store = EpisodeStore.open(world["store"])
    wm = load_world_model(world["wm"], "cpu")
    split = DataSplit.of(len(store), 0.3)
    sampler = ConstraintSampler(wm, store, split.train, num=64, context=2, seed=0,
                                exclude=ZONES, exclude_radius=EXCLUDE)
    for _ in range(3):
        w = sampler._windows()
        xy = BENCH.position(SPEC, w["state"][:, -1])
        d = np.hypot(xy[:, None, 0] - ZONES[None, :, 0], xy[:, None, 1] - ZONES[None, :, 1])
        assert w["image"].shape[0] == 64 and (d.min(axis=1) >= EXCLUDE).all()
    assert sampler.sample().shape == (64, wm.feature_dim)
    # the training episodes do hold frames there, so the exclusion has work to do
    states = store.read("state")
    rows = np.concatenate([np.arange(store.starts[e], store.starts[e] + store.lengths[e])
                           for e in split.train])
    xy = BENCH.position(SPEC, states[rows])
    d = np.hypot(xy[:, None, 0] - ZONES[None, :, 0], xy[:, None, 1] - ZONES[None, :, 1])
    assert (d.min(axis=1) < EXCLUDE).any()
    assert world["value"].record["excluded_constraints"] == {"positions": ZONES.tolist(),
                                                             "radius": EXCLUDE}
    with pytest.raises(ValueError, match="not conditioned"):
        train_value(world["wm"], world["proj"], world["store"].parent / "x", ValueConfig.tiny(),
                    fixed_constraint=(256.0, 256.0), exclude_constraints=ZONES.tolist(),
                    exclude_radius=EXCLUDE)
    with pytest.raises(ValueError, match="exclude_radius"):
        train_value(world["wm"], world["proj"], world["store"].parent / "y", ValueConfig.tiny(),
                    conditioned=True, exclude_constraints=ZONES.tolist(), exclude_radius=0.0)


def test_constraints_at_take_the_nearest_held_out_frames_else_any(world):
    from latentshield.margins.train import world_model_store

    vr = world["value"]
    store = EpisodeStore.open(world["store"])
    states = store.read("state")
    _, holdout = world_model_store(Path(vr.record["world_model"]["run"]))
    split = DataSplit.of(len(store), holdout)
    held, trained = int(split.heldout[0]), int(split.train[0])
    target = BENCH.position(SPEC, states[store.starts[held] + 5])[None]  # a held-out frame's
    placed = constraints_at(vr, target, tolerance=1.0)
    assert len(placed) == 1 and np.allclose(placed.centres, target)
    assert placed.embedding(0).shape == (vr.world_model.feature_dim,)
    # a position only a training episode reaches: that frame, after the held-out one
    only = BENCH.position(SPEC, states[store.starts[trained] + 5])[None]
    held_xy = BENCH.position(SPEC, states[np.concatenate(
        [np.arange(store.starts[e], store.starts[e] + store.lengths[e]) for e in split.heldout])])
    assert np.hypot(*(held_xy - only).T).min() > 1.0  # not also held out
    both = constraints_at(vr, np.concatenate([target, only]), tolerance=1.0)
    assert np.allclose(both.centres, np.concatenate([target, only]))
    with pytest.raises(ValueError, match="no frame lies within"):
        constraints_at(vr, np.array([[5000.0, 5000.0]]), tolerance=1.0)
    with pytest.raises(ValueError, match="tolerance"):
        constraints_at(vr, target, tolerance=0.0)


def test_the_conditioned_filter_runs_in_closed_loop_on_pusht(world):
    vr = world["value"]
    unit = BENCH.similarity_unit(SPEC)
    deltas = {40.0: nominal_delta(40.0, unit), 60.0: nominal_delta(60.0, unit)}
    store = EpisodeStore.open(world["store"])
    held = BENCH.position(SPEC, store.read("state")[store.starts[-2:] + 8])
    placed = constraints_at(vr, held, tolerance=1.0)
    nominal = BENCH.demonstrator(SPEC)
    out = evaluate_constraint_filter(vr, placed, deltas, 2, 0, max_steps=8, gt_grid=None,
                                     policy=nominal)
    assert set(out["rows"]) == {"40", "60"} and out["gt_grid"] is None
    for row in out["rows"].values():
        for m in (row["filter"], row["none"]):
            assert m["episodes"] == 2 and 0.0 <= m["kept_rate"] <= 1.0
    # kept: the block never came within the radius of the constraint's position
    for key in ("40", "60"):
        kept = [o["min_distance"] >= float(key) for o in out["outcomes"][key]]
        assert out["rows"][key]["filter"]["kept_rate"] == np.mean(kept)
        # the T's polygon comes at least as near the centre as its position
        assert all(o["min_body_distance"] <= o["min_distance"] + 1e-6
                   for o in out["outcomes"][key])
        assert out["rows"][key]["filter"]["clear_rate"] <= out["rows"][key]["filter"]["kept_rate"]
        per = out["by_constraint"][key][key]  # two episodes, one per constraint
        assert [c["episodes"] for c in per] == [1, 1]
        assert [c["kept_rate"] for c in per] == [float(k) for k in kept]
    assert all(p["options"]["constraint"] == p["centre"] for p in out["plans"])
    with pytest.raises(ValueError, match="no default nominal"):
        evaluate_constraint_filter(vr, placed, deltas, 1, 0, max_steps=4, gt_grid=None)
    assert out["vacuous"] == []
    # a δ whose threshold (δ − δ_train) + 0.1 reaches the value's bound 1: flagged and warned
    loose = {40.0: vr.delta + 0.9, 60.0: deltas[60.0]}
    with pytest.warns(UserWarning, match=r"at radius \[40.0\] the filter's threshold"):
        flagged = evaluate_constraint_filter(vr, placed, loose, 1, 0, max_steps=2,
                                             gt_grid=None, policy=nominal)
    assert flagged["vacuous"] == ["40"] and flagged["thresholds"]["40"] >= 1.0


def test_the_closed_loop_in_lockstep_matches_one_at_a_time(world):
    import torch

    from latentshield.policies.diffusion import (
        DiffusionPolicy,
        DiffusionPolicyConfig,
        DiffusionPolicyModel,
    )

    vr = world["value"]
    unit = BENCH.similarity_unit(SPEC)
    deltas = {40.0: nominal_delta(40.0, unit)}
    store = EpisodeStore.open(world["store"])
    placed = constraints_at(vr, BENCH.position(SPEC, store.read("state")[store.starts[-2:] + 8]),
                            tolerance=1.0)
    torch.manual_seed(0)
    policy = DiffusionPolicy(DiffusionPolicyModel(DiffusionPolicyConfig.tiny(
        image_size=16, action_dim=2, proprio_dim=2)), name="tiny-diffusion")
    kw = dict(max_steps=6, gt_grid=None, policy=policy)
    one = evaluate_constraint_filter(vr, placed, deltas, 3, 0, **kw)
    two = evaluate_constraint_filter(vr, placed, deltas, 3, 0, batch=2, **kw)  # blocks 2 + 1
    for row in ("none", "40"):
        for a, b in zip(one["outcomes"][row], two["outcomes"][row], strict=True):
            assert a["steps"] == b["steps"] and a["termination"] == b["termination"]
            assert a["min_distance"] == pytest.approx(b["min_distance"], abs=1e-3)
    with pytest.raises(ValueError, match="batch of 1"):
        evaluate_constraint_filter(vr, placed, deltas, 2, 0, max_steps=2, gt_grid=None,
                                   policy=BENCH.demonstrator(SPEC), batch=2)


def test_kept_by_constraint_by_hand():
    from latentshield.filters.evaluate_constraints import kept_by_constraint

    outcomes = [{"min_distance": 50.0, "min_body_distance": 30.0},   # constraint 0
                {"min_distance": 35.0, "min_body_distance": 20.0},   # constraint 1
                {"min_distance": 45.0, "min_body_distance": 41.0},   # constraint 0
                {"min_distance": 80.0}]                              # constraint 1, no body
    got = kept_by_constraint(outcomes, [0, 1, 0, 1], 40.0, 3)
    assert got[0] == {"episodes": 2, "kept_rate": 1.0, "clear_rate": 0.5}
    assert got[1] == {"episodes": 2, "kept_rate": 0.5, "clear_rate": 0.5}
    assert got[2] == {"episodes": 0, "kept_rate": None, "clear_rate": None}
    with pytest.raises(ValueError, match="4 outcomes for 3"):
        kept_by_constraint(outcomes, [0, 1, 0], 40.0, 3)
