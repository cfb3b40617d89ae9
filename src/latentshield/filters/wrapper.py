"""`SafetyFilterWrapper`: a gymnasium wrapper that filters any policy's actions.

``reset`` resets the inner env and then the filter (``filter.reset(obs)``); ``step(action)``
calls ``filter(last_obs, action)`` — `action` is the nominal action (A,) or chunk (H, A) chosen
from the last observation — steps the inner env with the executed action and adds
``info["filter"] = FilterInfo.as_dict()`` (a JSON-ready dict; ``info["filter"]["action"]`` is
what the env received). Observations, rewards and flags pass through unchanged.

Observations are checked by the filter at ``reset`` and before every ``step``
(`SafetyFilter.check_obs`): an env whose images are not uint8 (S, S, 3) in [0, 255], or whose
proprio is not finite, raises `FilterInputError` naming the key before any action is chosen or
the inner env is stepped.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from latentshield.filters.base import SafetyFilter


class SafetyFilterWrapper(gym.Wrapper):
    """Filter every action of a gymnasium env through a `SafetyFilter`."""

    def __init__(self, env: gym.Env, safety_filter: SafetyFilter) -> None:
        super().__init__(env)
        if not isinstance(safety_filter, SafetyFilter):
            raise TypeError(f"safety_filter must be a SafetyFilter, got "
                            f"{type(safety_filter).__name__}")
        shape = getattr(env.action_space, "shape", None)
        if shape != (safety_filter.action_dim,):
            raise ValueError(f"env action space shape {shape} does not match the filter's "
                             f"action dim ({safety_filter.action_dim},)")
        self.safety_filter = safety_filter
        self._obs: Any = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.safety_filter.reset(obs)
        self._obs = obs
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        executed, filter_info = self.safety_filter(self._obs, action)
        obs, reward, terminated, truncated, info = self.env.step(executed)
        info = dict(info)
        info["filter"] = filter_info.as_dict()
        self._obs = obs
        return obs, reward, terminated, truncated, info
