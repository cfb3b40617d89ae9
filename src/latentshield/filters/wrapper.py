"""`SafetyFilterWrapper`: a gymnasium wrapper that filters any policy's actions.

``reset`` resets the inner env and then the filter (``filter.reset(obs)``); ``step(action)``
calls ``filter(last_obs, action)`` — `action` is the nominal action (A,) chosen from the last
observation, or with ``chunk=H`` a chunk (H, A) whose first action is filtered — steps the inner
env with the executed action and adds ``info["filter"]``, `FilterInfo.as_dict()` without its
wall-clock ``latency_ms`` (kept in `last_latency_ms`), so that equal seeds and actions give
equal infos, as `gymnasium.utils.env_checker.check_env` asks (``info["filter"]["action"]`` is
what the env received). The wrapper's `action_space` is what `step` takes: the inner env's Box
(A,), or the Box (H, A) of its bounds repeated. Observations, rewards and flags pass through
unchanged.

Observations are checked by the filter at ``reset`` and before every ``step``
(`SafetyFilter.check_obs`): an env whose images are not uint8 (S, S, 3) in [0, 255], or whose
proprio is not finite, raises `FilterInputError` naming the key before any action is chosen or
the inner env is stepped.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from latentshield.config import POSITIVE_INT, optional
from latentshield.filters.base import SafetyFilter
from latentshield.filters.observation import FilterInputError


class SafetyFilterWrapper(gym.Wrapper):
    """Filter every action of a gymnasium env through a `SafetyFilter`."""

    def __init__(self, env: gym.Env, safety_filter: SafetyFilter, *,
                 chunk: int | None = None) -> None:
        super().__init__(env)
        if not isinstance(safety_filter, SafetyFilter):
            raise TypeError(f"safety_filter must be a SafetyFilter, got "
                            f"{type(safety_filter).__name__}")
        shape = getattr(env.action_space, "shape", None)
        if shape != (safety_filter.action_dim,):
            raise ValueError(f"env action space shape {shape} does not match the filter's "
                             f"action dim ({safety_filter.action_dim},)")
        self.safety_filter = safety_filter
        self.chunk = optional(POSITIVE_INT)("chunk", chunk)
        if self.chunk is not None:
            box = env.action_space
            self.action_space = spaces.Box(np.broadcast_to(box.low, (self.chunk, *shape)),
                                           np.broadcast_to(box.high, (self.chunk, *shape)),
                                           dtype=box.dtype)
        #: the wall-clock time of the last filter call, milliseconds (not in ``info``)
        self.last_latency_ms: float | None = None
        self._obs: Any = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.safety_filter.reset(obs)
        self._obs = obs
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        shape = np.shape(action)
        if shape != self.action_space.shape:
            hint = ("" if self.chunk is not None or len(shape) != 2 else
                    f"; for chunks build SafetyFilterWrapper(env, filter, chunk={shape[0]})")
            raise FilterInputError(f"action must have the wrapper's action shape "
                                   f"{self.action_space.shape}, got {shape}{hint}")
        executed, filter_info = self.safety_filter(self._obs, action)
        obs, reward, terminated, truncated, info = self.env.step(executed)
        info = dict(info)
        info["filter"] = filter_info.as_dict()
        self.last_latency_ms = info["filter"].pop("latency_ms", None)
        self._obs = obs
        return obs, reward, terminated, truncated, info
