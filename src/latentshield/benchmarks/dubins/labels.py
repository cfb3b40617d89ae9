"""Failure labels and margins of privileged states under a spec: relabelling recorded data.

Shapes: N rows (steps), E episodes.

A store records the labels (``failure``, ``margin``) of the spec it was collected with, but its
privileged states fix the labels under any other failure set over the same arena. The labels of
the workspace variant (``fail_outside_bounds``) of a store collected with the default
``dubins-gap`` — same images, same dynamics — are therefore `store_labels(store,
spec.replace(fail_outside_bounds=True))`, with no re-collection. Labels are computed as the
environment computes them: margin = `dynamics.margin` in float64, failure = margin < 0, and the
margin then stored as float32.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from latentshield.benchmarks.dubins import dynamics
from latentshield.benchmarks.dubins.spec import DubinsSpec


@dataclass(frozen=True)
class Labels:
    """failure (N,) bool and margin (N,) float32 of N privileged states (negative in failure)."""

    failure: np.ndarray
    margin: np.ndarray


def state_labels(spec: DubinsSpec, states) -> Labels:
    """The labels of privileged states (N, 3) = (x, y, θ) under `spec`."""
    if not isinstance(spec, DubinsSpec):
        raise TypeError(f"spec must be a DubinsSpec, got {type(spec).__name__}")
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"states must be (N, 3) = (x, y, θ), got shape {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError("states must be finite")
    m = np.asarray(dynamics.margin(spec, s), dtype=np.float64)
    return Labels(failure=m < 0, margin=m.astype(np.float32))


def store_labels(store, spec: DubinsSpec, episodes: Sequence[int] | np.ndarray | None = None
                 ) -> Labels:
    """The labels under `spec` of every row of `store` (an `EpisodeStore`), or of the rows of
    `episodes` (E,) concatenated in that order (the order of `margins.encode.episode_features`).
    """
    if episodes is None:
        states = store.read("state")
    else:
        ids = np.asarray(episodes, dtype=np.int64)
        if ids.ndim != 1:
            raise ValueError("episodes must be a 1-D list of episode indices")
        parts = [store.episode(int(i), ("state",))["state"] for i in ids]
        states = np.concatenate(parts) if parts else np.zeros((0, 3))
    return state_labels(spec, states)


__all__ = ["Labels", "state_labels", "store_labels"]
