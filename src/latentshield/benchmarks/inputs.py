"""The checks a benchmark makes of its inputs: an env's action (real numbers of the action
space's shape, finite, normalised to [-1, 1] and never clipped) and reset options, and the
format tag of a recorded spec."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["normalised_action", "reset_options", "spec_record"]


def spec_record(data: Mapping[str, Any], fmt: str, what: str) -> dict[str, Any]:
    """A copy of the recorded spec `data` without its ``format`` tag, or a `ValueError` when
    the tag is not `fmt` (`what` names the expected kind, e.g. "Dubins spec")."""
    data = dict(data)
    got = data.pop("format", None)
    if got != fmt:
        raise ValueError(f"not a {what}: format is {got!r}, expected {fmt!r}")
    return data


def reset_options(options: Mapping[str, Any] | None, valid: tuple[str, ...]) -> tuple[Any, ...]:
    """The values of the reset options `valid`, in that order (None where not given), or a
    `ValueError` naming any other key and the valid ones."""
    options = dict(options or {})
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; valid options are {list(valid)}")
    return tuple(options.get(name) for name in valid)


def normalised_action(action: Any, dim: int, unit: str) -> np.ndarray:
    """`action` → float64 (dim,), or a `TypeError` (not real numbers) / `ValueError` (wrong
    shape, non-finite, outside [-1, 1]). A one-dimensional space also takes a scalar. `unit`
    says what a normalised action means, for the out-of-range message (e.g. "1.0 = 1.25 rad/s").
    """
    if isinstance(action, str | bytes):
        raise TypeError(f"action must be numbers, got the text {action!r}")
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError):
        raise TypeError(f"action must be numbers, got {type(action).__name__}") from None
    if raw.dtype.kind not in "iuf":  # bool, complex, text, objects
        raise TypeError(f"action must be real numbers, got {action!r} (dtype {raw.dtype})")
    a = raw.astype(np.float64)
    fits = a.size == 1 and a.ndim <= 1 if dim == 1 else a.shape == (dim,)
    if not fits:
        raise ValueError(f"action must have shape ({dim},), got shape {a.shape}")
    a = a.reshape(dim)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist()}")
    if np.any(np.abs(a) > 1.0):
        raise ValueError(f"action {a.tolist()} lies outside [-1, 1]; actions are normalised "
                         f"({unit}) and are not clipped")
    return a
