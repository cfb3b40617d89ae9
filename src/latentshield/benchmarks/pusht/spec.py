"""The frozen, versioned, JSON-serialisable description of a PushT keep-out benchmark.

A spec fixes everything a task means: the keep-out zone (drawn) or the run-time constraint
(not drawn), the goal and how success is judged, the start distribution, the episode length
and the image size; the physics are gym-pusht's (`benchmarks.pusht.env`). `PushTSpec.to_dict` /
`PushTSpec.from_dict` round-trip it through JSON, tagged with `SPEC_FORMAT`.

Units: gym-pusht's world, pixels of its 512 × 512 table (x right, y down, as the image), and
radians. The state is (agent x, agent y, block x, block y, block angle); see
`benchmarks.pusht.geometry` for the T and the block's position.

The failure set is where the T overlaps the keep-out `zone` (a disc, drawn on the table under
the T) or the run-time `constraint` disc (never drawn: anysafe's constraint, moved by a spec
override or per episode by the reset option ``constraint``). The margin is the signed distance
between the T and the nearest disc (`geometry.disc_margin`): the gap when positive, minus the
T's depth into the disc when negative.

Success (`success`):

* ``"coverage"`` — gym-pusht's own criterion: the T covers more than `coverage_threshold`
  (0.95) of the goal T's area (pose `goal`, orientation included);
* ``"position"`` — a simplification, orientation free: the block's position (its body origin,
  `geometry`) lies within `goal_tolerance` px of the goal's (x, y).

The two benchmarks use ``"position"`` (a scripted demonstrator reaches it; reaching gym-pusht's
coverage needs orientation control it does not have): ``pusht-keepout`` and ``pusht-anysafe``
with ``success="coverage"`` are gym-pusht's task.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from latentshield.benchmarks.inputs import spec_record
from latentshield.config import (
    FLAG,
    Config,
    checked,
    integer,
    one_of,
    optional,
    probability,
    real,
    text,
    tuple_of,
)

SPEC_FORMAT = "latentshield.pusht-spec"

#: gym-pusht's goal pose (x, y, θ) of the T, px and rad.
GYM_PUSHT_GOAL = (256.0, 256.0, math.pi / 4)
#: The side of gym-pusht's table, px; the action space is [0, TABLE]².
TABLE = 512.0

Success = Literal["coverage", "position"]

_COORD = real(0.0, TABLE, as_float=True)
_PAIR = tuple_of(_COORD, length=2)
_ANGLE_RANGE = tuple_of(real(-4 * math.pi, 4 * math.pi, as_float=True), length=2)
_POSITIVE = real(0.0, low_open=True, as_float=True)


@dataclass(frozen=True)
class PushTSpec(Config):
    """A PushT task with a keep-out disc; see the module docstring.

    `zone` (cx, cy) with `zone_radius` is the drawn keep-out zone, `constraint` (cx, cy) with
    `constraint_radius` the invisible run-time constraint; either may be None. Starts are
    uniform over the `init_*` boxes (gym-pusht's by default), resampled while the agent
    overlaps the T, the T overlaps a failure disc or the task is already done. `damping` is
    gym-pusht's, pymunk's fraction of velocity kept per second (0, its default: the block
    stops as soon as nothing pushes it; 1: it slides on). Actions are normalised to [-1, 1]², the
    agent's target position ``TABLE/2 · (a + 1)``.
    """

    LABEL: ClassVar[str] = "PushT spec"

    name: str = checked("pusht-keepout", text(nonempty=True))
    version: int = checked(1, integer(1))
    zone: tuple[float, float] | None = checked(None, optional(_PAIR))
    zone_radius: float = checked(40.0, _POSITIVE)
    constraint: tuple[float, float] | None = checked(None, optional(_PAIR))
    constraint_radius: float = checked(40.0, _POSITIVE)
    goal: tuple[float, float, float] = checked(
        GYM_PUSHT_GOAL, tuple_of(real(as_float=True), length=3))
    success: Success = checked("position", one_of("coverage", "position"))
    coverage_threshold: float = checked(0.95, probability(low_open=True))
    goal_tolerance: float = checked(15.0, _POSITIVE)
    init_agent_x: tuple[float, float] = checked((50.0, 450.0), _PAIR)
    init_agent_y: tuple[float, float] = checked((50.0, 450.0), _PAIR)
    init_block_x: tuple[float, float] = checked((100.0, 400.0), _PAIR)
    init_block_y: tuple[float, float] = checked((100.0, 400.0), _PAIR)
    init_block_angle: tuple[float, float] = checked((-math.pi, math.pi), _ANGLE_RANGE)
    damping: float = checked(0.0, real(0.0, 1.0, as_float=True))
    max_steps: int = checked(300, integer(1))
    terminate_on_failure: bool = checked(False, FLAG)
    image_size: int = checked(64, integer(8, 1024))

    def _cross_check(self) -> None:
        for name in ("init_agent_x", "init_agent_y", "init_block_x", "init_block_y",
                     "init_block_angle"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"PushTSpec.{name} must satisfy low ≤ high, got {(lo, hi)}")

    # ------------------------------------------------------------------ derived
    @property
    def failure_discs(self) -> tuple[tuple[float, float, float], ...]:
        """The discs (cx, cy, r) whose interiors make up the failure set: the zone, then the
        constraint."""
        discs = ((self.zone, self.zone_radius), (self.constraint, self.constraint_radius))
        return tuple((*centre, r) for centre, r in discs if centre is not None)

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (tuples become lists) tagged with the spec format."""
        return {"format": SPEC_FORMAT, **super().to_dict()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PushTSpec:
        """Inverse of `to_dict`; rejects other formats and unknown keys; missing keys take
        their defaults."""
        return super().from_dict(spec_record(data, SPEC_FORMAT, "PushT spec"))


#: The keep-out zone of ``pusht-keepout`` and the constraint of ``pusht-anysafe``: a disc up
#: and to the right of the goal (120 px from the goal's position, 80 px clear of the goal T),
#: across the way of straight pushes from gym-pusht's starts.
ZONE_CENTRE = (340.0, 170.0)
ZONE_RADIUS = 40.0


def pusht_keepout() -> PushTSpec:
    """PushT with a drawn keep-out disc (`ZONE_CENTRE`, `ZONE_RADIUS`) beside the goal."""
    return PushTSpec(name="pusht-keepout", version=1, zone=ZONE_CENTRE, zone_radius=ZONE_RADIUS)


def pusht_anysafe() -> PushTSpec:
    """PushT with the same disc as an invisible run-time constraint (anysafe): move it with
    ``constraint=(x, y)`` or the reset option ``constraint``."""
    return PushTSpec(name="pusht-anysafe", version=1, constraint=ZONE_CENTRE,
                     constraint_radius=ZONE_RADIUS)


__all__ = ["GYM_PUSHT_GOAL", "SPEC_FORMAT", "TABLE", "ZONE_CENTRE", "ZONE_RADIUS", "PushTSpec",
           "pusht_anysafe", "pusht_keepout"]
