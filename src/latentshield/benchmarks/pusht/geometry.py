"""Exact planar geometry of PushT's T block and agent, vectorised with numpy (no simulator).

Shapes: N (or ...) states or points, D = 5 state dims, K discs.

Coordinates are gym-pusht's world units: pixels of its 512 × 512 table, x to the right and y
*down* (the image's rows; the world is drawn unflipped). A state is (agent x, agent y, block x,
block y, block angle θ), as gym-pusht's own ``obs_type="state"`` observation.

The T (gym-pusht's ``add_tee`` with scale 30, length 4) is two rectangles in the block's frame:
the bar [−60, 60] × [0, 30] and the stem [−15, 15] × [30, 120]. The block's position is its
body origin, the middle of the bar's long edge opposite the stem, and a local point v lies at
``position + R(θ) v`` in the world, R(θ) = [[cos θ, −sin θ], [sin θ, cos θ]]
(pymunk's ``Body.local_to_world``). `T_OUTLINE` is the union's outline, 8 vertices.

Signed distances are exact: outside the T, the Euclidean distance to its outline; inside,
minus the distance to the outline (not to either rectangle's own edges, which would understate
the depth next to the bar–stem junction). The margin of a disc zone is
``sd_T(centre) − r``: the gap between the T and the disc when positive; when negative, minus
how deep the T reaches into the disc (``max over points p of the T of r − |p − centre|``,
which is r − dist(centre, T) while the centre lies outside the T, and keeps decreasing as the
centre goes deeper into the T).
"""

from __future__ import annotations

import numpy as np

__all__ = ["AGENT_RADIUS", "BAR", "STEM", "T_AREA", "T_OUTLINE", "disc_margin",
           "t_polygon", "t_signed_distance", "world_to_block"]

#: The agent's disc radius (gym-pusht's ``add_circle(..., 15)``).
AGENT_RADIUS = 15.0
#: The bar and the stem, (x_lo, x_hi, y_lo, y_hi) in the block's frame.
BAR = (-60.0, 60.0, 0.0, 30.0)
STEM = (-15.0, 15.0, 30.0, 120.0)
#: The T's outline in the block's frame (8, 2), counter-clockwise in (x right, y up) terms.
T_OUTLINE = np.array([[-60.0, 0.0], [60.0, 0.0], [60.0, 30.0], [15.0, 30.0], [15.0, 120.0],
                      [-15.0, 120.0], [-15.0, 30.0], [-60.0, 30.0]])
#: The T's area, px²: 120·30 + 30·90.
T_AREA = 6300.0


def _states(states) -> np.ndarray:
    s = np.asarray(states, dtype=np.float64)
    if s.shape[-1:] != (5,):
        raise ValueError(f"states must have shape (..., 5) = (agent x, agent y, block x, "
                         f"block y, block angle), got {s.shape}")
    return s


def t_polygon(states) -> np.ndarray:
    """The T's outline in the world, (..., 8, 2), for states (..., 5)."""
    s = _states(states)
    c, sn = np.cos(s[..., 4])[..., None], np.sin(s[..., 4])[..., None]
    x, y = T_OUTLINE[:, 0], T_OUTLINE[:, 1]
    wx = s[..., 2:3] + c * x - sn * y
    wy = s[..., 3:4] + sn * x + c * y
    return np.stack([wx, wy], -1)


def world_to_block(states, points) -> np.ndarray:
    """Points (..., 2) in the world → in the frame of the block of states (..., 5) (both
    broadcast), (..., 2)."""
    s = _states(states)
    p = np.asarray(points, dtype=np.float64)
    dx, dy = p[..., 0] - s[..., 2], p[..., 1] - s[..., 3]
    c, sn = np.cos(s[..., 4]), np.sin(s[..., 4])
    return np.stack([c * dx + sn * dy, -sn * dx + c * dy], -1)


def _inside(local: np.ndarray) -> np.ndarray:
    x, y = local[..., 0], local[..., 1]
    in_bar = (x > BAR[0]) & (x < BAR[1]) & (y > BAR[2]) & (y < BAR[3])
    in_stem = (x > STEM[0]) & (x < STEM[1]) & (y >= STEM[2]) & (y < STEM[3])
    return in_bar | in_stem


def _outline_distance(local: np.ndarray) -> np.ndarray:
    """Distance (...,) from local points (..., 2) to the T's outline (its 8 edges)."""
    a = T_OUTLINE
    b = np.roll(T_OUTLINE, -1, axis=0)
    ab = b - a  # (8, 2)
    ap = local[..., None, :] - a  # (..., 8, 2)
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    d = ap - t[..., None] * ab
    return np.sqrt((d * d).sum(-1)).min(-1)


def t_signed_distance(states, points) -> np.ndarray:
    """Signed distance (...,) from points (..., 2) to the T of states (..., 5): positive
    outside, negative inside, zero on the outline (exact; see the module docstring)."""
    local = world_to_block(states, points)
    d = _outline_distance(local)
    return np.where(_inside(local), -d, d)


def disc_margin(states, discs) -> np.ndarray:
    """The signed distance (...,) between the T of states (..., 5) and the union of discs
    ``(cx, cy, r)`` (K of them): ``min_k sd_T(c_k) − r_k``, negative where the T overlaps a
    disc (see the module docstring); +inf with no discs."""
    s = _states(states)
    out = np.full(s.shape[:-1], np.inf)
    for cx, cy, r in discs:
        out = np.minimum(out, t_signed_distance(s, np.array([cx, cy])) - float(r))
    return out
