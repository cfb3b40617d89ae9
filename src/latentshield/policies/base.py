"""Policies that read privileged simulator information: the `PrivilegedPolicy` protocol.

A demonstrator such as `latentshield.benchmarks.dubins.mppi.MPPIPolicy` (a benchmark's
``demonstrator``) plans on the true state and the goal, which the observation dict does not
carry. It declares ``needs_info = True`` and implements ``act(obs, info)``;
`latentshield.data.collect.run_episode` then calls ``policy.act(obs, info)`` with the ``info``
dict the env returned for the same time step, instead of ``policy(obs)``.

A policy may also declare ``default_env_overrides``, a mapping of benchmark spec fields (e.g.
the start distribution it was designed for). `latentshield.data.collect.collect` applies them
*under* the caller's ``env_overrides``: a key the caller gives wins. They are recorded in the
store like any other override.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class PrivilegedPolicy(Protocol):
    """A `latentshield.data.policies.Policy` that acts on ``(obs, info)``.

    ``reset(seed)`` starts an episode (the seed fixes everything random in it);
    ``act(obs, info)`` maps the observation and the env's privileged ``info`` of the same step
    to an action (A,). ``__call__(obs)`` may raise, since the observation alone is not enough.
    """

    name: str
    needs_observation: bool
    needs_info: bool
    default_env_overrides: Mapping[str, Any]

    def reset(self, seed: int | None) -> None: ...

    def act(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> np.ndarray: ...

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray: ...


def info_state(info: Mapping[str, Any]) -> np.ndarray:
    """The privileged state ``info["state"]`` as (3,) float64; `ValueError` unless it is 3
    finite numbers."""
    state = np.asarray(info["state"], dtype=np.float64).reshape(-1)
    if state.shape != (3,) or not np.all(np.isfinite(state)):
        raise ValueError(f"info['state'] must be 3 finite numbers, got {info['state']!r}")
    return state


def check_unit_box(space: Any, dim: int, who: str) -> None:
    """`ValueError` ("<who> needs a (dim,) Box action space on [-1, 1], got …") unless `space`
    is None or a (dim,) Box on [-1, 1]."""
    if space is None:
        return
    low = np.asarray(getattr(space, "low", np.nan), dtype=np.float64)
    high = np.asarray(getattr(space, "high", np.nan), dtype=np.float64)
    if (getattr(space, "shape", None) != (dim,) or not np.all(low == -1.0)
            or not np.all(high == 1.0)):
        raise ValueError(f"{who} needs a ({dim},) Box action space on [-1, 1], got {space!r}")
