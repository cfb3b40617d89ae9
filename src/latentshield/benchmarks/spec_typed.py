"""`SpecTyped`: what every benchmark of one spec class writes the same way.

A benchmark (`benchmarks.base.Benchmark`) takes the spec it works on in every method. The
members here check that spec's class, read it from a dict, and set or read its run-time
constraint disc (a ``constraint`` centre and a ``constraint_radius`` field), and they check the
states and the history length that `Benchmark.history` takes. A subclass sets ``spec_type`` and
``state_names``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np


class SpecTyped:
    """Spec checks and the constraint accessors of a benchmark over ``spec_type``."""

    spec_type: ClassVar[type]
    state_names: ClassVar[tuple[str, ...]]

    def _spec(self, spec: Any) -> Any:
        if not isinstance(spec, self.spec_type):
            raise TypeError(f"spec must be a {self.spec_type.__name__}, got "
                            f"{type(spec).__name__}")
        return spec

    def spec_from_dict(self, data: Mapping[str, Any]) -> Any:
        return self.spec_type.from_dict(dict(data))

    def with_constraint(self, spec: Any, centre: tuple[float, float], radius: float) -> Any:
        return self._spec(spec).replace(constraint=(float(centre[0]), float(centre[1])),
                                        constraint_radius=float(radius))

    def constraint_radius(self, spec: Any) -> float:
        return float(self._spec(spec).constraint_radius)

    def constraint_centre(self, spec: Any) -> tuple[float, float] | None:
        return self._spec(spec).constraint

    def _history_states(self, states: np.ndarray, length: int) -> np.ndarray:
        """`states` as finite float64 (N, D), D = len(state_names), after checking that
        `length` (a history's) is a positive integer."""
        states = np.asarray(states, dtype=np.float64)
        d = len(self.state_names)
        if states.ndim != 2 or states.shape[1] != d:
            raise ValueError(f"states must be (N, {d}), got {states.shape}")
        if not np.isfinite(states).all():
            raise ValueError("states must be finite")
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise ValueError(f"history must be a positive integer, got {length!r}")
        return states


__all__ = ["SpecTyped"]
