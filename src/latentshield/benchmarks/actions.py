"""The check every benchmark env makes of an action: real numbers of the action space's shape,
finite, normalised to [-1, 1] and never clipped."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["normalised_action"]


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
