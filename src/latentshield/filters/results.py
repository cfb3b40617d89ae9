"""Typed results of the closed-loop filter evaluation: `FilterRow` and `FilterEvaluation`.

A row is one filter scheme on one value function: `kind`, the filter class's ``kind`` (``none``,
``least_restrictive``, ``sampled_cbf``, ``model_based_cbf``; any other string is a caller's own
filter, named by it); `value`, ``"oracle"`` for the ground truth (`filters.oracle`), else a
learned value's tag (e.g. the demo's ``"gp"``) or None; `alpha`, the CBF rate (None for a row
that is not a CBF); `eps`, the ε of its test (metres for an oracle row) or None.

Its `name`, the row's key in `evaluate_filters`' output and in metrics files, is built here and
nowhere else: ``none``, ``lr``, ``cbf_a0.7``, ``cbf_mb_a0.85`` (its *scheme*), or for an oracle
row ``oracle_<scheme>_eps<ε>`` (``oracle_cbf_a0.7_eps0.05``); a learned value's tag and ε are
not in it (one evaluation, one learned value at one ε). `FilterRow.parse` reads a name back.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Any

__all__ = ["ORACLE", "SCHEMES", "FilterEvaluation", "FilterRow"]

#: The standard schemes: the short name a row is named by → the filter kind.
SCHEMES = {"none": "none", "lr": "least_restrictive", "cbf": "sampled_cbf",
           "cbf_mb": "model_based_cbf"}
_SHORT = {kind: short for short, kind in SCHEMES.items()}
#: The `FilterRow.value` of a row scored with the ground truth.
ORACLE = "oracle"

_SCHEME = re.compile(r"(?P<short>cbf_mb|cbf|lr|none)(?:_a(?P<alpha>[^_]+))?")


def _number(text: str | None) -> float | None:
    try:
        return None if text is None else float(text)
    except ValueError:
        return None


@dataclass(frozen=True)
class FilterRow:
    """One row of the closed-loop table (see the module docstring)."""

    kind: str
    value: str | None = None
    alpha: float | None = None
    eps: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or not self.kind:
            raise ValueError(f"a filter row's kind must be a non-empty str, got {self.kind!r}")

    @property
    def scheme(self) -> str:
        """The name of the row's filter scheme, whatever value it reads: ``cbf_a0.7``."""
        short = _SHORT.get(self.kind, self.kind)
        return short if self.alpha is None else f"{short}_a{self.alpha:g}"

    @property
    def name(self) -> str:
        """The row's key: its scheme, or ``oracle_<scheme>_eps<ε>`` for an oracle row
        (``oracle_<scheme>`` for one without ε, as `filters.oracle.oracle_filters` names them)."""
        if self.value != ORACLE:
            return self.scheme
        return f"oracle_{self.scheme}" + ("" if self.eps is None else f"_eps{float(self.eps):g}")

    def oracle(self, eps: float) -> FilterRow:
        """The oracle twin of this row at ε (metres): the same scheme on the ground truth."""
        if self.value == ORACLE:
            raise ValueError(f"{self.name!r} is already an oracle row")
        return dataclasses.replace(self, value=ORACLE, eps=float(eps))

    @classmethod
    def parse(cls, name: str) -> FilterRow:
        """The row named `name` (its `value` ``"oracle"`` or None, `eps` that of an oracle row).

        A name outside the standard schemes is a caller's own row, of kind `name`. `ValueError`
        unless the row's `name` is `name` again.
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"a filter row name must be a non-empty str, got {name!r}")
        m = _SCHEME.fullmatch(name)
        if name.startswith(f"{ORACLE}_"):
            scheme, sep, eps = name.removeprefix(f"{ORACLE}_").rpartition("_eps")
            if not sep or _number(eps) is None:
                scheme, eps = name.removeprefix(f"{ORACLE}_"), None
            row = dataclasses.replace(cls.parse(scheme), value=ORACLE, eps=_number(eps))
        elif m is not None and (m["alpha"] is None or _number(m["alpha"]) is not None):
            row = cls(SCHEMES[m["short"]], alpha=_number(m["alpha"]))
        else:
            row = cls(name)
        if row.name != name:
            raise ValueError(f"{name!r} is not a filter row name (it reads as {row.name!r})")
        return row


@dataclass(frozen=True)
class FilterEvaluation:
    """What `evaluate_filters` returns. rows: the rows, in order; by row name: metrics
    (`filter_metrics`), episodes (per-episode outcomes) and trajectories (per-episode arrays;
    None unless recorded); spec: the spec episodes ran on; env: its benchmark name;
    env_overrides: those applied to the value run's spec (`evaluation_spec`); seed; policy: the
    nominal's name; action_scale: physical units per normalised action unit."""

    rows: tuple[FilterRow, ...]
    metrics: dict[str, dict[str, Any]]
    episodes: dict[str, list[dict[str, Any]]]
    spec: Any
    env: str
    env_overrides: dict[str, Any]
    seed: int
    policy: str
    action_scale: float
    trajectories: dict[str, list[dict[str, Any]]] | None = None

    @property
    def max_steps(self) -> int:
        """The step limit the episodes ran under."""
        return int(self.spec.max_steps)

    def to_dict(self) -> dict[str, Any]:
        """{"filters": metrics, "episodes", "spec" (its dict), "env", "env_overrides" (tuples
        as lists), "seed", "max_steps", "policy", "action_scale"[, "trajectories"]}."""
        out: dict[str, Any] = {
            "filters": dict(self.metrics), "episodes": dict(self.episodes),
            "spec": self.spec.to_dict(), "env": self.env,
            "env_overrides": {k: list(v) if isinstance(v, tuple) else v
                              for k, v in self.env_overrides.items()},
            "seed": self.seed, "max_steps": self.max_steps, "policy": self.policy,
            "action_scale": self.action_scale}
        if self.trajectories is not None:
            out["trajectories"] = dict(self.trajectories)
        return out
