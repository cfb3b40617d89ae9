"""The trained diffusion policy as a `latentshield.data.policies.Policy`, and its loaders.

`DiffusionPolicy` keeps the last ``obs_horizon`` observations (at an episode's start the first
one is repeated) and, driven through ``policy(obs)``, executes the first ``n_action_steps`` of
each sampled chunk before sampling the next one (receding horizon): every call records the
observation, and a new chunk is sampled when the queue of planned actions is empty.
``predict_chunk(obs)`` records the observation and returns a freshly sampled chunk (H_a, A),
for the safety filters (which accept a nominal chunk) and for §9.3's imagined rollouts. Call
exactly one of the two per control step: both advance the observation history.

Sampling noise comes from a CPU `torch.Generator` seeded by ``reset(seed)``, so an episode's
actions are a function of the seed and the observations. The returned chunk is clipped to
[−1, 1] once, at the end (with the config's ``clip_sample`` the sampler's x̂_0 estimates are
clipped too, which already keeps it there; the intermediate noisy chunks x_t never are).
"""

from __future__ import annotations

import collections
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file

from latentshield.checkpoint import CheckpointError
from latentshield.policies.diffusion.config import DiffusionPolicyConfig
from latentshield.policies.diffusion.model import DiffusionPolicyModel
from latentshield.policies.diffusion.run import is_policy_path, read_run_config, resolve_weights

__all__ = ["DiffusionPolicy", "load_diffusion_model", "load_diffusion_policy",
           "policy_from_name"]


class DiffusionPolicy:
    """A `Policy` (``needs_observation = True``) around a trained `DiffusionPolicyModel`.

    `n_action_steps`, `inference_steps` and `eta` override the config's at run time.
    `default_env_overrides` (e.g. the demonstrations' start box and the image size) are applied
    by `latentshield.data.collect.collect` under the caller's overrides. `step` is the training
    step of the weights (None: final weights).
    """

    needs_observation = True
    needs_info = False

    def __init__(self, model: DiffusionPolicyModel, *, name: str = "diffusion",
                 n_action_steps: int | None = None, inference_steps: int | None = None,
                 eta: float | None = None, default_env_overrides: Mapping[str, Any] | None = None,
                 step: int | None = None, seed: int | None = None) -> None:
        if not isinstance(model, DiffusionPolicyModel):
            raise TypeError(f"model must be a DiffusionPolicyModel, got {type(model).__name__}")
        cfg = model.config
        # Validate the run-time overrides through the config's own checks.
        checked = cfg.replace(**{k: v for k, v in (("n_action_steps", n_action_steps),
                                                    ("inference_steps", inference_steps),
                                                    ("ddim_eta", eta)) if v is not None})
        self.model = model.eval()
        self.config = cfg
        self.name = str(name)
        self.n_action_steps = checked.n_action_steps
        self.inference_steps = checked.inference_steps
        self.eta = checked.ddim_eta
        self.default_env_overrides = dict(default_env_overrides or {})
        self.step = step
        self.reset(seed)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: empty history and action queue, sampling noise seeded by `seed`
        (None: fresh entropy)."""
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> 1)
        self._generator = torch.Generator().manual_seed(int(seed))
        self._images: collections.deque = collections.deque(maxlen=self.config.obs_horizon)
        self._proprio: collections.deque = collections.deque(maxlen=self.config.obs_horizon)
        self._queue: collections.deque = collections.deque()

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray:
        """→ (A,) float32 action in [−1, 1]: the next action of the current chunk."""
        self._observe(obs)
        if not self._queue:
            self._queue.extend(self._sample()[: self.n_action_steps])
        return self._queue.popleft().copy()

    def predict_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """→ (H_a, A) float32 chunk in [−1, 1] sampled for the history ending at `obs`."""
        self._observe(obs)
        return self._sample()

    # ------------------------------------------------------------------ internals
    def _observe(self, obs: Mapping[str, Any]) -> None:
        cfg = self.config
        if not isinstance(obs, Mapping) or "image" not in obs or "proprio" not in obs:
            raise ValueError("DiffusionPolicy needs observations {'image', 'proprio'}")
        if obs["image"] is None:
            raise ValueError("DiffusionPolicy needs images (needs_observation = True), got "
                             "obs['image'] = None")
        image = np.asarray(obs["image"])
        want = (cfg.image_size, cfg.image_size, 3)
        if image.shape != want or image.dtype != np.uint8:
            raise ValueError(f"DiffusionPolicy was trained on {cfg.image_size}² uint8 images, "
                             f"got shape {image.shape} dtype {image.dtype} (collect with "
                             f"--size {cfg.image_size})")
        proprio = np.asarray(obs["proprio"], dtype=np.float32).reshape(-1)
        if proprio.shape != (cfg.proprio_dim,) or not np.isfinite(proprio).all():
            raise ValueError(f"obs['proprio'] must be {cfg.proprio_dim} finite numbers, got "
                             f"{obs['proprio']!r}")
        if not self._images:  # episode start: repeat the first observation
            for _ in range(cfg.obs_horizon - 1):
                self._images.append(image)
                self._proprio.append(proprio)
        self._images.append(image)
        self._proprio.append(proprio)

    def _sample(self) -> np.ndarray:
        if not self._images:
            raise RuntimeError("DiffusionPolicy: no observation yet")
        device = self.device
        images = torch.from_numpy(np.stack(self._images)[None]).to(device)
        proprio = torch.from_numpy(np.stack(self._proprio)[None]).to(device)
        chunk = self.model.sample(images, proprio, generator=self._generator,
                                  inference_steps=self.inference_steps, eta=self.eta)
        return np.clip(chunk[0].float().cpu().numpy(), -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ pickling (workers)
    def __getstate__(self) -> dict[str, Any]:
        state = {k: v for k, v in self.__dict__.items()
                 if k not in ("model", "_generator", "_images", "_proprio", "_queue")}
        state["_weights"] = {k: v.detach().cpu() for k, v in self.model.state_dict().items()}
        state["config"] = self.config.to_dict()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        weights = state.pop("_weights")
        state["config"] = DiffusionPolicyConfig.from_dict(state["config"])
        self.__dict__.update(state)
        self.model = DiffusionPolicyModel(self.config)
        self.model.load_state_dict(weights)
        self.model.eval()
        self.reset(None)


def load_diffusion_model(path: str | Path, device: str | torch.device = "cpu"
                         ) -> tuple[DiffusionPolicyModel, dict[str, Any]]:
    """The model of a run folder or of one of its checkpoints, in eval mode on `device`.

    → (model, info) with info = {"run", "weights", "step", "data"} (``data``: what it was
    trained on, from ``config.json``).
    """
    run, weights, prefix, step = resolve_weights(path)
    cfg = read_run_config(run)
    model = DiffusionPolicyModel(cfg["config"])
    tensors = load_file(str(weights), device="cpu")
    if prefix is not None:
        tensors = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"{weights}: weights do not match the model: {err}") from None
    info = {"run": str(run), "weights": str(weights), "step": step, "data": cfg.get("data")}
    return model.to(device).eval(), info


def load_diffusion_policy(path: str | Path, *, device: str | torch.device = "cpu",
                          seed: int | None = None, n_action_steps: int | None = None,
                          inference_steps: int | None = None, eta: float | None = None,
                          name: str | None = None) -> DiffusionPolicy:
    """A `DiffusionPolicy` from a run folder (its final weights, or its newest checkpoint if
    training has not finished) or a checkpoint folder ``RUN/checkpoints/step_N``.

    Its ``default_env_overrides`` are the start box of the demonstrations it was trained on and
    its image size; its ``name`` defaults to ``"diffusion:<path>"``.
    """
    model, info = load_diffusion_model(path, device)
    overrides: dict[str, Any] = {}
    start = (info.get("data") or {}).get("start")
    if isinstance(start, Mapping):
        overrides.update({k: tuple(v) for k, v in start.items()})
    overrides["image_size"] = model.config.image_size
    return DiffusionPolicy(model, name=name or f"diffusion:{path}", n_action_steps=n_action_steps,
                           inference_steps=inference_steps, eta=eta,
                           default_env_overrides=overrides, step=info["step"], seed=seed)


def policy_from_name(name: str, action_space: Any) -> DiffusionPolicy | None:
    """The policy `name` designates for `latentshield.data.policies.make_policy`, or None if
    it is not a diffusion policy: ``"diffusion:PATH"`` or a path to a run / checkpoint folder.
    The bare name ``"diffusion"`` is an error asking for a run path."""
    if name == "diffusion":
        raise ValueError("the diffusion policy must be trained first: pass its run folder "
                         "(--policy RUN, or diffusion:RUN; a checkpoint RUN/checkpoints/step_N "
                         "works too). Train one with `latentshield train-policy`.")
    if name.startswith("diffusion:"):
        path = name[len("diffusion:"):]
    elif is_policy_path(name) or os.sep in name or Path(name).exists():
        path = name  # a path: load it, or fail saying what is wrong with it
    else:
        return None
    policy = load_diffusion_policy(path, name=f"diffusion:{path}")
    _check_action_space(action_space, policy.config)
    return policy


def _check_action_space(space: Any, config: DiffusionPolicyConfig) -> None:
    if space is None:
        return
    low = np.asarray(getattr(space, "low", np.nan), dtype=np.float64)
    high = np.asarray(getattr(space, "high", np.nan), dtype=np.float64)
    if (getattr(space, "shape", None) != (config.action_dim,) or not np.all(low == -1.0)
            or not np.all(high == 1.0)):
        raise ValueError(f"the diffusion policy needs a ({config.action_dim},) Box action space "
                         f"on [-1, 1], got {space!r}")
