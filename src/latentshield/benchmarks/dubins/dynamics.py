"""Dubins-car dynamics and margins as pure functions over numpy arrays or torch tensors.

Every function is batched over leading dimensions: `state` is (..., 3) = (x, y, θ) and the turn
rate `a` (physical units, rad/s) broadcasts against (...,). The same code serves the gymnasium env
(numpy, float64) and the ground-truth grid solver (torch).
"""

from __future__ import annotations

import math
from functools import reduce
from typing import Any

import numpy as np
import torch

from latentshield.benchmarks.dubins.spec import Circle, DubinsSpec


def _xp(x: Any):
    return torch if isinstance(x, torch.Tensor) else np


def wrap_angle(theta):
    """Wrap angles to [-π, π)."""
    return (theta + math.pi) % (2 * math.pi) - math.pi


def dubins_derivative(state, a, speed: float):
    """ṡ = (v cos θ, v sin θ, a) for state (..., 3) and turn rate a (...,)."""
    xp = _xp(state)
    theta = state[..., 2]
    a = a + 0 * theta  # broadcast a scalar or (...,) against θ
    return xp.stack([speed * xp.cos(theta), speed * xp.sin(theta), a], axis=-1)


def euler_step(state, a, dt: float, speed: float):
    """s' = s + dt·ṡ(s), θ wrapped. The control a is held over the step."""
    return _wrap_last(state + dt * dubins_derivative(state, a, speed))


def rk4_step(state, a, dt: float, speed: float):
    """Classical fourth-order Runge–Kutta step with a held over the step, θ wrapped."""
    k1 = dubins_derivative(state, a, speed)
    k2 = dubins_derivative(state + 0.5 * dt * k1, a, speed)
    k3 = dubins_derivative(state + 0.5 * dt * k2, a, speed)
    k4 = dubins_derivative(state + dt * k3, a, speed)
    return _wrap_last(state + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4))


def _wrap_last(state):
    return _xp(state).concatenate([state[..., :2], wrap_angle(state[..., 2:3])], axis=-1)


def step(spec: DubinsSpec, state, action):
    """One step of `spec`'s dynamics for a *normalised* action in [-1, 1] (no validation)."""
    a = action * spec.max_turn_rate
    if spec.integrator == "rk4":
        return rk4_step(state, a, spec.dt, spec.speed)
    return euler_step(state, a, spec.dt, spec.speed)


def circles_margin(xy, circles: tuple[Circle, ...]):
    """Signed distance to the union of discs, (..., 2) → (...,): negative inside a disc.

    Outside every disc this is the exact distance to the union; inside it is the depth below the
    nearest boundary of the disc it lies in (exact when the discs do not overlap).
    With no discs the margin is +inf.
    """
    xp = _xp(xy)
    if not circles:
        shape = xy.shape[:-1]
        if xp is np:
            return np.full(shape, np.inf)
        return torch.full(shape, math.inf, dtype=xy.dtype, device=xy.device)
    return reduce(xp.minimum, (xp.sqrt((xy[..., 0] - c.cx) ** 2 + (xy[..., 1] - c.cy) ** 2)
                               - c.r for c in circles))


def bounds_margin(xy, bounds: tuple[float, float]):
    """Signed distance to the boundary of the square arena bounds², (..., 2) → (...,).

    ``min(x - lo, hi - x, y - lo, hi - y)``: positive inside (the exact distance to the nearest
    wall), zero on a wall, negative outside (minus the largest per-axis excess, which is the
    Euclidean distance to the arena except beyond a corner, where it is smaller in magnitude).
    """
    lo, hi = bounds
    x, y = xy[..., 0], xy[..., 1]
    return reduce(_xp(xy).minimum, (x - lo, hi - x, y - lo, hi - y))


def margin(spec: DubinsSpec, state):
    """The privileged signed-distance margin ℓ(s) of `spec`'s failure set, (..., 3) → (...,).

    The signed distance to the failure discs (`circles_margin`); with
    ``spec.fail_outside_bounds`` its minimum with `bounds_margin`, so ℓ < 0 outside the arena.
    """
    m = circles_margin(state[..., :2], spec.failure_circles)
    if not spec.fail_outside_bounds:
        return m
    return _xp(m).minimum(m, bounds_margin(state[..., :2], spec.bounds))


def in_bounds(spec: DubinsSpec, state):
    """True where both x and y lie inside the spec's bounds (inclusive)."""
    lo, hi = spec.bounds
    x, y = state[..., 0], state[..., 1]
    return (x >= lo) & (x <= hi) & (y >= lo) & (y <= hi)
