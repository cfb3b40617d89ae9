"""`SafetyFilterStep`: a safety filter shaped like a LeRobot processor step.

A LeRobot processor step is called on a *transition*, a dict with keys such as
``observation`` (``{"observation.images.<cam>": float (B, 3, H, W) in [0, 1],
"observation.state": (B, D), ...}``), ``action`` and ``complementary_data``, and returns the
transformed transition. `SafetyFilterStep` filters the transition's action given its
observation::

    step = SafetyFilterStep(filt, action_stats=dataset_stats["action"])
    step.reset()                      # at an episode's start (or reset(obs_0))
    out = step({"observation": obs, "action": action})   # action (A,) or (1, A)
    out["action"]                     # the filtered action, same type, shape and space
    out["complementary_data"]["safety_filter"]           # FilterInfo.as_dict()

The observation becomes the library's (`to_library_observation`): the image float
channels-first [0, 1] → uint8 (S, S, 3) (resized to the filter's image size when it has one),
``observation.state`` → ``proprio`` (P,). The action is taken to be in the policy's normalised
space when `action_stats` are given (unnormalised into the env's [-1, 1] before filtering and
the filtered action re-normalised, so later steps see the space they expect), else in the env's
units. An action the filter leaves unchanged is written back exactly as it came. Observations
the transition carries normalised are unnormalised first with `observation_stats`. The filter
is stateful over an episode: batches of more than one are refused.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from latentshield.filters.base import SafetyFilter
from latentshield.filters.observation import FilterInputError
from latentshield.policies.lerobot import (
    ACTION_KEY,
    IMAGE_PREFIX,
    STATE_KEY,
    LeRobotStats,
    resize_images,
)

__all__ = ["COMPLEMENTARY_KEY", "SafetyFilterStep", "to_library_observation"]

#: where the step puts the filter's `FilterInfo.as_dict()` in ``complementary_data``
COMPLEMENTARY_KEY = "safety_filter"


def _key(transition: Mapping[Any, Any], name: str) -> Any:
    """The key of `transition` equal to `name` (LeRobot's ``TransitionKey`` is a str enum)."""
    return next((k for k in transition if k == name), name)


def _image_key(observation: Mapping[str, Any]) -> str:
    keys = [k for k in observation if str(k).startswith(IMAGE_PREFIX)]
    if len(keys) != 1:
        raise FilterInputError(
            f"the observation holds {len(keys)} camera images {keys}; name the one the filter "
            "sees with observation_key_map={'image': KEY}")
    return keys[0]


def _unbatch(value: Any, key: str, ndim: int) -> torch.Tensor:
    """A tensor of `ndim` dims from `value` with at most a leading batch of one."""
    t = value.detach().cpu() if isinstance(value, torch.Tensor) else torch.as_tensor(
        np.asarray(value))
    if t.ndim == ndim + 1:
        if t.shape[0] != 1:
            raise FilterInputError(f"{key}: a safety filter follows one episode, got a batch of "
                                   f"{t.shape[0]}")
        t = t[0]
    if t.ndim != ndim:
        raise FilterInputError(f"{key} must have {ndim} dims (or a batch of one in front), got "
                               f"shape {tuple(t.shape)}")
    return t


def _image(value: Any, key: str, size: int | None) -> np.ndarray:
    """LeRobot image (1?, 3, H, W), float in [0, 1] or uint8 → uint8 (S, S, 3)."""
    t = _unbatch(value, key, 3)
    if t.shape[0] != 3:
        raise FilterInputError(f"{key} must be channels-first (3, H, W), got {tuple(t.shape)}")
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    elif t.is_floating_point():
        t = t.float()
        low, high = float(t.min()), float(t.max())
        if not (np.isfinite(low) and np.isfinite(high)) or low < -1e-6 or high > 1 + 1e-6:
            raise FilterInputError(
                f"{key} must be a float image in [0, 1], got values in [{low:.3g}, {high:.3g}] "
                "(normalised? give observation_stats or place the step before the normaliser)")
    else:
        raise FilterInputError(f"{key} must be float in [0, 1] or uint8, got {t.dtype}")
    t = resize_images(t.clamp(0.0, 1.0).unsqueeze(0), None if size is None else (size, size))[0]
    return (t * 255.0).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()


def to_library_observation(observation: Mapping[str, Any], key_map: Mapping[str, str | None], *,
                           stats: LeRobotStats | None = None,
                           image_size: int | None = None) -> dict[str, np.ndarray]:
    """A LeRobot observation (batch of one) → the library's ``{"image": uint8 (S, S, 3),
    "proprio": float32 (P,), ...}``.

    key_map: library key → LeRobot key (``image`` None: the only ``observation.images.*`` key);
    features in `stats` are unnormalised first; other mapped keys become float32 arrays without
    their batch dim. An observation already in the library's form passes through.
    """
    if not isinstance(observation, Mapping):
        raise FilterInputError(f"the transition's observation must be a mapping, got "
                               f"{type(observation).__name__}")
    if "image" in observation and "proprio" in observation:
        return dict(observation)
    stats = stats or LeRobotStats(None)
    out: dict[str, np.ndarray] = {}
    for ours, theirs in key_map.items():
        theirs = _image_key(observation) if ours == "image" and theirs is None else theirs
        if theirs not in observation:
            raise FilterInputError(f"the observation has no {theirs!r} (for the filter's "
                                   f"{ours!r}); it holds {sorted(map(str, observation))}")
        value = observation[theirs]
        if theirs in stats:
            value = stats.unnormalize(theirs, torch.as_tensor(np.asarray(
                value.detach().cpu() if isinstance(value, torch.Tensor) else value)))
        if ours == "image":
            out["image"] = _image(value, theirs, image_size)
        else:
            out[ours] = _unbatch(value, theirs, 1).float().numpy().astype(np.float32)
    return out


class SafetyFilterStep:
    """A `SafetyFilter` as a LeRobot processor step (see the module docstring).

    safety_filter: the filter. action_stats: LeRobot stats of the action (``{"mean", "std"}``
    or ``{"min", "max"}``, (A,) each), `action_mode` choosing between them when both are there;
    None: actions come in the env's [-1, 1] units. observation_stats: feature key → stats of
    observation features the transition carries normalised. observation_key_map: library key →
    LeRobot key, default ``{"image": None, "proprio": "observation.state"}`` (None: the one
    camera present); add e.g. ``"state"`` for an oracle filter. info_key: the name under
    ``complementary_data``.
    """

    def __init__(self, safety_filter: SafetyFilter, *,
                 action_stats: Mapping[str, Any] | None = None, action_mode: Any = None,
                 observation_stats: Mapping[str, Mapping[str, Any]] | None = None,
                 observation_key_map: Mapping[str, str | None] | None = None,
                 info_key: str = COMPLEMENTARY_KEY) -> None:
        if not isinstance(safety_filter, SafetyFilter):
            raise TypeError(f"safety_filter must be a SafetyFilter, got "
                            f"{type(safety_filter).__name__}")
        self.safety_filter = safety_filter
        self.action_stats = LeRobotStats(
            None if action_stats is None else {ACTION_KEY: action_stats},
            None if action_mode is None else {ACTION_KEY: action_mode})
        self.observation_stats = LeRobotStats(observation_stats)
        key_map = {"image": None, "proprio": STATE_KEY} if observation_key_map is None else \
            dict(observation_key_map)
        if "image" not in key_map or "proprio" not in key_map:
            raise ValueError(f"observation_key_map must map 'image' and 'proprio', got "
                             f"{key_map}")
        self.observation_key_map = key_map
        self.info_key = str(info_key)
        self._pending_reset = True
        #: the last call's `FilterInfo`
        self.last_info = None

    def observation(self, observation: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The transition's observation as the filter's (`to_library_observation`)."""
        return to_library_observation(observation, self.observation_key_map,
                                      stats=self.observation_stats,
                                      image_size=self.safety_filter.image_size)

    def reset(self, observation: Mapping[str, Any] | None = None) -> None:
        """Start an episode: reset the filter at `observation` (LeRobot's or the library's
        form), or, without one (LeRobot pipelines call ``reset()``), at the next call's."""
        if observation is None:
            self._pending_reset = True
            return
        self.safety_filter.reset(self.observation(observation))
        self._pending_reset = False

    def __call__(self, transition: Mapping[Any, Any]) -> dict[Any, Any]:
        """transition with ``observation`` and ``action`` ((A,) or (1, A), tensor or array) →
        a new transition: the filtered action in the same type, dtype, device, shape and space,
        ``complementary_data[info_key]`` = `FilterInfo.as_dict()`; other entries as they are."""
        obs_key, act_key = _key(transition, "observation"), _key(transition, "action")
        if transition.get(obs_key) is None or transition.get(act_key) is None:
            raise FilterInputError("SafetyFilterStep needs a transition with 'observation' and "
                                   "'action'")
        obs = self.observation(transition[obs_key])
        raw = transition[act_key]
        nominal = self.action_stats.unnormalize(ACTION_KEY, _unbatch(raw, "action", 1).float())
        if self._pending_reset:
            self.safety_filter.reset(obs)
            self._pending_reset = False
        executed, info = self.safety_filter(obs, nominal.numpy())
        self.last_info = info
        if info.intervened:
            action = self.action_stats.normalize(ACTION_KEY, torch.from_numpy(executed))
            raw = self._like(action, raw)
        comp_key = _key(transition, "complementary_data")
        comp = {**(transition.get(comp_key) or {}), self.info_key: info.as_dict()}
        return {**transition, act_key: raw, comp_key: comp}

    @staticmethod
    def _like(action: torch.Tensor, like: Any) -> Any:
        """`action` (A,) in the type, dtype, device and shape of `like`."""
        if isinstance(like, torch.Tensor):
            return action.to(dtype=like.dtype, device=like.device).reshape(like.shape)
        arr = np.asarray(like)
        return action.numpy().astype(arr.dtype if arr.dtype.kind == "f" else np.float32
                                     ).reshape(arr.shape)

    # LeRobot's ProcessorStep interface beyond __call__ and reset
    def get_config(self) -> dict[str, Any]:
        """JSON-ready settings (LeRobot's ``get_config``)."""
        return {"filter": self.safety_filter.kind, "info_key": self.info_key,
                "observation_key_map": dict(self.observation_key_map),
                "action_stats": ACTION_KEY in self.action_stats}

    def state_dict(self) -> dict[str, torch.Tensor]:
        """No tensors of its own (the filter's networks live in its value run)."""
        return {}

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Nothing to load (see `state_dict`)."""

    def transform_features(self, features: Any) -> Any:
        """The step changes no feature's key or shape."""
        return features
