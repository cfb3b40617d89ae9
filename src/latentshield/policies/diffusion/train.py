"""Train the diffusion policy offline on an episode store of demonstrations.

The run folder's layout is in `latentshield.policies.diffusion.run`. Training: the examples of
`latentshield.policies.diffusion.data` (all episodes; the demonstrations are few), ε-prediction
loss, AdamW with linear warm-up then cosine decay to 0 (`learning_rate`), gradient-norm
clipping, and an exponential moving average of the weights (diffusers' `EMAModel`) with the
warm-up decay_k = min(ema_decay, (1 + k) / (10 + k)) after update k; the EMA weights are the
policy. Checkpoints hold the EMA weights as ``ema.*`` tensors and its update count in
``state.json`` (``extra.ema.optimization_step``).

Resume (``resume=True``) restarts from the newest checkpoint that kept its optimizer state, with
the weights, EMA, optimizer, torch RNG and batch-sampler RNG restored, so it reaches the same
weights as an uninterrupted run.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch import nn

from latentshield.checkpoint import load_checkpoint, save_checkpoint, save_module
from latentshield.data.compat import DataMismatchError, check_store_matches
from latentshield.data.store import EpisodeStore, store_context
from latentshield.logger import JsonlLogger, MultiLogger, ScalarLogger, TensorBoardLogger
from latentshield.policies.diffusion.config import DiffusionPolicyConfig
from latentshield.policies.diffusion.data import WindowBatcher, training_episodes
from latentshield.policies.diffusion.model import DiffusionPolicyModel
from latentshield.policies.diffusion.run import checkpoints, read_run_config, run_config

__all__ = ["DataMismatchError", "TrainState", "check_store_matches", "learning_rate",
           "train_diffusion_policy"]


def learning_rate(step: int, config: DiffusionPolicyConfig) -> float:
    """The learning rate of update `step` (0-based): linear warm-up over ``warmup_steps``, then
    a cosine from ``lr`` down to 0 at ``steps``."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    span = max(1, config.steps - config.warmup_steps)
    frac = min(1.0, (step - config.warmup_steps) / span)
    return config.lr * 0.5 * (1 + math.cos(math.pi * frac))


class TrainState(nn.Module):
    """The trained model and its EMA copy (``model.*`` and ``ema.*`` in a checkpoint).

    The EMA is diffusers' `EMAModel` whose shadow parameters *are* the parameters of ``ema``
    (updated in place), so the checkpoint's ``ema.*`` tensors are always current. Its decay
    after update k is min(ema_decay, (1 + k)/(10 + k)): `EMAModel`'s default warm-up, with
    ``update_after_step=-1`` so that its step count is k (it subtracts update_after_step + 1).
    """

    def __init__(self, config: DiffusionPolicyConfig) -> None:
        super().__init__()
        self.model = DiffusionPolicyModel(config)
        self.ema = None
        self.ema_tracker = None
        if config.ema_decay > 0:
            from diffusers.training_utils import EMAModel  # lazy: diffusers loads slowly

            self.ema = copy.deepcopy(self.model)
            self.ema.requires_grad_(False)
            self.ema_tracker = EMAModel(self.ema.parameters(), decay=config.ema_decay,
                                        min_decay=0.0, update_after_step=-1,
                                        use_ema_warmup=False, foreach=True)
            self.ema_tracker.shadow_params = list(self.ema.parameters())  # share, not copy

    def _apply(self, fn, *args, **kwargs):  # .to(device) & co.: keep sharing the tensors
        out = super()._apply(fn, *args, **kwargs)
        if self.ema_tracker is not None:
            self.ema_tracker.shadow_params = list(self.ema.parameters())
        return out

    def policy_model(self) -> DiffusionPolicyModel:
        """The weights the policy uses: the EMA copy when there is one."""
        return self.model if self.ema is None else self.ema

    @torch.no_grad()
    def update_ema(self, updates: int) -> None:
        """Blend the EMA towards the model after `updates` optimizer updates."""
        if self.ema_tracker is None:
            return
        if self.ema_tracker.optimization_step != updates - 1:
            raise RuntimeError(f"EMA out of step: {self.ema_tracker.optimization_step} updates "
                               f"seen, this is update {updates}")
        self.ema_tracker.step(self.model.parameters())

    def ema_state(self) -> dict | None:
        """The EMA's scalars for ``state.json`` (its weights are the ``ema.*`` tensors)."""
        if self.ema_tracker is None:
            return None
        return {k: v for k, v in self.ema_tracker.state_dict().items() if k != "shadow_params"}

    def load_ema_state(self, state: dict | None, updates: int) -> None:
        """Restore the EMA's scalars (checkpoints without them: `updates` updates done)."""
        if self.ema_tracker is None:
            return
        state = dict(state or {"optimization_step": int(updates)})
        state.pop("shadow_params", None)  # never replace the shared tensors
        self.ema_tracker.load_state_dict(state)


def _data_info(store: EpisodeStore, examples: int) -> dict:
    spec = store.spec
    start = None
    if spec is not None and all(k in spec for k in ("init_x", "init_y", "init_theta")):
        start = {k: list(spec[k]) for k in ("init_x", "init_y", "init_theta")}
    collection = store.attrs.get("collection")
    return {"path": str(Path(store.path).resolve()), "episodes": len(store),
            "steps": store.total_steps, "examples": examples, "spec": spec, "start": start,
            "env": collection.get("env") if isinstance(collection, dict) else None}


def train_diffusion_policy(
    store: EpisodeStore | str | Path,
    out: str | Path,
    config: DiffusionPolicyConfig,
    *,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
    checkpoint_every: int | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    tensorboard: bool = False,
    extra_loggers: Sequence[ScalarLogger] = (),
) -> Path:
    """Train on the demonstrations in `store` (a store or its path); write the run to `out`.

    `checkpoint_every` overrides ``config.checkpoint_every`` (it does not change the run's
    config, so a resumed run may use another). `resume` continues the run in `out` (its config
    must equal `config`); otherwise `out` must not hold a run yet. `stop_after` stops (with a
    checkpoint) after that many total updates, as if killed right after it. `progress(n)` is
    called with the number of updates just done. `extra_loggers` (e.g. a `WandbLogger`) also
    receive the scalars; the caller closes them. Returns `out`.
    """
    if not isinstance(config, DiffusionPolicyConfig):
        raise TypeError(f"config must be a DiffusionPolicyConfig, got {type(config).__name__}")
    every = config.checkpoint_every if checkpoint_every is None else int(checkpoint_every)
    if every < 1:
        raise ValueError(f"checkpoint_every must be a positive integer, got {checkpoint_every!r}")
    out, device = Path(out), torch.device(device)
    with store_context(store) as store:
        check_store_matches(store, config)
        chosen = training_episodes(store, config.demonstrations)
        batcher = WindowBatcher(store, config.obs_horizon, config.action_horizon,
                                seed=config.seed, random_shift=config.random_shift,
                                episodes=chosen)
        data_info = {**_data_info(store, len(batcher)), "training_episodes": int(len(chosen))}

    cfg_path = out / "config.json"
    ckpt = None
    if resume and cfg_path.exists():
        prev = read_run_config(out)["config"]
        if prev != config:
            changed = sorted(f.name for f in dataclasses.fields(config)
                             if getattr(prev, f.name) != getattr(config, f.name))
            raise ValueError(f"{out}: cannot resume with a different config (fields {changed})")
        resumable = [p for p in checkpoints(out) if (p / "optimizer.safetensors").is_file()]
        ckpt = resumable[-1] if resumable else None
    elif cfg_path.exists():
        raise FileExistsError(f"{out} already holds a run; pass resume=True (--resume) to "
                              "continue it or choose another output folder")

    torch.manual_seed(config.seed)
    state = TrainState(config).to(device)
    optimizer = torch.optim.AdamW(state.model.parameters(), lr=config.lr,
                                  betas=config.adam_betas, weight_decay=config.weight_decay)
    start = 0
    if ckpt is not None:
        saved = load_checkpoint(ckpt, model=state, optimizer=optimizer, device=device)
        start = int(saved["step"])
        batcher.set_state(saved["extra"]["batcher"])
        state.load_ema_state(saved["extra"].get("ema"), start)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path.write_text(json.dumps(run_config(config, data_info), indent=2))
    jl = JsonlLogger(out / "log.jsonl")
    jl.truncate_after(start)
    loggers: list[ScalarLogger] = [jl]
    if tensorboard:
        loggers.append(TensorBoardLogger(out / "tensorboard"))
    logger = MultiLogger(*loggers, borrowed=extra_loggers)

    last = config.steps if stop_after is None else min(config.steps, int(stop_after))
    sums: dict[str, float] = {}
    count = 0
    state.train()
    try:
        for step in range(start, last):
            lr = learning_rate(step, config)
            for group in optimizer.param_groups:
                group["lr"] = lr
            batch = {k: torch.from_numpy(v).to(device)
                     for k, v in batcher.sample(config.batch_size).items()}
            loss, _ = state.model.loss(batch["images"], batch["proprio"], batch["actions"])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(state.model.parameters(),
                                                       config.grad_clip)
            optimizer.step()
            done = step + 1
            state.update_ema(done)
            for k, v in (("loss", float(loss.detach())), ("grad_norm", float(grad_norm))):
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            if done % config.log_every == 0 or done == last:
                logger.log(done, {f"policy/{k}": v / count for k, v in sums.items()}
                           | {"policy/lr": lr})
                sums, count = {}, 0
            if done % every == 0 or done == last:
                _checkpoint(out, state, optimizer, done, batcher, config)
            if progress is not None:
                progress(1)
        if last == config.steps:
            save_module(state.policy_model(), out / "model.safetensors")
    finally:
        logger.close()
    return out


def _checkpoint(out: Path, state: TrainState, optimizer, step: int, batcher: WindowBatcher,
                config: DiffusionPolicyConfig) -> None:
    folder = out / "checkpoints" / f"step_{step:08d}"
    save_checkpoint(folder, model=state, optimizer=optimizer, step=step,
                    extra={"batcher": batcher.get_state(), "ema": state.ema_state()})
    # Older checkpoints stay loadable as policies but drop their optimizer state.
    with_optimizer = [p for p in checkpoints(out) if (p / "optimizer.safetensors").is_file()]
    for old in with_optimizer[: -config.keep_optimizer_checkpoints]:
        (old / "optimizer.safetensors").unlink(missing_ok=True)

