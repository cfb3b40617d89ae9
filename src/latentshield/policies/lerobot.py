"""LeRobot-style policies as the library's nominal policy, without importing ``lerobot``.

A LeRobot policy (``lerobot.policies.pretrained.PreTrainedPolicy``, a ``torch.nn.Module``) is
duck-typed here: ``reset()`` clears its action queue, ``select_action(batch) → (B, A)`` returns
one action per call (popped from a queue it refills with a predicted chunk) and
``predict_action_chunk(batch) → (B, H, A)`` predicts a whole chunk. Its batch holds
``observation.images.<cam>`` float32 (B, 3, H, W) in [0, 1], ``observation.state`` float32
(B, D) and optionally ``task`` (list[str]).

`LeRobotNominal` turns such an object into a nominal the filters, `SafetyFilterWrapper` and
``eval-filter`` take (`latentshield.data.policies.Policy`): ``nominal(obs) → (A,)`` (or the
chunk (H, A) with ``chunked=True``) for ``obs = {"image": uint8 (S, S, 3), "proprio": (P,)}``.
`load_lerobot_policy` imports a user factory ``MODULE:FACTORY``; ``eval-filter --policy
lerobot:MODULE:FACTORY`` goes through `lerobot_nominal`.

Normalisation (`LeRobotStats`) follows LeRobot's processors, per feature key: ``{"mean",
"std"}`` maps x → (x − mean) / (std + 1e-8) and back x → x·std + mean; ``{"min", "max"}`` maps
x → 2 (x − min) / (max − min) − 1 (max − min = 0 read as 1e-8) and back x → (x + 1) / 2 ·
(max − min) + min; mode ``IDENTITY`` leaves the feature alone. Dataset stats usually hold all
four numbers; the mode then comes from `modes` (by key or by LeRobot feature type ``STATE``,
``ACTION``, ``VISUAL``) or the policy's ``config.normalization_mapping``.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["ACTION_KEY", "DEFAULT_IMAGE_KEY", "IMAGE_PREFIX", "STATE_KEY", "LeRobotNominal",
           "LeRobotStats", "feature_type", "lerobot_nominal", "load_lerobot_policy",
           "observation_to_batch", "resize_images"]

IMAGE_PREFIX = "observation.images."
DEFAULT_IMAGE_KEY = "observation.images.top"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
MODES = ("MEAN_STD", "MIN_MAX", "IDENTITY")
EPS = 1e-8
#: how far past ±1 an unnormalised action may round before it is refused (it is then clipped)
RANGE_TOL = 1e-5


# ---------------------------------------------------------------------- normalisation
def feature_type(key: str) -> str:
    """LeRobot's feature type of a key: ``VISUAL`` (images), ``ACTION`` or ``STATE``."""
    if key.startswith(IMAGE_PREFIX) or key == "observation.image":
        return "VISUAL"
    return "ACTION" if key == ACTION_KEY else "STATE"


def _mode_name(mode: Any) -> str:
    name = str(getattr(mode, "value", mode)).upper()
    if name not in MODES:
        raise ValueError(f"unknown normalisation mode {mode!r}; valid modes are {list(MODES)}")
    return name


class LeRobotStats:
    """Per-feature normalisation stats in LeRobot's layout (see the module docstring).

    stats: feature key → ``{"mean", "std"}`` and/or ``{"min", "max"}`` (array-likes broadcast
    against the feature, e.g. (D,) for a state, (3, 1, 1) for images); modes: key or feature
    type → ``MEAN_STD`` / ``MIN_MAX`` / ``IDENTITY`` (strings or LeRobot's enum), needed for an
    entry holding both pairs.
    """

    def __init__(self, stats: Mapping[str, Mapping[str, Any]] | None,
                 modes: Mapping[str, Any] | None = None) -> None:
        self._modes = {str(k): _mode_name(v) for k, v in (modes or {}).items()}
        self._stats: dict[str, tuple[str, dict[str, torch.Tensor]]] = {}
        for key, entry in (stats or {}).items():
            if not isinstance(entry, Mapping):
                raise TypeError(f"stats[{key!r}] must be a mapping such as {{'mean': ..., "
                                f"'std': ...}}, got {type(entry).__name__}")
            self._stats[str(key)] = self._entry(str(key), entry)

    def _entry(self, key: str, entry: Mapping[str, Any]) -> tuple[str, dict[str, torch.Tensor]]:
        mode = self._modes.get(key, self._modes.get(feature_type(key)))
        has_std, has_mm = {"mean", "std"} <= set(entry), {"min", "max"} <= set(entry)
        if mode is None:
            if has_std and has_mm:
                raise ValueError(f"stats[{key!r}] hold both mean/std and min/max; say which "
                                 f"to use with modes={{{key!r}: 'MEAN_STD' or 'MIN_MAX'}}")
            if not (has_std or has_mm):
                raise ValueError(f"stats[{key!r}] need 'mean' and 'std' or 'min' and 'max', "
                                 f"got keys {sorted(entry)}")
            mode = "MEAN_STD" if has_std else "MIN_MAX"
        names = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"), "IDENTITY": ()}[mode]
        missing = [n for n in names if n not in entry]
        if missing:
            raise ValueError(f"stats[{key!r}] lack {missing} for mode {mode}")
        tensors = {}
        for n in names:
            t = torch.as_tensor(np.asarray(entry[n], dtype=np.float64), dtype=torch.float32)
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"stats[{key!r}][{n!r}] must be finite, got {t.tolist()}")
            tensors[n] = t
        return mode, tensors

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in self._stats and self._stats[key][0] != "IDENTITY"

    def keys(self) -> list[str]:
        """The feature keys that carry stats."""
        return list(self._stats)

    def _map(self, key: str, x: torch.Tensor, inverse: bool) -> torch.Tensor:
        """Feature `key` normalised (raw units → the policy's space) or, with `inverse`,
        unnormalised, in float32 by the stats of its mode on x's device; x unchanged when `key`
        has no stats."""
        if key not in self:
            return x
        x = x.float()
        mode, tensors = self._stats[key]
        s = {n: t.to(device=x.device) for n, t in tensors.items()}
        if mode == "MEAN_STD":
            return x * s["std"] + s["mean"] if inverse else (x - s["mean"]) / (s["std"] + EPS)
        # max − min, with EPS where a feature is constant (no division by 0)
        denom = s["max"] - s["min"]
        denom = torch.where(denom == 0, torch.full_like(denom, EPS), denom)
        return (x + 1.0) / 2.0 * denom + s["min"] if inverse else 2.0 * (x - s["min"]) / denom - 1.0

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """Feature `key` in raw units → the policy's normalised space (float32, x's shape);
        unchanged when `key` has no stats."""
        return self._map(key, x, inverse=False)

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """Feature `key` in the policy's normalised space → raw units (float32, x's shape);
        unchanged when `key` has no stats."""
        return self._map(key, x, inverse=True)


def _config_mapping(policy: Any, name: str) -> dict[str, Any]:
    """The mapping ``policy.config.<name>`` (``normalization_mapping``: feature type → mode;
    ``input_features``: key → feature with ``shape``) as a dict, else {}."""
    mapping = getattr(getattr(policy, "config", None), name, None)
    return dict(mapping) if isinstance(mapping, Mapping) else {}


# ---------------------------------------------------------------------- observations
def resize_images(images: torch.Tensor, size: tuple[int, int] | None) -> torch.Tensor:
    """Float images (B, 3, H, W) resized to `size` = (H', W') (bilinear, antialiased); as they
    are when `size` is None or already theirs."""
    if size is None or tuple(images.shape[-2:]) == tuple(size):
        return images
    out = F.interpolate(images, size=tuple(size), mode="bilinear", align_corners=False,
                        antialias=True)
    return out.clamp(0.0, 1.0)


def observation_to_batch(obs: Mapping[str, Any], *, image_keys: Sequence[str],
                         state_key: str = STATE_KEY, image_size: tuple[int, int] | None = None,
                         device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The library's observation → a LeRobot batch of one.

    obs["image"] uint8 (S, S, 3) → float32 (1, 3, S, S) / 255 in [0, 1] (channels first,
    resized to `image_size` (H, W) if given) under every key of `image_keys`; obs["proprio"]
    (P,) → float32 (1, P) under `state_key`. Nothing is normalised here.
    """
    image = obs.get("image") if isinstance(obs, Mapping) else None
    if image is None or "proprio" not in obs:
        raise ValueError("a LeRobot nominal needs obs with 'image' (S, S, 3) uint8 and "
                         "'proprio' (P,)")
    img = np.asarray(image.cpu() if isinstance(image, torch.Tensor) else image)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"obs['image'] must be uint8 (S, S, 3), got {img.dtype} {img.shape}")
    t = torch.from_numpy(np.ascontiguousarray(img)).to(device)
    t = t.permute(2, 0, 1).unsqueeze(0).float() / 255.0
    t = resize_images(t, image_size)
    proprio = np.asarray(obs["proprio"], dtype=np.float32).reshape(1, -1)
    batch = {key: t for key in image_keys}
    batch[state_key] = torch.from_numpy(proprio).to(device)
    return batch


def _image_keys(policy: Any, image_key: str | Sequence[str] | None) -> tuple[str, ...]:
    """The batch keys the env's one camera image is given under (see `LeRobotNominal`)."""
    if image_key is not None:
        keys = (image_key,) if isinstance(image_key, str) else tuple(image_key)
        if not keys or not all(isinstance(k, str) and k for k in keys):
            raise ValueError(f"image_key must be a key or a sequence of keys, got {image_key!r}")
        return keys
    declared = [k for k in _config_mapping(policy, "input_features") if k.startswith(IMAGE_PREFIX)]
    if len(declared) > 1:
        raise ValueError(f"the policy declares {len(declared)} cameras {declared} but the env "
                         "renders one image; name the key(s) to feed it under with image_key= "
                         "(a sequence gives every listed camera the same frame)")
    return (declared[0],) if declared else (DEFAULT_IMAGE_KEY,)


def _feature_shape(policy: Any, key: str) -> tuple[int, ...] | None:
    shape = getattr(_config_mapping(policy, "input_features").get(key), "shape", None)
    return tuple(int(s) for s in shape) if shape is not None else None


# ---------------------------------------------------------------------- the nominal
class LeRobotNominal:
    """A LeRobot-style policy as the library's nominal: ``reset(seed)``, ``__call__(obs)``.

    policy: an object with ``reset()``, ``select_action(batch) → (B, A)`` and, for
    ``chunked=True``, ``predict_action_chunk(batch) → (B, H, A)`` (an ``nn.Module`` is put in
    eval mode and moved to `device`). image_key: the batch key(s) the env's image goes under;
    default: the one ``observation.images.*`` key the policy's ``config.input_features``
    declares (several declared: an error asking for image_key), else
    ``observation.images.top``. state_key: the key of obs["proprio"]. stats / modes: LeRobot
    normalisation stats per feature key (`LeRobotStats`; modes default to the policy config's
    ``normalization_mapping``): observation features present in `stats` are normalised before
    the call and the action is unnormalised with ``stats["action"]`` after it. chunked: call
    ``predict_action_chunk`` every step and return the chunk (H, A) (the filters execute its
    first action) instead of ``select_action``'s queued (A,). device: where the batch lives
    (None: the policy's parameters' device, else cpu). task: the language instruction given as
    ``batch["task"] = [task]``. image_size: (H, W) or S the image is resized to (default: the
    declared feature shape of the first image key, else the env's size).

    The action, after unnormalising, must lie in [-1, 1] (the library's normalised action box,
    within 1e-5 which is clipped): otherwise `ValueError` — nothing is clipped silently.
    """

    needs_observation = True
    needs_info = False

    def __init__(self, policy: Any, *, image_key: str | Sequence[str] | None = None,
                 state_key: str = STATE_KEY, stats: Mapping[str, Mapping[str, Any]] | None = None,
                 modes: Mapping[str, Any] | None = None, chunked: bool = False,
                 device: str | torch.device | None = "cpu", task: str | None = None,
                 image_size: int | Sequence[int] | None = None, name: str | None = None) -> None:
        needed = ("reset", "predict_action_chunk" if chunked else "select_action")
        missing = [m for m in needed if not callable(getattr(policy, m, None))]
        if missing:
            raise TypeError(f"{type(policy).__name__} is not a LeRobot-style policy: it lacks "
                            f"{missing} (needs reset(), select_action(batch), "
                            "predict_action_chunk(batch))")
        self.policy = policy
        self.image_keys = _image_keys(policy, image_key)
        self.state_key = str(state_key)
        self.stats = stats if isinstance(stats, LeRobotStats) else LeRobotStats(
            stats, {**_config_mapping(policy, "normalization_mapping"), **dict(modes or {})})
        self.chunked = bool(chunked)
        self.task = task
        if isinstance(policy, torch.nn.Module):
            if device is None:
                first = next(iter(policy.parameters()), None)
                device = first.device if first is not None else "cpu"
            policy.to(device)
            policy.eval()
        self.device = torch.device(device if device is not None else "cpu")
        if image_size is None:
            shape = _feature_shape(policy, self.image_keys[0])
            image_size = shape[-2:] if shape is not None and len(shape) == 3 else None
        elif isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = None if image_size is None else tuple(int(s) for s in image_size)
        state_shape = _feature_shape(policy, self.state_key)
        self._state_dim = state_shape[-1] if state_shape else None
        self.name = name or f"lerobot:{type(policy).__name__}"

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: seed torch's generators with `seed` (if given) and call the
        policy's ``reset()`` (which clears its action queue)."""
        if seed is not None:
            torch.manual_seed(int(seed))
        self.policy.reset()

    def batch(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """The policy's input for `obs`: `observation_to_batch`, features with stats normalised,
        ``task`` added when given. Images float32 (1, 3, H, W), state float32 (1, P)."""
        batch: dict[str, Any] = observation_to_batch(
            obs, image_keys=self.image_keys, state_key=self.state_key,
            image_size=self.image_size, device=self.device)
        if self._state_dim is not None and batch[self.state_key].shape[-1] != self._state_dim:
            raise ValueError(f"the policy declares {self.state_key} of size {self._state_dim}, "
                             f"the env's proprio has {batch[self.state_key].shape[-1]}")
        batch = {key: self.stats.normalize(key, value) for key, value in batch.items()}
        if self.task is not None:
            batch["task"] = [self.task]
        return batch

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray:
        """obs ``{"image": uint8 (S, S, 3), "proprio": (P,)}`` → float32 action (A,) in
        [-1, 1], or with ``chunked`` the chunk (H, A)."""
        batch = self.batch(obs)
        with torch.inference_mode():
            act = self.policy.predict_action_chunk if self.chunked else self.policy.select_action
            action = self.stats.unnormalize(ACTION_KEY, self._unbatch(act(batch)))
        return self._in_range(action.detach().float().cpu().numpy())

    def _unbatch(self, out: Any) -> torch.Tensor:
        what = "predict_action_chunk" if self.chunked else "select_action"
        t = torch.as_tensor(out.detach() if isinstance(out, torch.Tensor) else out)
        want = 2 if self.chunked else 1
        if t.ndim == want + 1:
            if t.shape[0] != 1:
                raise ValueError(f"{what} returned a batch of {t.shape[0]}, expected 1")
            t = t[0]
        if t.ndim != want or t.numel() == 0:
            shape = "(1, H, A) or (H, A)" if self.chunked else "(1, A) or (A,)"
            raise ValueError(f"{what} must return a tensor of shape {shape}, got "
                             f"{tuple(t.shape)}")
        if t.dtype == torch.bool or t.is_complex():
            raise TypeError(f"{what} must return real numbers, got {t.dtype}")
        return t.float()

    def _in_range(self, action: np.ndarray) -> np.ndarray:
        if not np.all(np.isfinite(action)):
            raise ValueError(f"the LeRobot policy returned a non-finite action "
                             f"{action.tolist()}")
        if np.any(np.abs(action) > 1.0 + RANGE_TOL):
            how = ("after unnormalising with stats['action']" if ACTION_KEY in self.stats
                   else "and no stats['action'] were given to unnormalise it")
            raise ValueError(
                f"the LeRobot policy's action {np.round(action, 4).tolist()} lies outside "
                f"[-1, 1], the env's normalised action box ({how}); give stats that map its "
                "actions into [-1, 1] (e.g. stats={'action': {'min': low, 'max': high}} of the "
                "env's bounds in the policy's units) or rescale them in the factory — actions "
                "are not clipped")
        return np.clip(action, -1.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------- loading
def _import_module(module: str) -> Any:
    if module.endswith(".py"):
        path = Path(module).expanduser()
        if not path.is_file():
            raise ValueError(f"no such policy file {module!r}")
        name = f"_latentshield_lerobot_{path.stem}"
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            raise ValueError(f"cannot import {module!r}")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
        return mod
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        raise ValueError(f"cannot import the policy module {module!r} ({err}); give a module "
                         "on sys.path or a path to a .py file") from None


def load_lerobot_policy(target: str, **kwargs: Any) -> Any:
    """Import ``MODULE:FACTORY`` and return ``FACTORY(**kwargs)``.

    MODULE: a dotted module on sys.path or a path to a ``.py`` file; FACTORY: a callable in it,
    dotted for attributes (``ACTPolicy.from_pretrained``). The factory returns a LeRobot-style
    policy (``reset``, ``select_action``, ``predict_action_chunk``) or a ready `LeRobotNominal`.
    `ValueError` for a malformed target or a missing module / factory, `TypeError` for a
    factory that is not callable or returns something else.
    """
    module, sep, factory = str(target).rpartition(":")
    if not sep or not module or not factory:
        raise ValueError(f"a LeRobot policy is given as MODULE:FACTORY, got {target!r}")
    obj: Any = _import_module(module)
    for part in factory.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{module!r} has no {factory!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise TypeError(f"{target!r} is not callable")
    policy = obj(**kwargs)
    if not isinstance(policy, LeRobotNominal) and not all(
            callable(getattr(policy, m, None)) for m in ("reset", "select_action")):
        raise TypeError(f"{target!r} returned {type(policy).__name__}, not a LeRobot-style "
                        "policy (reset, select_action, predict_action_chunk) or LeRobotNominal")
    return policy


def lerobot_nominal(target: str, *, device: str | torch.device | None = "cpu") -> LeRobotNominal:
    """The nominal of ``lerobot:MODULE:FACTORY`` (the prefix optional): the factory's
    `LeRobotNominal` as it is, or its policy wrapped with the defaults on `device`."""
    target = str(target).removeprefix("lerobot:")
    policy = load_lerobot_policy(target)
    if isinstance(policy, LeRobotNominal):
        return policy
    return LeRobotNominal(policy, device=device, name=f"lerobot:{target}")

