"""Tests of the anti-aliased Dubins renderer (`latentshield.benchmarks.dubins.render`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import latentshield.benchmarks as benchmarks
from latentshield.benchmarks.dubins import dubins_anysafe, dubins_gap
from latentshield.benchmarks.dubins.render import (
    BACKGROUND,
    CAR_BODY,
    CAR_NOSE,
    GOAL,
    OBSTACLE,
    render,
    render_batch,
    world_to_pixel,
)

FAR = [100.0, 100.0, 0.0]  # a state whose car lies far outside the image
PALETTE = np.array([BACKGROUND, OBSTACLE, GOAL, CAR_BODY, CAR_NOSE], dtype=np.float64)


def _random_batch(spec, n, seed=0, margin=0.3):
    rng = np.random.default_rng(seed)
    lo, hi = spec.bounds
    states = np.stack(
        [
            rng.uniform(lo - margin, hi + margin, n),
            rng.uniform(lo - margin, hi + margin, n),
            rng.uniform(-math.pi, math.pi, n),
        ],
        axis=-1,
    )
    goals = np.stack([rng.uniform(lo, hi, n), rng.uniform(lo, hi, n)], axis=-1)
    return states, goals


def _nearest_colour(image):
    """Index into PALETTE of the colour nearest each pixel, (S, S)."""
    d = ((image[..., None, :].astype(np.float64) - PALETTE) ** 2).sum(-1)
    return d.argmin(-1)


def _centroid(mask):
    rows, cols = np.nonzero(mask)
    assert len(rows) > 0
    return np.array([cols.mean() + 0.5, rows.mean() + 0.5])


def _pixel(spec, image, x, y):
    col, row = world_to_pixel(spec, [x, y], image.shape[0])
    return tuple(int(c) for c in image[int(row), int(col)])


# ---------------------------------------------------------------------- shapes and determinism
@pytest.mark.parametrize("size", [64, 128, 8, 37])
def test_shape_and_dtype(size):
    spec = dubins_gap()
    states, goals = _random_batch(spec, 5)
    out = render_batch(spec, states, goals, size)
    assert out.shape == (5, size, size, 3)
    assert out.dtype == np.uint8
    assert out.flags.writeable
    single = render(spec, states[0], goals[0], size)
    assert single.shape == (size, size, 3) and single.dtype == np.uint8


def test_default_size_is_spec_image_size():
    spec = dubins_gap().replace(image_size=48)
    assert render(spec, [0.0, 0.0, 0.0]).shape == (48, 48, 3)
    assert render_batch(spec, np.zeros((2, 3))).shape == (2, 48, 48, 3)


def test_empty_batch():
    out = render_batch(dubins_gap(), np.zeros((0, 3)), np.zeros((0, 2)), 64)
    assert out.shape == (0, 64, 64, 3)


@pytest.mark.parametrize("size", [64, 128])
def test_deterministic_and_batch_equals_single(size):
    spec = dubins_gap()
    states, goals = _random_batch(spec, 40, seed=1)
    a = render_batch(spec, states, goals, size)
    b = render_batch(spec, states.copy(), goals.copy(), size)
    assert a.tobytes() == b.tobytes()
    for i in range(len(states)):
        assert render(spec, states[i], goals[i], size).tobytes() == a[i].tobytes()
    # A frame does not depend on the rest of its batch.
    perm = np.random.default_rng(2).permutation(len(states))
    c = render_batch(spec, states[perm], goals[perm], size)
    assert c.tobytes() == a[perm].tobytes()


def test_output_is_a_fresh_array():
    spec = dubins_gap()
    first = render(spec, FAR, size=64)
    first[...] = 0
    assert np.any(render(spec, FAR, size=64) != 0)


# ---------------------------------------------------------------------- world_to_pixel
@pytest.mark.parametrize("size", [64, 128, 37])
def test_world_to_pixel_hand_checked(size):
    spec = dubins_gap()
    lo, hi = spec.bounds
    p = (hi - lo) / size
    pts = np.array([[lo, hi], [0.0, 0.0], [hi, lo], [lo, lo], [hi, hi]])
    expected = np.array([[0, 0], [size / 2, size / 2], [size, size], [0, size], [size, 0]])
    np.testing.assert_allclose(world_to_pixel(spec, pts, size), expected, atol=1e-9)
    # The centre of pixel (row i, col j) maps to (j + 0.5, i + 0.5).
    i, j = 3, 5
    centre = [lo + (j + 0.5) * p, hi - (i + 0.5) * p]
    np.testing.assert_allclose(world_to_pixel(spec, centre, size), [j + 0.5, i + 0.5])
    assert world_to_pixel(spec, np.zeros((4, 7, 2)), size).shape == (4, 7, 2)


def test_world_to_pixel_default_size():
    spec = dubins_gap()
    np.testing.assert_allclose(world_to_pixel(spec, [0.0, 0.0]), [32.0, 32.0])


# ---------------------------------------------------------------------- the car
@pytest.mark.parametrize("size", [64, 128])
def test_car_centroid_matches_world_to_pixel(size):
    spec = dubins_gap()
    background = render(spec, FAR, size=size)
    states = [
        (-1.0, 0.0, 0.0),
        (-1.2, 1.1, 0.7),
        (0.9, -1.0, -2.0),
        (1.25, 0.05, 3.0),
        (-0.6, -0.3, -math.pi / 2),
        (1.0, 1.2, 1.9),
    ]
    for state in states:
        image = render(spec, state, size=size)
        changed = np.any(image != background, axis=-1)
        got = _centroid(changed)
        want = world_to_pixel(spec, state[:2], size)
        assert np.linalg.norm(got - want) < 1.0, (state, got, want)
        # The car covers about length × width.
        p = (spec.bounds[1] - spec.bounds[0]) / size
        area = spec.car_length * spec.car_width / p**2
        assert 0.7 * area < changed.sum() < 2.5 * area + 12


@pytest.mark.parametrize("size", [64, 128])
def test_heading_is_visible(size):
    spec = dubins_anysafe()
    for theta in np.linspace(-math.pi, math.pi, 9, endpoint=False):
        state = (0.7, -0.8, theta)
        image = render(spec, state, size=size)
        flipped = render(spec, (0.7, -0.8, theta + math.pi), size=size)
        assert image.tobytes() != flipped.tobytes()
        label = _nearest_colour(image)
        nose = _centroid(label == 4)
        body = _centroid(label == 3)
        d = nose - body  # (col, row): +col is +x, +row is -y
        heading = np.array([math.cos(theta), -math.sin(theta)])
        assert d @ heading > 0.8 * np.linalg.norm(d), (theta, d)
        assert np.linalg.norm(d) > 0.5


def test_car_symmetric_about_its_axis():
    # θ = 0 at the origin: the frame is its own mirror image about the horizontal midline.
    spec = dubins_anysafe()
    image = render(spec, (0.0, 0.0, 0.0), size=64)
    assert np.array_equal(image, image[::-1])
    assert not np.array_equal(image, image[:, ::-1])  # the nose breaks left-right symmetry


def test_car_drawn_over_goal():
    spec = dubins_gap()
    image = render(spec, (1.3, 0.0, 0.0), goal=(1.3, 0.0), size=128)
    assert _pixel(spec, image, 1.3 - 0.06, 0.0) == CAR_BODY
    assert _pixel(spec, image, 1.3 + 0.08, 0.0) == CAR_NOSE


# ---------------------------------------------------------------------- obstacles and goal
@pytest.mark.parametrize("size", [64, 128])
def test_obstacles_drawn_for_gap(size):
    spec = dubins_gap()
    image = render(spec, (-1.0, 0.0, 0.0), size=size)
    for o in spec.obstacles:
        assert _pixel(spec, image, o.cx, o.cy) == OBSTACLE
        assert _pixel(spec, image, o.cx, o.cy + 0.8 * o.r) == OBSTACLE
    assert _pixel(spec, image, 0.25, 0.0) == BACKGROUND  # the gap
    assert _pixel(spec, image, -1.3, 1.3) == BACKGROUND


def test_hidden_obstacles_and_constraint_not_drawn():
    spec = dubins_anysafe()
    image = render(spec, (1.0, 1.0, 0.0), size=64)
    assert _pixel(spec, image, 0.0, 0.0) == BACKGROUND
    empty = render(spec, FAR, size=64)
    assert np.all(empty == np.array(BACKGROUND, dtype=np.uint8))
    # show_obstacles=False hides obstacles too.
    hidden = dubins_gap().replace(show_obstacles=False)
    assert np.all(render(hidden, FAR, size=64) == np.array(BACKGROUND, dtype=np.uint8))


def test_goal_drawn_only_when_given():
    spec = dubins_gap()
    state = (-1.0, 0.0, 0.0)
    with_goal = render(spec, state, goal=(1.3, 0.4), size=64)
    without = render(spec, state, size=64)
    assert _pixel(spec, with_goal, 1.3, 0.4) == GOAL
    assert _pixel(spec, without, 1.3, 0.4) == BACKGROUND
    assert not np.any(np.all(without == np.array(GOAL, dtype=np.uint8), axis=-1))
    changed = np.any(with_goal != without, axis=-1)
    got = _centroid(changed)
    np.testing.assert_allclose(got, world_to_pixel(spec, [1.3, 0.4], 64), atol=1.0)


# ---------------------------------------------------------------------- anti-aliasing
def _strictly_between(image, a, b):
    a = np.array(a)
    b = np.array(b)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    varying = lo != hi
    img = image.astype(int)
    return np.all((img[..., varying] > lo[varying]) & (img[..., varying] < hi[varying]), axis=-1)


@pytest.mark.parametrize("size", [64, 128])
def test_anti_aliased_edges(size):
    spec = dubins_gap()
    image = render(spec, (-1.0, 0.3, 0.4), goal=(1.3, -0.2), size=size)
    assert _strictly_between(image, BACKGROUND, CAR_BODY).sum() >= 2
    assert _strictly_between(image, BACKGROUND, GOAL).sum() >= 4
    assert _strictly_between(image, BACKGROUND, OBSTACLE).sum() >= 20


# ---------------------------------------------------------------------- off-bounds and errors
def test_off_bounds_states_are_clipped():
    spec = dubins_gap()
    lo, hi = spec.bounds
    states = np.array(
        [
            [lo, hi, 0.3],  # corner: a quarter of the car is visible
            [hi + 0.05, 0.0, math.pi],
            [0.0, lo - 0.05, -1.0],
            [hi + 5.0, 0.0, 0.0],  # wholly outside
            [-1e6, 1e6, 2.0],
            [1e300, -1e300, 0.0],
        ]
    )
    goals = np.array([[hi + 0.05, hi], [lo - 5, 0], [1e9, 1e9], [0, 0], [0, 0], [0, 0]])
    out = render_batch(spec, states, goals, 64)
    background = render(spec, FAR, size=64)
    for i in range(3):
        assert np.any(out[i] != background)
    for i in range(3, 6):
        goal_only = render(spec, FAR, goal=goals[i], size=64)
        assert np.array_equal(out[i], goal_only)
    for i in range(len(states)):
        assert np.array_equal(render(spec, states[i], goals[i], 64), out[i])
    # The visible quarter of a corner car sits in the corner.
    changed = np.any(out[0] != render(spec, FAR, goal=goals[0], size=64), axis=-1)
    rows, cols = np.nonzero(changed)
    reach = math.hypot(spec.car_length, spec.car_width) / 2 / ((hi - lo) / 64)  # in pixels
    assert rows.max() < math.ceil(reach) + 1 and cols.max() < math.ceil(reach) + 1


def test_bad_inputs_raise():
    spec = dubins_gap()
    with pytest.raises(ValueError):
        render_batch(spec, np.zeros((2, 2)))
    with pytest.raises(ValueError):
        render_batch(spec, np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError):
        render_batch(spec, [[np.nan, 0.0, 0.0]])
    with pytest.raises(ValueError):
        render(spec, [0.0, 0.0, 0.0], size=4)
    with pytest.raises(ValueError):
        render(spec, [0.0, 0.0])


def test_env_observation_uses_renderer():
    env = benchmarks.make("dubins-gap")
    obs, info = env.reset(seed=0)
    expected = render(env.spec_, info["state"], info["goal"])
    assert np.array_equal(obs["image"], expected)


def _reference(spec, state, goal, size):
    """A slow full-frame render of the same scene, for checking the patch compositing."""
    lo, hi = spec.bounds
    p = (hi - lo) / size
    centres = (np.arange(size) + 0.5) * p
    px, py = np.meshgrid(lo + centres, hi - centres)
    image = np.broadcast_to(np.array(BACKGROUND, float), (size, size, 3)).copy()

    def blend(img, sdf, colour):
        cov = np.clip(0.5 - sdf / p, 0.0, 1.0)[..., None]
        return img + cov * (np.array(colour, float) - img)

    if spec.show_obstacles and spec.obstacles:
        sdf = np.min([np.hypot(px - o.cx, py - o.cy) - o.r for o in spec.obstacles], axis=0)
        image = np.rint(blend(image, sdf, OBSTACLE))
    if goal is not None:
        image = np.rint(blend(image, np.hypot(px - goal[0], py - goal[1]) - spec.goal_radius, GOAL))
    x, y, theta = state
    u = (px - x) * math.cos(theta) + (py - y) * math.sin(theta)
    v = (py - y) * math.cos(theta) - (px - x) * math.sin(theta)
    qu = np.abs(u) - spec.car_length / 2
    qv = np.abs(v) - spec.car_width / 2
    box = np.hypot(np.maximum(qu, 0), np.maximum(qv, 0)) + np.minimum(np.maximum(qu, qv), 0)
    nose = np.maximum(box, spec.car_length / 2 - 0.4 * spec.car_length - u)
    image = blend(blend(image, box, CAR_BODY), nose, CAR_NOSE)
    return np.rint(image).astype(np.uint8)


@pytest.mark.parametrize("size", [64, 128, 23])
def test_matches_full_frame_reference(size):
    spec = dubins_gap()
    states, goals = _random_batch(spec, 12, seed=3, margin=0.2)
    out = render_batch(spec, states, goals, size)
    for i in range(len(states)):
        ref = _reference(spec, states[i], goals[i], size)
        assert np.abs(out[i].astype(int) - ref).max() <= 1, i


@pytest.mark.parametrize("name,goal_y", [("dubins-gap", None), ("dubins-gap", 0.4),
                                         ("dubins-anysafe", 0.4)])
def test_render_command_draws_what_the_benchmark_renders(tmp_path, name, goal_y):
    import matplotlib.image
    from click.testing import CliRunner

    from latentshield.commands.data import render as render_command

    args = ["--env", name, "--state", "-0.8,0.2,0.7", "--out", str(tmp_path / "f.png"),
            "--size", "32"]
    res = CliRunner().invoke(render_command, args + (["--goal-y", str(goal_y)] if goal_y else []))
    assert res.exit_code == 0, res.output
    got = np.round(matplotlib.image.imread(tmp_path / "f.png")[..., :3] * 255).astype(np.uint8)
    spec = benchmarks.spec(name, image_size=32)
    goal = None
    if spec.has_goal:  # the middle of the goal range unless --goal-y; none drawn on anysafe
        goal = [spec.goal_x, float(np.mean(spec.goal_y_range)) if goal_y is None else goal_y]
    np.testing.assert_array_equal(got, render(spec, np.array([-0.8, 0.2, 0.7]), goal))
