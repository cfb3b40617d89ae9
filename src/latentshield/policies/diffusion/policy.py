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
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file

from latentshield.checkpoint import CheckpointError
from latentshield.policies.base import check_unit_box
from latentshield.policies.diffusion.config import DiffusionPolicyConfig
from latentshield.policies.diffusion.model import DiffusionPolicyModel
from latentshield.policies.diffusion.run import is_policy_path, read_run_config, resolve_weights

__all__ = ["DiffusionPolicy", "DiffusionPolicyBatch", "load_diffusion_model",
           "load_diffusion_policy", "policy_from_name"]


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
        self._slot = _Slot(self.config.obs_horizon, seed)

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray:
        """→ (A,) float32 action in [−1, 1]: the next action of the current chunk."""
        return self._act([self._slot], [obs])[0]

    def predict_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """→ (H_a, A) float32 chunk in [−1, 1] sampled for the history ending at `obs`."""
        self._slot.observe(*_checked_obs(obs, self.config))
        return self._sample([self._slot])[0]

    def batched(self, n: int) -> DiffusionPolicyBatch:
        """`n` episodes of this policy stepped together, each chunk sampled in one batch
        (`DiffusionPolicyBatch`); the model is shared."""
        return DiffusionPolicyBatch(self, n)

    # ------------------------------------------------------------------ internals
    def _act(self, slots: list[_Slot], obs: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """Record one observation per slot; → their next actions (k, A), the slots whose queue
        is empty sampling their next chunks in one batch."""
        for slot, o in zip(slots, obs, strict=True):
            slot.observe(*_checked_obs(o, self.config))
        empty = [slot for slot in slots if not slot.queue]
        if empty:
            for slot, chunk in zip(empty, self._sample(empty), strict=True):
                slot.queue.extend(chunk[: self.n_action_steps])
        return np.stack([slot.queue.popleft().copy() for slot in slots])

    def _sample(self, slots: list[_Slot]) -> np.ndarray:
        """One chunk per slot, (k, H_a, A) float32 clipped to [−1, 1], sampled in one batch;
        each slot's noise comes from its own generator."""
        if any(not slot.images for slot in slots):
            raise RuntimeError("DiffusionPolicy: no observation yet")
        device = self.device
        images = torch.from_numpy(np.stack([np.stack(s.images) for s in slots])).to(device)
        proprio = torch.from_numpy(np.stack([np.stack(s.proprio) for s in slots])).to(device)
        generator = slots[0].generator if len(slots) == 1 else [s.generator for s in slots]
        chunk = self.model.sample(images, proprio, generator=generator,
                                  inference_steps=self.inference_steps, eta=self.eta)
        return np.clip(chunk.float().cpu().numpy(), -1.0, 1.0).astype(np.float32)

    # ------------------------------------------------------------------ pickling (workers)
    def __getstate__(self) -> dict[str, Any]:
        state = {k: v for k, v in self.__dict__.items() if k not in ("model", "_slot")}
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


class _Slot:
    """One episode's run-time state: its noise generator, the last ``obs_horizon`` images and
    proprio, and the planned actions not yet executed."""

    def __init__(self, horizon: int, seed: int | None) -> None:
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> 1)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.images: collections.deque = collections.deque(maxlen=horizon)
        self.proprio: collections.deque = collections.deque(maxlen=horizon)
        self.queue: collections.deque = collections.deque()

    def observe(self, image: np.ndarray, proprio: np.ndarray) -> None:
        # at an episode's start the first observation fills the whole history
        for _ in range(1 if self.images else self.images.maxlen):
            self.images.append(image)
            self.proprio.append(proprio)


def _checked_obs(obs: Mapping[str, Any], cfg: DiffusionPolicyConfig
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(image uint8 (S, S, 3), proprio float32 (P,)) of one observation, or a ValueError
    saying what is wrong with it."""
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
    return image, proprio


class DiffusionPolicyBatch:
    """`n` episodes of one `DiffusionPolicy` stepped together (`latentshield.data.lockstep`).

    ``reset(seeds)`` starts slot i's episode with ``seeds[i]`` (as ``policy.reset``);
    ``act(obs, slots)`` takes the observations of the running `slots` (slot indices, in the
    same order) and returns their actions (k, A); it is a `latentshield.data.lockstep.
    BatchPolicy`. The slots whose chunk is used up sample their
    next chunks in one batch of the model, each from its own generator, so an episode's actions
    are those it would take alone up to float rounding (a batch's network evaluations round
    differently from a single one's, by about 1e-6).
    """

    needs_observation = True
    needs_info = False

    def __init__(self, policy: DiffusionPolicy, n: int) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"a batch needs a positive number of slots, got {n!r}")
        self.policy = policy
        self.n = n
        self.name = policy.name
        self.default_env_overrides = dict(policy.default_env_overrides)
        self._slots = [_Slot(policy.config.obs_horizon, None) for _ in range(n)]

    def reset(self, seeds: Sequence[int | None]) -> None:
        if len(seeds) != self.n:
            raise ValueError(f"reset needs {self.n} seeds, one per slot, got {len(seeds)}")
        self._slots = [_Slot(self.policy.config.obs_horizon, s) for s in seeds]

    def act(self, obs: Sequence[Mapping[str, Any]], slots: Sequence[int],
            infos: Sequence[Mapping[str, Any]] | None = None) -> np.ndarray:
        if len(obs) != len(slots) or len(set(slots)) != len(slots) \
                or any(not 0 <= i < self.n for i in slots):
            raise ValueError(f"give one observation per distinct slot in [0, {self.n}), got "
                             f"{len(obs)} observations for slots {list(slots)}")
        return self.policy._act([self._slots[i] for i in slots], obs)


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
    check_unit_box(action_space, policy.config.action_dim, "the diffusion policy")
    return policy
