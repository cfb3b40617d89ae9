"""The frozen, versioned, JSON-serialisable description of a Dubins-car benchmark.

A spec fixes everything a benchmark means: dynamics, time step, action scale, bounds, the
failure set, the goal and how the scene is rendered. Two runs built from equal specs are the same
experiment; `DubinsSpec.to_dict` / `DubinsSpec.from_dict` round-trip it through JSON.

Units: metres, seconds, radians. The state is s = (x, y, θ) with θ wrapped to [-π, π).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

from latentshield.benchmarks.inputs import spec_record
from latentshield.config import FLAG, ConfigTypeError, integer, one_of, optional, real, text

SPEC_FORMAT = "latentshield.dubins-spec"

Integrator = Literal["rk4", "euler"]

# Fields added after specs were first recorded: `to_dict` writes them only when they differ from
# their default, so the dicts of existing specs (cache keys, run records) stay byte-identical.
_WRITTEN_UNLESS_DEFAULT = frozenset({"fail_outside_bounds"})


#: A spec field of the wrong type, e.g. the text "False" for a bool: a `TypeError`, and a
#: `ValueError` like every other refused field value (the configs' `ConfigTypeError`).
SpecTypeError = ConfigTypeError

# The check of each scalar field (`latentshield.config`); pairs and obstacles are `_pair` and
# `Circle`'s.
_REAL = real(as_float=True)
_POSITIVE = real(0.0, low_open=True, as_float=True)
_PAIR_ITEM = real(as_float=True, what="a pair of finite numbers")
_CHECKS = {"name": text(nonempty=True), "integrator": one_of("rk4", "euler"),
           "goal_x": optional(_REAL), "max_steps": integer(1), "image_size": integer(8, 1024),
           "version": integer(1),
           **dict.fromkeys(("dt", "speed", "max_turn_rate", "constraint_radius", "goal_radius",
                            "car_length", "car_width"), _POSITIVE),
           **dict.fromkeys(("show_obstacles", "fail_outside_bounds", "terminate_on_failure"),
                           FLAG)}
# The (low, high) pair fields, each checked by `_pair` with low < high.
_RANGES = ("bounds", "goal_y_range", "init_x", "init_y", "init_theta")


@dataclass(frozen=True)
class Circle:
    """A disc of radius `r` centred at (`cx`, `cy`)."""

    cx: float
    cy: float
    r: float

    def __post_init__(self) -> None:
        for name in ("cx", "cy", "r"):
            object.__setattr__(self, name, _REAL(f"Circle.{name}", getattr(self, name)))
        if self.r <= 0:
            raise ValueError(f"Circle.r must be positive, got {self.r}")


@dataclass(frozen=True)
class DubinsSpec:
    """A Dubins-car benchmark: ẋ = v cos θ, ẏ = v sin θ, θ̇ = a.

    Actions given to the environment are normalised to [-1, 1] and multiplied by
    `max_turn_rate` to get the physical turn rate a in rad/s.

    The failure set is the union of `obstacles` and, when `constraint` is set, the disc of radius
    `constraint_radius` centred at `constraint` (the run-time constraint of anysafe). Obstacles
    are drawn in the image only when `show_obstacles` is true; the constraint disc is never drawn.

    `fail_outside_bounds` (default False, the papers' benchmarks) adds the outside of the arena
    ``bounds²`` to the failure set (the "workspace" variant): the margin becomes the minimum of
    the discs' signed distance and the distance to the arena's boundary, negative outside
    (`dynamics.margin`), and the ground truth treats leaving the arena as failure. Nothing drawn
    changes. With it False the car may leave the arena unharmed (episodes end there).

    `to_dict` writes `fail_outside_bounds` only when it is True, so the dict (and every cache key
    or run record built from it) of a spec without it is what it was before the field existed;
    `from_dict` reads a missing key as the default.
    """

    name: str
    version: int
    integrator: Integrator
    dt: float
    speed: float
    max_turn_rate: float
    bounds: tuple[float, float] = (-1.5, 1.5)
    obstacles: tuple[Circle, ...] = ()
    show_obstacles: bool = True
    constraint: tuple[float, float] | None = None
    constraint_radius: float = 0.5
    fail_outside_bounds: bool = False
    # Goal: a point at x = goal_x with y drawn uniformly from goal_y_range at reset.
    goal_x: float | None = None
    goal_y_range: tuple[float, float] = (-0.6, 0.6)
    goal_radius: float = 0.1
    # Initial states at reset, uniform over these boxes (x, y, θ).
    init_x: tuple[float, float] = (-1.5, 1.5)
    init_y: tuple[float, float] = (-1.5, 1.5)
    init_theta: tuple[float, float] = (-math.pi, math.pi)
    max_steps: int = 100
    terminate_on_failure: bool = False
    image_size: int = 64
    car_length: float = 0.36
    car_width: float = 0.24

    def __post_init__(self) -> None:
        for name, check in _CHECKS.items():
            object.__setattr__(self, name, check(name, getattr(self, name)))
        for name in _RANGES:
            object.__setattr__(self, name, _pair(name, getattr(self, name), ordered=True))
        if self.constraint is not None:
            object.__setattr__(self, "constraint", _pair("constraint", self.constraint))
        obstacles = tuple(
            o if isinstance(o, Circle) else Circle(**o) if isinstance(o, dict) else Circle(*o)
            for o in self.obstacles
        )
        object.__setattr__(self, "obstacles", obstacles)

    # ------------------------------------------------------------------ derived
    @property
    def failure_circles(self) -> tuple[Circle, ...]:
        """Every disc whose interior is the failure set (obstacles, then the constraint)."""
        if self.constraint is None:
            return self.obstacles
        cx, cy = self.constraint
        return (*self.obstacles, Circle(cx, cy, self.constraint_radius))

    @property
    def has_failure_set(self) -> bool:
        """Whether any state fails: a failure disc exists or leaving the arena is failure."""
        return bool(self.failure_circles) or self.fail_outside_bounds

    @property
    def has_goal(self) -> bool:
        return self.goal_x is not None

    # ------------------------------------------------------------------ edits and JSON
    def replace(self, **overrides: Any) -> DubinsSpec:
        """A copy with some fields changed; an unknown field name is an error naming it."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown DubinsSpec field(s) {unknown}; valid fields are "
                            f"{sorted(names)}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists) tagged with the spec format.

        Fields in `_WRITTEN_UNLESS_DEFAULT` are left out when they hold their default.
        """
        out: dict[str, Any] = {"format": SPEC_FORMAT}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in _WRITTEN_UNLESS_DEFAULT and value == f.default:
                continue
            if f.name == "obstacles":
                value = [dataclasses.asdict(o) for o in value]
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DubinsSpec:
        """Inverse of `to_dict`; rejects other formats and unknown keys; missing keys take
        their defaults."""
        data = spec_record(data, SPEC_FORMAT, "Dubins spec")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown DubinsSpec key(s) {unknown}")
        for key in (*_RANGES, "constraint"):
            if data.get(key) is not None:
                data[key] = tuple(data[key])
        data["obstacles"] = tuple(Circle(**o) for o in data.get("obstacles", ()))
        return cls(**data)


def _pair(name: str, value: Any, ordered: bool = False) -> tuple[float, float]:
    try:
        items = None if isinstance(value, str | bytes) else list(value)
    except TypeError:
        items = None
    if items is None or len(items) != 2:
        raise SpecTypeError(f"{name} must be a pair of numbers, got {value!r}")
    a, b = (_PAIR_ITEM(name, v) for v in items)
    if ordered and not a < b:
        raise ValueError(f"{name} must satisfy low < high, got {value!r}")
    return (a, b)


def dubins_gap() -> DubinsSpec:
    """latent-cbf-paper §6.1: two obstacles with a gap between them and a goal at x = 1.3."""
    return DubinsSpec(
        name="dubins-gap",
        version=1,
        integrator="rk4",
        dt=0.1,
        speed=1.0,
        max_turn_rate=2.0,
        obstacles=(Circle(0.25, 0.65, 0.5), Circle(0.25, -0.65, 0.5)),
        show_obstacles=True,
        goal_x=1.3,
        goal_y_range=(-0.6, 0.6),
    )


def dubins_gap_workspace() -> DubinsSpec:
    """`dubins_gap` where leaving the arena is also a failure (``fail_outside_bounds``)."""
    return dubins_gap().replace(name="dubins-gap-workspace", fail_outside_bounds=True)


def dubins_anysafe() -> DubinsSpec:
    """anysafe-paper §V-A: one invisible failure disc (radius 0.5) centred at the constraint."""
    return DubinsSpec(
        name="dubins-anysafe",
        version=1,
        integrator="euler",
        dt=0.05,
        speed=1.0,
        max_turn_rate=1.25,
        obstacles=(),
        show_obstacles=False,
        constraint=(0.0, 0.0),
        constraint_radius=0.5,
    )
