"""Task success on PushT, from states, batched: gym-pusht's coverage or the position tolerance.

Shapes: N states (5 each), goal (2,) the goal T's position (its angle is ``spec.goal[2]``).

* `coverage` — the area of the T at the state inside the goal T, over the T's area
  (gym-pusht's ``_get_coverage``, with the same shapely polygons; shapely comes with gym-pusht
  and is imported here lazily);
* `reached` — the spec's success (`PushTSpec.success`): coverage above
  ``spec.coverage_threshold`` (gym-pusht's criterion, strictly above as there), or the block's
  position within ``spec.goal_tolerance`` px of the goal, orientation free.
"""

from __future__ import annotations

import numpy as np

from latentshield.benchmarks.pusht import geometry
from latentshield.benchmarks.pusht.spec import TABLE, PushTSpec

__all__ = ["coverage", "in_table", "reached"]


def _shapely():
    try:
        import shapely
    except ImportError as err:  # gym-pusht brings it
        from latentshield.benchmarks.pusht.sim import EXTRA_HINT

        raise ImportError(f"PushT coverage needs shapely ({err}): {EXTRA_HINT}") from err
    return shapely


def _goal_state(spec: PushTSpec, goal) -> np.ndarray:
    g = np.asarray(goal, dtype=np.float64).reshape(2)
    return np.array([0.0, 0.0, g[0], g[1], spec.goal[2]])


def coverage(spec: PushTSpec, states, goal) -> np.ndarray:
    """The fraction (N,) of the goal T's area that the T of each state (N, 5) covers."""
    shapely = _shapely()
    s = np.asarray(states, dtype=np.float64).reshape(-1, 5)
    rings = geometry.t_polygon(s)  # (N, 8, 2)
    polys = shapely.polygons(np.concatenate([rings, rings[:, :1]], 1))
    target = shapely.Polygon(geometry.t_polygon(_goal_state(spec, goal)))
    return np.asarray(shapely.area(shapely.intersection(polys, target)),
                      dtype=np.float64) / geometry.T_AREA


def reached(spec: PushTSpec, states, goal) -> np.ndarray:
    """(N,) bool: whether states (N, 5) complete the task of `spec` towards `goal` (2,)."""
    s = np.asarray(states, dtype=np.float64).reshape(-1, 5)
    g = np.asarray(goal, dtype=np.float64).reshape(2)
    if spec.success == "coverage":
        return coverage(spec, s, g) > spec.coverage_threshold
    return np.hypot(s[:, 2] - g[0], s[:, 3] - g[1]) <= spec.goal_tolerance


def in_table(states) -> np.ndarray:
    """(...,) bool: the block's position lies on the table [0, 512]² (gym-pusht's walls keep
    it there; the agent, kinematic, may overshoot an edge and is not checked)."""
    s = np.asarray(states, dtype=np.float64)
    xy = s[..., 2:4]
    return np.all((xy >= 0.0) & (xy <= TABLE), axis=-1)
