"""PLACEHOLDER renderer (to be replaced): keeps the API the env relies on.

API contract:
    render_batch(spec, states (N, 3), goals (N, 2) | None = None, size=None) -> (N, S, S, 3) uint8
    render(spec, state (3,), goal (2,) | None = None, size=None) -> (S, S, 3) uint8
"""

from __future__ import annotations

import numpy as np

from latentshield.benchmarks.dubins.spec import DubinsSpec


def render_batch(spec: DubinsSpec, states, goals=None, size: int | None = None) -> np.ndarray:
    size = spec.image_size if size is None else size
    states = np.asarray(states, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(states), size, size, 3), 255, dtype=np.uint8)
    lo, hi = spec.bounds
    col = np.clip(((states[:, 0] - lo) / (hi - lo) * size).astype(int), 0, size - 1)
    row = np.clip(((hi - states[:, 1]) / (hi - lo) * size).astype(int), 0, size - 1)
    out[np.arange(len(states)), row, col] = (0, 0, 255)
    return out


def render(spec: DubinsSpec, state, goal=None, size: int | None = None) -> np.ndarray:
    goals = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(1, 2)
    return render_batch(spec, np.asarray(state).reshape(1, 3), goals, size)[0]
