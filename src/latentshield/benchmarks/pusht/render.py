"""The frames of the PushT benchmarks: gym-pusht's scene with the keep-out zone on the table.

Scene, back to front, on gym-pusht's 512 × 512 canvas: the white table; the keep-out `zone`
disc of ``spec.zone`` in `ZONE_COLOR` (only the drawn zone: the run-time constraint of
``pusht-anysafe`` is never drawn); the goal T in light green at the goal pose; then gym-pusht's
own drawing of its bodies (``space.debug_draw`` with its ``DrawOptions``: the walls, the blue
agent and the grey T, built with its ``add_segment``, ``add_circle`` and ``add_tee``). Without
a zone, and where agent, T and walls do not overlap, the canvas is gym-pusht's ``_draw``
pixel for pixel. What does not move is drawn once per (zone, goal) and copied for each frame.
The canvas is then averaged down to S × S (pygame's ``smoothscale``, an area filter;
gym-pusht's own pixel observations use a bilinear resize instead, which aliases at 64²). Row 0
is y = 0: the image is the world unflipped.

A frame depends only on (state, goal) and the spec's zone: the env draws its observation from
its state with `render_batch`, so a frame rendered later from a recorded state is the same
bytes (collection's fast path relies on it). pygame comes from gym-pusht (`sim`), headless.
"""

from __future__ import annotations

from functools import lru_cache
from types import SimpleNamespace
from typing import Any

import numpy as np

from latentshield.benchmarks.inputs import image_side
from latentshield.benchmarks.pusht import sim
from latentshield.benchmarks.pusht.geometry import BAR, STEM
from latentshield.benchmarks.pusht.spec import TABLE, PushTSpec

__all__ = ["GOAL_COLOR", "TABLE_COLOR", "ZONE_COLOR", "render_batch"]

#: RGB colours: the table, the keep-out zone and the goal T (gym-pusht's "LightGreen").
TABLE_COLOR = (255, 255, 255)
ZONE_COLOR = (235, 110, 100)
GOAL_COLOR = (144, 238, 144)

_CANVAS = int(TABLE)
#: gym-pusht's four walls (its ``_setup``), segments of radius 2.
WALLS = (((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506)))


@lru_cache(maxsize=1)
def _scratch() -> Any:
    """gym-pusht's agent and T (its own ``add_circle`` and ``add_tee``), each alone in a pymunk
    space, to draw states with (one per process): drawn space by space, the agent first, the
    order does not depend on a spatial index."""
    pusht = sim.pusht_module()
    agent_space, block_space = pusht.pymunk.Space(), pusht.pymunk.Space()
    agent = pusht.PushTEnv.add_circle(agent_space, (256, 400), 15)
    block, _ = pusht.PushTEnv.add_tee(block_space, (256, 300), 0)
    return SimpleNamespace(spaces=(agent_space, block_space), agent=agent, block=block)


@lru_cache(maxsize=16)
def _static_layer(zone: tuple[float, float] | None, zone_radius: float,
                  goal: tuple[float, float, float]) -> Any:
    """The canvas of everything that does not move: the table, the zone, the goal T and
    gym-pusht's walls (its ``add_segment``, drawn by its ``DrawOptions``)."""
    pusht = sim.pusht_module()
    pygame = pusht.pygame
    screen = pygame.Surface((_CANVAS, _CANVAS))
    screen.fill(TABLE_COLOR)
    if zone is not None:
        pygame.draw.circle(screen, ZONE_COLOR, (round(zone[0]), round(zone[1])),
                           round(zone_radius))
    for rect in (BAR, STEM):
        points = _rect_world(rect, np.asarray(goal, dtype=np.float64))
        pygame.draw.polygon(screen, GOAL_COLOR, [*points, points[0]])
    walls = pusht.pymunk.Space()
    walls.add(*(pusht.PushTEnv.add_segment(walls, a, b, 2) for a, b in WALLS))
    walls.debug_draw(pusht.DrawOptions(screen))
    return screen


def _rect_world(rect: tuple[float, float, float, float], pose: np.ndarray) -> list:
    x0, x1, y0, y1 = rect
    local = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = pose[:2] + local @ np.array([[c, s], [-s, c]])
    return [(round(float(x)), round(float(y))) for x, y in world]


def render_batch(spec: PushTSpec, states, goals=None, size: int | None = None) -> np.ndarray:
    """Frames (N, S, S, 3) uint8 of states (N, 5); `goals` (N, 2) the goal T's position per
    frame (its angle is the spec's), None for the spec's goal; `size` S defaults to
    ``spec.image_size``."""
    if not isinstance(spec, PushTSpec):
        raise TypeError(f"spec must be a PushTSpec, got {type(spec).__name__}")
    size = image_side(spec, size)
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 5:
        raise ValueError(f"states must be (N, 5), got shape {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError("states must be finite")
    n = s.shape[0]
    if goals is None:
        g = np.broadcast_to(np.asarray(spec.goal[:2]), (n, 2))
    else:
        g = np.asarray(goals, dtype=np.float64)
        if g.shape != (n, 2) or not np.isfinite(g).all():
            raise ValueError(f"goals must be (N, 2) = ({n}, 2) finite numbers, got {g.shape}")
    pusht = sim.pusht_module()
    pygame = pusht.pygame
    scene = _scratch()
    out = np.empty((n, size, size, 3), dtype=np.uint8)
    for i in range(n):
        static = _static_layer(spec.zone, spec.zone_radius,
                               (float(g[i, 0]), float(g[i, 1]), spec.goal[2]))
        screen = static.copy()
        sim.place(scene, s[i])
        options = pusht.DrawOptions(screen)
        for space in scene.spaces:
            space.debug_draw(options)
        small = screen if size == _CANVAS else pygame.transform.smoothscale(screen,
                                                                            (size, size))
        out[i] = pygame.surfarray.array3d(small).transpose(1, 0, 2)
    return out
