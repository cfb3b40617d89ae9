"""The PushT keep-out benchmarks (issue 16 points 1-3): specs, geometry, env, frames, the
`Benchmark`, the demonstrator and collection. Tests that need gym-pusht skip without it."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from latentshield import benchmarks
from latentshield.benchmarks.pusht import PushTSpec, geometry
from latentshield.benchmarks.pusht.demonstrator import PushTDemoConfig

IDS = {"pusht-keepout": "latentshield/PushTKeepout-v0",
       "pusht-anysafe": "latentshield/PushTAnysafe-v0"}
ZONE = (340.0, 170.0, 40.0)  # the default zone / constraint disc (cx, cy, r)


@pytest.fixture(scope="module")
def pusht():
    """gym-pusht's module, or a skip where it is not installed."""
    pytest.importorskip("gym_pusht")
    from latentshield.benchmarks.pusht import sim

    return sim.pusht_module()


def _state(agent=(20.0, 20.0), block=(100.0, 300.0), theta=0.0) -> np.ndarray:
    return np.array([*agent, *block, theta], dtype=np.float64)


# ---------------------------------------------------------------- specs and registry
@pytest.mark.parametrize("name", sorted(IDS))
def test_spec_is_frozen_versioned_and_json_round_trips(name):
    spec = benchmarks.spec(name)
    assert spec.version == 1 and spec.name == name
    with pytest.raises(AttributeError):
        spec.zone_radius = 1.0  # type: ignore[misc]
    text = json.dumps(spec.to_dict())
    assert json.loads(text)["format"] == "latentshield.pusht-spec"
    back = benchmarks.spec_from_dict(json.loads(text))
    assert back == spec and hash(back) == hash(spec) and isinstance(back, PushTSpec)
    # a renamed spec is still read by its format
    assert benchmarks.spec_from_dict(spec.replace(name="renamed").to_dict()).name == "renamed"


def test_spec_checks_and_the_two_benchmarks():
    keepout, anysafe = benchmarks.spec("pusht-keepout"), benchmarks.spec("pusht-anysafe")
    assert keepout.zone == ZONE[:2] and keepout.constraint is None
    assert anysafe.zone is None and anysafe.constraint == ZONE[:2]
    assert keepout.failure_discs == anysafe.failure_discs == (ZONE,)
    assert keepout.goal == (256.0, 256.0, math.pi / 4) and keepout.success == "position"
    with pytest.raises(TypeError, match="unknown PushTSpec field.*'zone_radus'"):
        benchmarks.spec("pusht-keepout", zone_radus=3)
    with pytest.raises(ValueError, match="success"):
        benchmarks.spec("pusht-keepout", success="orientation")
    with pytest.raises(ValueError, match="low ≤ high"):
        benchmarks.spec("pusht-keepout", init_block_x=(300, 200))
    with pytest.raises(ValueError, match="not a PushT spec"):
        PushTSpec.from_dict({"format": "latentshield.dubins-spec"})
    # --constraint on the command line overrides the anysafe constraint
    assert benchmarks.spec("pusht-anysafe", constraint=[100, 200]).constraint == (100.0, 200.0)


def test_registry_names_ids_and_benchmark():
    assert set(IDS) <= set(benchmarks.names())
    assert {n: benchmarks.gym_id(n) for n in IDS} == IDS
    bench = benchmarks.get("pusht-keepout")
    assert isinstance(bench, benchmarks.Benchmark)
    assert bench is benchmarks.get(benchmarks.spec("pusht-anysafe"))
    assert bench is benchmarks.get({"name": "renamed", "format": "latentshield.pusht-spec"})
    assert bench.state_names == ("agent_x", "agent_y", "block_x", "block_y", "block_angle")


def test_importing_latentshield_needs_no_gym_pusht():
    code = ("import sys\n"
            "for m in ('gym_pusht', 'pygame', 'pymunk', 'shapely', 'cv2'): sys.modules[m] = None\n"
            "import latentshield.cli\n"
            "from latentshield import benchmarks\n"
            "import numpy as np\n"
            "s = benchmarks.spec('pusht-keepout')\n"
            "print(float(benchmarks.get(s).margin(s, np.array([0, 0, 200, 160, 0.0]))))\n"
            "try:\n"
            "    benchmarks.make('pusht-keepout')\n"
            "except ImportError as err:\n"
            "    print(err)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.splitlines()[0] == "40.0"
    assert "pip install 'latentshield[pusht]'" in out


# ---------------------------------------------------------------- geometry and margin
def test_margin_by_hand():
    spec = benchmarks.spec("pusht-keepout")  # zone (340, 170), r 40
    bench = benchmarks.get(spec)
    states = np.array([
        # θ = 0: the bar spans x ∈ [bx − 60, bx + 60], y ∈ [by, by + 30]
        _state(block=(200.0, 160.0)),   # bar's right edge at x 260, 80 from the centre: 40
        _state(block=(240.0, 160.0)),   # the edge at 300: touching, 0
        _state(block=(250.0, 160.0)),   # the edge at 310: 10 deep, −10
        # the centre inside the bar above the stem: 20 to the bar's top, 18.03 to the stem's
        # corner (325, 180); the junction is no edge
        _state(block=(340.0, 150.0)),
        # θ = π/2: the stem spans x ∈ [280, 370], y ∈ [155, 185]; the centre 15 inside
        _state(block=(400.0, 170.0), theta=math.pi / 2),
        _state(block=(100.0, 400.0)),   # far: the bar corner (160, 400) is 292.06 away
    ])
    want = [40.0, 0.0, -10.0, -math.hypot(15, 10) - 40, -15.0 - 40, math.hypot(180, 230) - 40]
    np.testing.assert_allclose(bench.margin(spec, states), want, atol=1e-9)
    np.testing.assert_array_equal(benchmarks.failed(bench, spec, states),
                                  [False, False, True, True, True, False])
    # batched over any leading shape; no failure disc is +inf
    assert bench.margin(spec, states.reshape(2, 3, 5)).shape == (2, 3)
    assert np.isinf(bench.margin(spec.replace(zone=None), states)).all()


def test_signed_distance_matches_shapely_on_pymunk_polygons(pusht):
    import shapely
    from shapely.geometry import Point, Polygon

    env = pusht.PushTEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        s = np.r_[rng.uniform(50, 450, 2), rng.uniform(100, 400, 2), rng.uniform(-7, 7)]
        env.block.angle, env.block.position = s[4], tuple(s[2:4])
        parts = [Polygon([env.block.local_to_world(v) for v in shape.get_vertices()])
                 for shape in env.block.shapes]
        t = Polygon(geometry.t_polygon(s))
        assert t.symmetric_difference(shapely.union_all(parts)).area < 1e-6
        points = rng.uniform(0, 512, (30, 2))
        want = [(-1 if t.contains(Point(p)) else 1) * t.exterior.distance(Point(p))
                for p in points]
        np.testing.assert_allclose(geometry.t_signed_distance(s, points), want, atol=1e-9)


# ---------------------------------------------------------------- the env
@pytest.mark.parametrize("name", sorted(IDS))
def test_check_env_passes(pusht, name):
    for env in (benchmarks.make(name, image_size=16), gym.make(IDS[name], image_size=16)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        assert not [w for w in caught if "not equivalent" in str(w.message)
                    or "determin" in str(w.message).lower()]
    assert gym.make(IDS[name]).spec.id == IDS[name]


def test_observation_info_and_gym_pusht_agree(pusht):
    env = benchmarks.make("pusht-keepout", image_size=32)
    obs, info = env.reset(seed=3)
    assert obs["image"].shape == (32, 32, 3) and obs["image"].dtype == np.uint8
    assert obs["proprio"].dtype == np.float32
    np.testing.assert_allclose(obs["proprio"], info["state"][:2] / 256 - 1, atol=1e-6)
    for _ in range(5):
        obs, reward, _, _, info = env.step(np.array([0.3, -0.2], np.float32))
    inner = env.unwrapped._sim
    np.testing.assert_allclose(info["state"], inner.get_obs(), atol=1e-12)  # gym-pusht's state
    assert info["coverage"] == pytest.approx(inner._get_coverage(), abs=1e-9)
    assert info["cost"] == float(info["failure"]) and isinstance(info["cost"], float)
    assert info["margin"] == pytest.approx(geometry.disc_margin(info["state"], (ZONE,)))
    assert info["failure_discs"] == (ZONE,) and info["constraint"] is None
    np.testing.assert_array_equal(info["goal"], [256.0, 256.0])
    assert not info["out_of_bounds"] and isinstance(info["goal_reached"], bool)
    # the action is the agent's target: 256 · (a + 1) px
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([0.5, -0.5], np.float32))
    np.testing.assert_allclose(info["state"][:2], [384.0, 128.0], atol=1.0)


def test_actions_outside_the_box_are_refused(pusht):
    env = benchmarks.make("pusht-keepout", image_size=16)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="outside"):
        env.step(np.array([1.2, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.array([0.1]))
    with pytest.raises(TypeError):
        env.step("left")
    with pytest.raises(TypeError):
        env.step(np.array([True, False]))
    env.step(np.array([1.0, -1.0]))  # the bounds themselves are fine


def test_determinism_under_a_seed(pusht):
    def run():
        env = benchmarks.make("pusht-keepout", image_size=16)
        obs, info = env.reset(seed=7)
        out = [(obs["image"].copy(), info["state"].copy())]
        rng = np.random.default_rng(1)
        for _ in range(10):
            obs, _, _, _, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            out.append((obs["image"].copy(), info["state"].copy()))
        return out

    for (ia, sa), (ib, sb) in zip(run(), run(), strict=True):
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(sa, sb)
    a, _ = benchmarks.make("pusht-keepout").reset(seed=1)
    b, _ = benchmarks.make("pusht-keepout").reset(seed=2)
    assert not np.array_equal(a["image"], b["image"])


def test_starts_are_valid_and_reset_options(pusht):
    env = benchmarks.make("pusht-anysafe", image_size=16)
    for seed in range(10):
        _, info = env.reset(seed=seed)
        s = info["state"]
        assert info["margin"] >= 0 and not info["goal_reached"]
        assert geometry.t_signed_distance(s, s[:2]) > geometry.AGENT_RADIUS
        assert np.all((geometry.t_polygon(s) >= 7) & (geometry.t_polygon(s) <= 504))
    placed = [100.0, 50.0, 200.0, 160.0, 1.0]
    _, info = env.reset(options={"state": placed})
    np.testing.assert_allclose(info["state"], placed, atol=1e-12)
    # the constraint moves per episode (never drawn), the goal too (drawn)
    _, info = env.reset(options={"state": [20, 20, 100, 100, 0.0], "constraint": (100, 140)})
    assert info["failure"] and info["failure_discs"] == ((100.0, 140.0, 40.0),)
    _, info = env.reset(options={"state": [20, 20, 100, 100, 0.0], "goal": (100, 110)})
    assert not info["failure"] and info["goal_reached"]
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"stat": placed})
    with pytest.raises(ValueError, match="5 finite numbers"):
        env.reset(options={"state": [1, 2, 3]})
    with pytest.raises(ValueError, match="run-time constraint"):
        benchmarks.make("pusht-keepout", image_size=16).reset(options={"constraint": (1, 2)})


def test_success_position_and_coverage(pusht):
    at_goal = np.array([[20.0, 20.0, 256.0, 256.0, math.pi / 4]])
    near = at_goal + [0, 0, 10.0, 0, 1.0]  # 10 px off, turned by 1 rad
    for success, want in (("position", [True, True]), ("coverage", [True, False])):
        spec = benchmarks.spec("pusht-keepout", success=success)
        got = benchmarks.get(spec).reached(spec, np.concatenate([at_goal, near]), (256, 256))
        np.testing.assert_array_equal(got, want)
    env = benchmarks.make("pusht-keepout", image_size=16, success="coverage")
    _, info = env.reset(options={"state": [20, 20, 256, 255, math.pi / 4]})
    assert 0.95 < info["coverage"] < 1 and info["goal_reached"]  # 1 px off the goal


# ---------------------------------------------------------------- frames
def test_the_zone_is_drawn_on_keepout_only(pusht):
    keepout, anysafe = benchmarks.spec("pusht-keepout"), benchmarks.spec("pusht-anysafe")
    bench = benchmarks.get(keepout)
    state = _state(agent=(60.0, 450.0), block=(150.0, 380.0))  # far from the zone
    a, b = bench.render(keepout, state[None])[0], bench.render(anysafe, state[None])[0]
    col, row = int(340 / 8), int(170 / 8)  # the zone's centre at 64²
    assert tuple(a[row, col]) == (235, 110, 100)  # ZONE_COLOR
    assert tuple(b[row, col]) == (255, 255, 255)  # the bare table
    ys, xs = np.nonzero((a != b).any(-1))
    assert np.hypot(xs + 0.5 - 340 / 8, ys + 0.5 - 170 / 8).max() <= 40 / 8 + 1
    # the env draws what render draws
    env = benchmarks.make("pusht-keepout")
    obs, _ = env.reset(options={"state": state})
    np.testing.assert_array_equal(obs["image"], a)
    assert env.unwrapped.render() is None


def test_frames_are_gym_pusht_s_drawing(pusht):
    """At 512² and without a zone, a frame is gym-pusht's own canvas (before its resize)."""
    spec = benchmarks.spec("pusht-anysafe")
    env = pusht.PushTEnv()
    env.reset(seed=0)
    from latentshield.benchmarks.pusht import sim

    state = _state(agent=(400.0, 420.0), block=(200.0, 160.0), theta=0.6)
    sim.place(env, state)
    want = np.transpose(np.array(pusht.pygame.surfarray.pixels3d(env._draw())), (1, 0, 2))
    got = benchmarks.get(spec).render(spec, state[None], size=512)[0]
    np.testing.assert_array_equal(got, want)


# ---------------------------------------------------------------- the Benchmark
def test_geometry_members_and_the_ones_a_contact_system_lacks():
    spec = benchmarks.spec("pusht-anysafe")
    bench = benchmarks.get(spec)
    xy = np.array([[200.0, 160.0], [300.0, 400.0]])
    states = bench.states_at(spec, xy, np.array([0.0, math.pi / 2]))
    np.testing.assert_array_equal(bench.position(spec, states), xy)
    np.testing.assert_allclose(states[:, :2], [[200.0, 145.0], [315.0, 400.0]], atol=1e-12)
    # the agent rests against the bar, outside the T
    np.testing.assert_allclose(geometry.t_signed_distance(states, states[:, :2]), 15.0)
    assert bench.history(spec, states, 3).shape == (2, 3, 5)
    np.testing.assert_array_equal(bench.history(spec, states, 3)[:, 0], states)
    np.testing.assert_allclose(bench.proprio(spec, states)[0], [200 / 256 - 1, 145 / 256 - 1],
                               atol=1e-6)
    assert bench.workspace(spec) == (0.0, 512.0) and bench.action_scale(spec) == 256.0
    assert bench.in_bounds(spec, states).all()
    np.testing.assert_array_equal(bench.default_goal(spec), [256.0, 256.0])
    moved = bench.with_constraint(spec, (100, 120), 30)
    assert bench.constraint_centre(moved) == (100.0, 120.0)
    assert bench.constraint_radius(moved) == 30.0
    assert bench.failure_discs(moved) == ((100.0, 120.0, 30.0),)
    assert bench.constraint_centre(benchmarks.spec("pusht-keepout")) is None
    for op, args in (("step", (states, np.zeros((2, 2)))), ("solve", ()), ("solve_hj", ())):
        with pytest.raises(NotImplementedError, match="contact"):
            getattr(bench, op)(spec, *args)


def test_probe_targets_by_hand():
    spec = benchmarks.spec("pusht-keepout")
    states = np.array([[10.0, 20.0, 300.0, 400.0, math.pi / 2]])
    got = benchmarks.get(spec).probe_targets(spec, states)
    assert list(got) == ["agent_x", "agent_y", "block_x", "block_y", "block_cos", "block_sin"]
    np.testing.assert_allclose(np.stack(list(got.values()), -1),
                               [[10.0, 20.0, 300.0, 400.0, 0.0, 1.0]], atol=1e-12)
    dubins = benchmarks.spec("dubins-gap")
    got = benchmarks.get(dubins).probe_targets(dubins, np.array([[0.5, -0.25, math.pi]]))
    assert list(got) == ["x", "y", "cos", "sin"]
    np.testing.assert_allclose(np.stack(list(got.values()), -1), [[0.5, -0.25, -1.0, 0.0]],
                               atol=1e-12)
    with pytest.raises(TypeError, match="DubinsSpec"):
        benchmarks.get(dubins).probe_targets(spec, states)


def test_ood_start_spans_the_table_and_resets(pusht):
    from latentshield.policies.diffusion import ood_start

    ood = ood_start("pusht-keepout")
    assert ood["init_block_x"] == (70.0, 442.0) and ood["init_agent_y"] == (20.0, 492.0)
    assert ood["init_block_angle"] == (-math.pi, math.pi)
    env = benchmarks.make("pusht-keepout", image_size=16, **ood)
    blocks = []
    for seed in range(20):
        _, info = env.reset(seed=seed)
        blocks.append(info["state"][2:4])
    blocks = np.array(blocks)
    assert blocks.min() >= 70.0 and blocks.max() <= 442.0
    assert blocks[:, 0].min() < 100.0 or blocks[:, 0].max() > 400.0  # outside the task's box
    dubins = benchmarks.spec("dubins-gap")
    assert benchmarks.get(dubins).ood_start(dubins) == {
        "init_x": (-1.5, 1.5), "init_y": (-1.5, 1.5), "init_theta": (-math.pi, math.pi)}


def test_world_model_probe_names_come_from_the_store_s_benchmark(pusht, tmp_path):
    from latentshield.data import EpisodeStore, collect
    from latentshield.worldmodels.evaluate import probe_targets

    collect("pusht-keepout", "random", episodes=1, out=tmp_path / "s",
            env_overrides={"image_size": 16, "max_steps": 4})
    with EpisodeStore.open(tmp_path / "s") as store:
        states = store.episode(0, ["state"])["state"]
        got = probe_targets(store, states)
        assert list(got)[:2] == ["agent_x", "agent_y"]
        np.testing.assert_array_equal(got["block_x"], states[:, 2])
    from latentshield.demo.stages.training import _state_aux  # the research option's target

    assert _state_aux(tmp_path / "s") == {"aux_key": "state", "aux_dim": 5,
                                          "aux_angle_dims": (4,)}


def test_draw_workspace_and_goal():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name in IDS:
        spec = benchmarks.spec(name)
        fig, ax = plt.subplots()
        benchmarks.get(spec).draw_workspace(ax, spec)
        benchmarks.get(spec).draw_goal(ax, spec, np.array([200.0, 300.0]))
        assert ax.get_ylim()[0] > ax.get_ylim()[1]  # y down, as in the frames
        assert len(ax.patches) >= 4
        plt.close(fig)


# ---------------------------------------------------------------- the demonstrator
def _demos(careless: float, seeds: range) -> tuple[int, int]:
    spec = benchmarks.spec("pusht-keepout", image_size=16)
    bench = benchmarks.get(spec)
    env = bench.make_env(spec, frames=False)
    policy = bench.demonstrator(spec, config=PushTDemoConfig(careless_fraction=careless))
    reached = violated = 0
    for i in seeds:
        obs, info = env.reset(seed=i)
        policy.reset(10_000 + i)
        failed, done = False, False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs, info))
            failed |= info["failure"]
            done = terminated or truncated
        reached += info["goal_reached"]
        violated += failed
    return reached, violated


def test_the_demonstrator_reaches_the_goal_and_careless_episodes_fail(pusht):
    # seeds 0-5, as benchmarks/pusht_speed.py seeds them: careful 5 of 6 reach the goal (one
    # violation), careless 6 of 6 (three violations)
    careful, careless = _demos(0.0, range(6)), _demos(1.0, range(6))
    assert careful[0] >= 4 and careless[0] >= 5
    assert careless[1] >= 2 and careful[1] < careless[1]


def test_the_demonstrator_is_a_policy_choice(pusht, tmp_path):
    from latentshield.data import EpisodeStore, collect
    from latentshield.data.policies import make_policy, policy_names

    assert "pusht_demo" in policy_names()
    policy = make_policy("pusht_demo", benchmarks.make("pusht-anysafe").action_space, seed=3)
    assert policy.needs_info and not policy.needs_observation
    with pytest.raises(TypeError, match="act"):
        policy({})
    summary = collect("pusht-anysafe", "pusht_demo", episodes=2, out=tmp_path / "demo",
                      env_overrides={"image_size": 16, "max_steps": 40})
    assert summary["fast"] is True and summary["episodes"] == 2
    with EpisodeStore.open(tmp_path / "demo") as store:
        ep = store.episode(0, ["state", "action", "proprio"])
        assert ep["state"].shape[1] == 5 and ep["action"].shape[1] == 2
        assert np.all(np.abs(ep["action"]) <= 1)


# ---------------------------------------------------------------- collection
def test_collect_fast_path_equals_stepping_frames(pusht, tmp_path):
    from latentshield.data import EpisodeStore, collect

    kw = {"episodes": 2, "seed": 1, "env_overrides": {"image_size": 16, "max_steps": 12}}
    fast = collect("pusht-keepout", "random", out=tmp_path / "fast", **kw)
    slow = collect("pusht-keepout", "random", out=tmp_path / "slow", fast=False, **kw)
    assert fast["fast"] is True and slow["fast"] is False
    with EpisodeStore.open(tmp_path / "fast") as a, EpisodeStore.open(tmp_path / "slow") as b:
        assert a.spec == b.spec and a.spec["format"] == "latentshield.pusht-spec"
        for i in range(2):
            ea = a.episode(i, ["image", "state", "margin", "failure"])
            eb = b.episode(i, ["image", "state", "margin", "failure"])
            for key in ea:
                np.testing.assert_array_equal(ea[key], eb[key])
