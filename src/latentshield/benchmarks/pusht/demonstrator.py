"""A scripted, privileged PushT demonstrator: it pushes the T's position to the goal.

It reads the true state from ``info["state"]`` (agent x, y, block x, y, θ), the goal from
``info["goal"]`` and the episode's failure discs from ``info["failure_discs"]`` (so it follows
a constraint the env moved; its spec's where the env gives none). Every step it

1. picks where the block's position should head (`waypoint`): the goal; in a *careful* episode
   instead, while the T lies within `guard` px of a failure disc, straight away from the disc,
   and where the T translated straight to the goal at its current angle would come within
   `clearance` px of a disc (within `guard` at the goal itself; never closer than it is now), a
   via point beside the disc (the T's centre of mass its reach plus `clearance` from the disc's
   edge), on the side the block is on;
2. finds the contact: where the ray from the T's centre of mass, against the wanted direction of
   motion d, leaves the T for the last time, and the agent's spot `standoff` px behind it;
3. pushes when the agent is at that spot (its target `depth` px ahead of the contact along d,
   less within `slow_radius` of the goal), else walks round the T to the spot, `orbit` px clear
   of the T's reach from its centre of mass in each direction (`orbit_near` while the T is
   within `clearance` of a disc, so as not to nudge it in), at most 30° about it a step (the
   other way round where a wall is in the way).

Orientation is ignored: it solves the position task (``success="position"``), not gym-pusht's
coverage. Each episode is *careless* with probability `careless_fraction` (drawn at
``reset(seed)``, readable as ``careless``): it then pushes straight through whatever lies on the
way, so that demonstrations hold failures. It runs on the spec's own start distribution
(``default_env_overrides`` is empty).

Actions are normalised to [-1, 1]² (the agent's target position, 256 · (a + 1) px). This is the
PushT benchmark's demonstrator: build it with ``benchmarks.get(spec).demonstrator(spec)``.
"""

from __future__ import annotations

import math
import types
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from latentshield.benchmarks.pusht import geometry
from latentshield.benchmarks.pusht.spec import TABLE, PushTSpec
from latentshield.config import Config, checked, probability, real
from latentshield.policies.base import check_unit_box

__all__ = ["PushTDemoConfig", "PushTDemonstrator"]

#: The T's centre of mass in its frame (gym-pusht's ``center_of_gravity``) and its reach from
#: there (the farthest vertex, (±15, 120)).
COM_LOCAL = np.array([0.0, 45.0])
REACH = float(np.hypot(15.0, 75.0))

_POSITIVE = real(0.0, low_open=True, as_float=True)
#: How close to the table's edge an orbit point may lie, px.
_EDGE = 10.0


@dataclass(frozen=True)
class PushTDemoConfig(Config):
    """Settings of `PushTDemonstrator` (px unless said otherwise); see the module docstring."""

    careless_fraction: float = checked(0.5, probability())
    clearance: float = checked(40.0, real(0.0, as_float=True))
    guard: float = checked(20.0, real(0.0, as_float=True))
    depth: float = checked(25.0, _POSITIVE)
    slow_radius: float = checked(60.0, _POSITIVE)
    standoff: float = checked(6.0, real(0.0, as_float=True))
    orbit: float = checked(14.0, _POSITIVE)
    orbit_near: float = checked(22.0, _POSITIVE)
    aligned: float = checked(10.0, _POSITIVE)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(*v))
    return v / n if n > 1e-9 else np.array([1.0, 0.0])


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _last_exit(direction_local: np.ndarray) -> np.ndarray:
    """The last point (2,) where the ray from `COM_LOCAL` along `direction_local` crosses the
    T's outline (block frame)."""
    a = geometry.T_OUTLINE
    e = np.roll(a, -1, axis=0) - a
    u = direction_local
    best = 0.0
    for k in range(len(a)):
        # COM + t u = a_k + s e_k, t > 0, s in [0, 1]
        m = np.array([[u[0], -e[k, 0]], [u[1], -e[k, 1]]])
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        t, s = np.linalg.solve(m, a[k] - COM_LOCAL)
        if t > best and -1e-9 <= s <= 1 + 1e-9:
            best = t
    return COM_LOCAL + best * u


class PushTDemonstrator:
    """The scripted pusher of the module docstring; a privileged policy (``needs_info``)."""

    name = "pusht_demo"
    needs_observation = False
    needs_info = True
    default_env_overrides: Mapping[str, Any] = types.MappingProxyType({})

    def __init__(self, config: PushTDemoConfig | None = None, *, spec: PushTSpec,
                 action_space: Any = None, seed: int | None = None) -> None:
        config = PushTDemoConfig() if config is None else config
        if not isinstance(config, PushTDemoConfig):
            raise TypeError(f"config must be a PushTDemoConfig, got {type(config).__name__}")
        if not isinstance(spec, PushTSpec):
            raise TypeError(f"spec must be a PushTSpec, got {type(spec).__name__}")
        check_unit_box(action_space, 2, "PushTDemonstrator")
        self.config, self.spec = config, spec
        self.reset(seed)

    def reset(self, seed: int | None) -> None:
        """Start an episode: draw whether it is careless."""
        rng = np.random.default_rng(seed)
        self.careless = bool(rng.random() < self.config.careless_fraction)

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray:
        raise TypeError("PushTDemonstrator pushes on the privileged state: call act(obs, info) "
                        "with the env's info (the collector does so for needs_info = True)")

    def act(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> np.ndarray:
        """→ (2,) float32 action in [-1, 1]² from ``info`` (``state``, ``goal`` and the
        episode's ``failure_discs``; the spec's goal and discs where it has none)."""
        state = np.asarray(info["state"], dtype=np.float64).reshape(-1)
        if state.shape != (5,) or not np.all(np.isfinite(state)):
            raise ValueError(f"info['state'] must be 5 finite numbers, got {info['state']!r}")
        goal = np.asarray(info.get("goal", self.spec.goal[:2]), dtype=np.float64).reshape(2)
        discs = tuple(tuple(float(v) for v in disc)
                      for disc in info.get("failure_discs", self.spec.failure_discs))
        target = self.target(state, goal, () if self.careless else discs)
        return np.clip(target / (TABLE / 2) - 1.0, -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ the script
    def waypoint(self, state: np.ndarray, goal: np.ndarray,
                 discs: tuple[tuple[float, float, float], ...]) -> np.ndarray:
        """Where the block's position should head (2,): the goal, or a via point beside the
        first failure disc that the T, translated straight there at its current angle, comes
        within `clearance` px of."""
        origin = state[2:4]
        com = origin + _rot(state[4]) @ COM_LOCAL
        for cx, cy, r in discs:  # too close already: away from the disc first
            if geometry.disc_margin(state, ((cx, cy, r),)) < self.config.guard:
                return origin + 40.0 * _unit(com - np.array([cx, cy]))
        shift = goal - origin
        steps = max(2, int(np.hypot(*shift) // 10) + 2)
        path = np.repeat(state[None], steps, 0)
        path[:, 2:4] = origin + np.linspace(0.0, 1.0, steps)[:, None] * shift
        for cx, cy, r in discs:
            # no closer than `clearance` on the way (than now, where it is closer already),
            # than `guard` at the goal
            now = float(geometry.disc_margin(state, ((cx, cy, r),)))
            need = np.full(steps, min(self.config.clearance, now - 1.0))
            need[-1] = min(need[-1], self.config.guard)
            if np.all(geometry.disc_margin(path, ((cx, cy, r),)) >= need):
                continue
            z = np.array([cx, cy])
            e = _unit(shift)
            n = np.array([-e[1], e[0]])
            side = 1.0 if np.dot(com - z, n) >= 0 else -1.0
            via_com = z + side * n * (r + REACH + self.config.clearance)
            return via_com - (com - origin)
        return goal

    def target(self, state: np.ndarray, goal: np.ndarray,
               discs: tuple[tuple[float, float, float], ...]) -> np.ndarray:
        """The agent's target position (2,), px, at `state` (5,) towards `goal` (2,) avoiding
        `discs` (none in a careless episode)."""
        cfg = self.config
        near = bool(discs) and float(geometry.disc_margin(state, discs)) < cfg.clearance
        orbit = cfg.orbit_near if near else cfg.orbit
        agent, origin = state[:2], state[2:4]
        rot = _rot(state[4])
        com = origin + rot @ COM_LOCAL
        way = self.waypoint(state, goal, discs)
        to_way = way - origin
        d = _unit(to_way)
        contact = origin + rot @ _last_exit(rot.T @ -d)
        spot = contact - d * (geometry.AGENT_RADIUS + cfg.standoff)
        rel = agent - contact
        behind = float(np.dot(rel, -d))
        lateral = abs(float(rel[0] * d[1] - rel[1] * d[0]))
        if lateral < cfg.aligned and 0.0 < behind < geometry.AGENT_RADIUS + cfg.standoff + 8:
            dist = float(np.hypot(*(goal - origin)))
            depth = cfg.depth * min(1.0, max(dist, 6.0) / cfg.slow_radius)
            return contact + d * (depth - geometry.AGENT_RADIUS)
        phi_agent = math.atan2(*(agent - com)[::-1])
        phi_spot = math.atan2(*(spot - com)[::-1])
        turn = (phi_spot - phi_agent + math.pi) % (2 * math.pi) - math.pi
        if abs(turn) < math.radians(8):
            return spot
        if abs(turn) < math.radians(20):
            return _around(state, phi_spot, orbit)  # in line with the spot, then in to it
        if float(np.hypot(*(agent - com))) < _contour(state, phi_agent, orbit) - 6.0:
            return _around(state, phi_agent, orbit)  # step out first
        # round the shorter way, unless its next point is off the table (a wall is close);
        # squeezed along the wall where both are
        points = []
        for sign in (1.0, -1.0):
            step = sign * math.copysign(min(abs(turn), math.radians(30)), turn)
            points.append(_around(state, phi_agent + step, orbit))
            if np.all((points[-1] >= _EDGE) & (points[-1] <= TABLE - _EDGE)):
                return points[-1]
        return np.clip(points[0], _EDGE, TABLE - _EDGE)


def _contour(state: np.ndarray, phi: float, orbit: float) -> float:
    """The distance from the T's centre of mass at which the agent walks round it at world angle
    `phi`: the T's reach that way plus the agent's radius and `orbit` px."""
    u = np.array([math.cos(phi - state[4]), math.sin(phi - state[4])])
    reach = float(np.hypot(*(_last_exit(u) - COM_LOCAL)))
    return reach + geometry.AGENT_RADIUS + orbit


def _around(state: np.ndarray, phi: float, orbit: float) -> np.ndarray:
    """The point (2,) of the agent's round at world angle `phi`."""
    com = state[2:4] + _rot(state[4]) @ COM_LOCAL
    return com + _contour(state, phi, orbit) * np.array([math.cos(phi), math.sin(phi)])
