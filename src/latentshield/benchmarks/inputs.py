"""The checks a benchmark makes of its inputs: an env's action (real numbers of the action
space's shape, finite, normalised to [-1, 1] and never clipped) and reset options, the format
tag of a recorded spec and the side of a rendered frame."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["image_side", "normalised_action", "reset_numbers", "reset_options", "spec_record"]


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


def reset_numbers(name: str, value: Any, n: int, valid: tuple[str, ...], what: str = ""
                  ) -> np.ndarray:
    """The reset option `name` as `n` finite numbers, float64 (n,) (a copy), or a `ValueError`
    naming the `valid` options; `what` follows the count in the message (e.g. " (x, y)")."""
    try:
        v = None if isinstance(value, str | bytes) else np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        v = None
    if v is None or v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"the reset option {name!r} must be {n} finite numbers{what}, got "
                         f"{value!r}; valid options are {list(valid)}")
    return v.copy()


def image_side(spec: Any, size: int | None) -> int:
    """The side S of a frame: `size`, or the spec's ``image_size`` when None; a `ValueError`
    unless an integer ≥ 8."""
    size = spec.image_size if size is None else size
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < 8:
        raise ValueError(f"size must be an integer ≥ 8, got {size!r}")
    return int(size)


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
