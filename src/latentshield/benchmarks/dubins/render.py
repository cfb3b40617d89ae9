"""Top-down, anti-aliased renderer for the Dubins-car benchmarks (numpy, no Python pixel loops).

Scene, back to front: a plain light background; the obstacles of ``spec.obstacles`` when
``spec.show_obstacles`` (the anysafe constraint disc is never drawn); the goal, a filled disc of
radius ``spec.goal_radius``; the car, a ``car_length`` × ``car_width`` rectangle centred at (x, y)
and aligned with θ, whose front ``NOSE_FRACTION`` of its length has the nose colour.

Pixel convention (`world_to_pixel`): the square [lo, hi]² of ``spec.bounds`` maps exactly onto
the S × S image. With p = (hi − lo)/S, pixel (row i, col j) covers x ∈ [lo + j·p, lo + (j+1)·p]
and y ∈ [hi − (i+1)·p, hi − i·p]; its centre is (col, row) = (j + 0.5, i + 0.5) and row 0 is
the top (largest y).

Anti-aliasing is analytic: each shape's coverage of a pixel is clip(0.5 − sdf/p, 0, 1) with sdf
the signed distance from the pixel centre to the shape, and colours are blended by coverage.

Speed: the static layer (background and obstacles) is rendered once per (bounds, obstacles,
size) and cached; the goal and the car are evaluated only in small square patches around them
and composited into copies of the static layer with fancy indexing. Rendering is deterministic:
each frame depends only on its own state and goal, so batch and single renders are byte-equal.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from latentshield.benchmarks.dubins.spec import Circle, DubinsSpec
from latentshield.benchmarks.inputs import image_side

__all__ = ["BACKGROUND", "CAR_BODY", "CAR_NOSE", "GOAL", "NOSE_FRACTION", "OBSTACLE", "render",
           "render_batch", "world_to_pixel"]

# Colours, RGB uint8.
BACKGROUND: tuple[int, int, int] = (245, 245, 240)
OBSTACLE: tuple[int, int, int] = (90, 90, 100)
GOAL: tuple[int, int, int] = (40, 170, 70)
CAR_BODY: tuple[int, int, int] = (30, 90, 220)
CAR_NOSE: tuple[int, int, int] = (230, 60, 40)

#: Fraction of the car's length, at its front, drawn in `CAR_NOSE`.
NOSE_FRACTION: float = 0.4

_BACKGROUND, _OBSTACLE, _GOAL, _CAR_BODY, _CAR_NOSE = (
    np.array(c, dtype=np.float64) for c in (BACKGROUND, OBSTACLE, GOAL, CAR_BODY, CAR_NOSE))


# ---------------------------------------------------------------------- public API
def world_to_pixel(spec: DubinsSpec, xy, size: int | None = None) -> np.ndarray:
    """World points xy (..., 2) = (x, y) → float pixel coordinates (..., 2) = (col, row).

    (lo, hi) maps to (0, 0), (hi, lo) to (S, S), and the centre of pixel (row i, col j) is
    (j + 0.5, i + 0.5); see the module docstring.
    """
    size = image_side(spec, size)
    xy = np.asarray(xy, dtype=np.float64)
    if xy.shape[-1:] != (2,):
        raise ValueError(f"xy must have shape (..., 2), got {xy.shape}")
    lo, hi = spec.bounds
    scale = size / (hi - lo)
    return np.stack([(xy[..., 0] - lo) * scale, (hi - xy[..., 1]) * scale], axis=-1)


def render_batch(spec: DubinsSpec, states, goals=None, size: int | None = None) -> np.ndarray:
    """Render N frames: states (N, 3) = (x, y, θ), goals (N, 2) or None → (N, S, S, 3) uint8.

    ``size`` (S, an integer ≥ 8) defaults to ``spec.image_size``. States and goals may lie
    partly or wholly outside the bounds; what falls outside the image is clipped. With
    ``goals=None`` no goal is drawn.
    """
    size = image_side(spec, size)
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 3:
        raise ValueError(f"states must have shape (N, 3), got {states.shape}")
    if not np.all(np.isfinite(states)):
        raise ValueError("states must be finite")
    n = states.shape[0]
    if goals is not None:
        goals = np.asarray(goals, dtype=np.float64)
        if goals.shape != (n, 2):
            raise ValueError(f"goals must have shape (N, 2) = ({n}, 2), got {goals.shape}")
        if not np.all(np.isfinite(goals)):
            raise ValueError("goals must be finite")

    static = _static_layer(spec.bounds, spec.obstacles if spec.show_obstacles else (), size)
    out = np.empty((n, size, size, 3), dtype=np.uint8)
    out[...] = static
    if n == 0:
        return out
    flat = out.reshape(n * size * size, 3)
    lo, hi = spec.bounds
    p = (hi - lo) / size

    if goals is not None:
        r = spec.goal_radius
        idx, px, py = _patch(goals[:, 0], goals[:, 1], r, lo, hi, p, size)
        sdf = np.hypot(px - goals[:, 0, None, None], py - goals[:, 1, None, None]) - r
        cov = _coverage(sdf, p)
        old = flat[idx].astype(np.float64)
        flat[idx] = _to_uint8(old + cov[..., None] * (_GOAL - old))

    x, y, theta = states[:, 0], states[:, 1], states[:, 2]
    half_l, half_w = 0.5 * spec.car_length, 0.5 * spec.car_width
    idx, px, py = _patch(x, y, math.hypot(half_l, half_w), lo, hi, p, size)
    c, s = np.cos(theta)[:, None, None], np.sin(theta)[:, None, None]
    dx, dy = px - x[:, None, None], py - y[:, None, None]
    u = dx * c + dy * s  # along the heading
    v = dy * c - dx * s  # to the car's left
    body = _box_sdf(u, v, half_l, half_w)
    nose_start = half_l - NOSE_FRACTION * spec.car_length
    nose = np.maximum(body, nose_start - u)
    cov_body = _coverage(body, p)[..., None]
    cov_nose = _coverage(nose, p)[..., None]
    old = flat[idx].astype(np.float64)
    blended = old + cov_body * (_CAR_BODY - old)
    blended += cov_nose * (_CAR_NOSE - blended)
    flat[idx] = _to_uint8(blended)
    return out


def render(spec: DubinsSpec, state, goal=None, size: int | None = None) -> np.ndarray:
    """Render one frame: state (3,), goal (2,) or None → (S, S, 3) uint8, the same bytes as
    `render_batch` gives for that state."""
    state = np.asarray(state, dtype=np.float64)
    if state.shape != (3,):
        raise ValueError(f"state must have shape (3,), got {state.shape}")
    goals = None
    if goal is not None:
        goal = np.asarray(goal, dtype=np.float64)
        if goal.shape != (2,):
            raise ValueError(f"goal must have shape (2,), got {goal.shape}")
        goals = goal[None]
    return render_batch(spec, state[None], goals, size)[0]


# ---------------------------------------------------------------------- internals
def _coverage(sdf: np.ndarray, p: float) -> np.ndarray:
    return np.clip(0.5 - sdf / p, 0.0, 1.0)


def _to_uint8(values: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(values, 0.0, 255.0)).astype(np.uint8)


def _box_sdf(u: np.ndarray, v: np.ndarray, half_l: float, half_w: float) -> np.ndarray:
    """Signed distance to the axis-aligned box |u| ≤ half_l, |v| ≤ half_w."""
    qu = np.abs(u) - half_l
    qv = np.abs(v) - half_w
    outside = np.hypot(np.maximum(qu, 0.0), np.maximum(qv, 0.0))
    return outside + np.minimum(np.maximum(qu, qv), 0.0)


def _patch(cx, cy, radius: float, lo: float, hi: float, p: float, size: int):
    """The K × K pixel patch around each centre (cx, cy) (N,) holding every pixel a shape of
    bounding radius ``radius`` can touch (coverage > 0 needs sdf < p/2).

    Returns flat indices (N, K, K) into an (N·S·S, 3) view of the frames and the world
    coordinates px, py (N, K, K) of those pixels' centres. A patch is shifted to stay inside
    the image, so it never repeats a pixel; the part of a shape outside the image is dropped.
    """
    half = radius / p + 1.0  # pixel centres with coverage > 0 lie within radius/p + 1/2
    k = min(math.ceil(2.0 * half) + 1, size)
    col = np.clip((cx - lo) / p - half, 0.0, size - k)
    row = np.clip((hi - cy) / p - half, 0.0, size - k)
    col0 = np.floor(col).astype(np.int64)
    row0 = np.floor(row).astype(np.int64)
    offs = np.arange(k, dtype=np.int64)
    rows = row0[:, None] + offs  # (N, K)
    cols = col0[:, None] + offs
    n = len(cx)
    base = np.arange(n, dtype=np.int64)[:, None, None] * (size * size)
    idx = base + rows[:, :, None] * size + cols[:, None, :]
    px = lo + (cols[:, None, :] + 0.5) * p + np.zeros((1, k, 1))
    py = hi - (rows[:, :, None] + 0.5) * p + np.zeros((1, 1, k))
    return idx, px, py


@lru_cache(maxsize=32)
def _static_layer(bounds: tuple[float, float], obstacles: tuple[Circle, ...], size: int):
    """Background with the given obstacles, (S, S, 3) uint8, read-only (cached)."""
    lo, hi = bounds
    p = (hi - lo) / size
    centres = (np.arange(size, dtype=np.float64) + 0.5) * p
    px = (lo + centres)[None, :]
    py = (hi - centres)[:, None]
    image = np.broadcast_to(_BACKGROUND, (size, size, 3)).copy()
    if obstacles:
        sdf = np.full((size, size), np.inf)
        for o in obstacles:
            sdf = np.minimum(sdf, np.hypot(px - o.cx, py - o.cy) - o.r)
        cov = _coverage(sdf, p)[..., None]
        image = image + cov * (_OBSTACLE - image)
    out = _to_uint8(image)
    out.flags.writeable = False
    return out
