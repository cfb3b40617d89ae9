"""Offline world-model training from an episode store: checkpoints, exact resume, DDP.

Run folder layout (see `worldmodels/registry.py` and `checkpoint.py`)::

    RUN/config.json             backend, config, data split, library version
    RUN/model.safetensors       final weights (written when training finishes)
    RUN/checkpoints/step_N/     periodic checkpoints (model, optimizer, RNG states)
    RUN/log.jsonl               training scalars (``wm/...``); TensorBoard on request
    RUN/pretrain_log.jsonl      autoencoder pre-training losses (``ae/...``), when configured

With ``ae_pretrain_steps`` > 0 a fresh run first pre-trains the image networks
(`rssm/pretrain.py`); a resumed run finds them in its checkpoint and does not repeat it (a run
killed during pre-training has no checkpoint and pre-trains again, identically).

Resume restarts from the newest checkpoint with the model, optimizer, torch RNG and sampler RNG
restored, so a killed-and-resumed run reaches exactly the parameters of an uninterrupted one.

Distributed: under ``torchrun`` (``WORLD_SIZE`` > 1) each rank builds the same model on its own
device (``cuda`` becomes ``cuda:LOCAL_RANK``, `worldmodels.distributed`), wraps it in
DistributedDataParallel (gloo on CPU, nccl on CUDA), samples its own shard of the training
episodes with its own seed, and only rank 0 writes checkpoints, logs and weights. The batch
size in the config is per rank.
"""

from __future__ import annotations

import json
import shutil
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from latentshield.checkpoint import (
    CheckpointError,
    list_checkpoints,
    load_checkpoint,
    remove_partial_checkpoints,
    save_checkpoint,
    save_module,
)
from latentshield.data import EpisodeStore, WindowSampler
from latentshield.data.compat import DataMismatchError, check_store_matches
from latentshield.data.split import DataSplit
from latentshield.logger import JsonlLogger, MultiLogger, ScalarLogger, TensorBoardLogger
from latentshield.precision import native_bfloat16
from latentshield.worldmodels import distributed
from latentshield.worldmodels.registry import (
    build_world_model,
    latest_checkpoint,
    read_run_config,
    run_config,
)

BATCH_KEYS = ("image", "proprio", "action", "is_first")
#: memory for the frames of the autoencoder pre-training (`RSSMConfig.ae_pretrain_steps`):
#: about 20k frames at 64², 5k at 128²
PRETRAIN_FRAME_BYTES = 256 << 20


def to_batch(arrays: dict[str, np.ndarray], device: torch.device,
             extra: tuple[str, ...] = ()) -> dict[str, torch.Tensor]:
    """Numpy windows → tensors of `BATCH_KEYS` and `extra`, refusing non-finite values with the
    key named."""
    out = {}
    for k in (*BATCH_KEYS, *extra):
        a = arrays[k]
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise ValueError(f"non-finite value in batch key {k!r}")
        out[k] = torch.from_numpy(np.ascontiguousarray(a)).to(device)
    return out


def train_world_model(
    data: str | Path,
    out: str | Path,
    config: Any,
    *,
    backend: str = "rssm",
    resume: bool = False,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
    tensorboard: bool = False,
    stop_after: int | None = None,
    batches: Iterator[dict[str, np.ndarray]] | None = None,
    extra_loggers: Sequence[ScalarLogger] = (),
) -> Path:
    """Train a world model on the store at `data`; write the run to `out`; return `out`.

    `resume` continues the run in `out` from its newest checkpoint (its config must equal
    `config`). `stop_after` stops (with a checkpoint) after that many total steps — as if killed
    right after a checkpoint; used by tests and for staged training. `batches` replaces the
    window sampler (an iterator of numpy windows, for tests and custom data). `extra_loggers`
    (e.g. a `WandbLogger`) also receive the scalars, on rank 0 only; the caller closes them.
    """
    ranks = distributed.Ranks.from_env()
    data, out = Path(data), Path(out)
    device = distributed.rank_device(device, ranks)
    distributed.init(device, ranks)
    rank, world = ranks.rank, ranks.world
    store = EpisodeStore.open(data)
    check_store_matches(store, config)
    split = DataSplit.of(len(store), config.holdout_fraction)
    data_info = {"path": str(data.resolve()), "episodes": len(store), "steps": store.total_steps,
                 "holdout_episodes": split.holdout, "spec": store.spec}

    start_step = 0
    ckpt = None
    cfg_path = out / "config.json"
    if resume:
        prev = read_run_config(out, expect_backend=backend)
        if prev["config"] != config.to_dict():
            changed = sorted(k for k in config.to_dict()
                             if prev["config"].get(k) != config.to_dict()[k])
            raise ValueError(f"{out}: cannot resume with a different config (fields {changed})")
        ckpt = latest_checkpoint(out)
        if rank == 0:  # what a kill during a checkpoint write left
            remove_partial_checkpoints(out / "checkpoints")
    elif cfg_path.exists():
        raise FileExistsError(f"{out} already holds a run; pass resume=True (--resume) to "
                              "continue it or choose another output folder")

    torch.manual_seed(config.seed)
    model = build_world_model(backend, config).to(device)
    fused = config.fused_adam and device.type == "cuda"
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, eps=config.adam_eps,
                                 foreach=not fused, fused=fused or None)
    extra = (config.aux_key,) if getattr(config, "aux_key", "") else ()
    sampler = None
    if batches is None:
        sampler = WindowSampler(store, config.batch_size, config.seq_len,
                                seed=config.seed * 1000 + rank, keys=(*BATCH_KEYS, *extra),
                                episodes=split.train[rank::world])

    writer = rank == 0
    if ckpt is not None:
        state = load_checkpoint(ckpt, model=model, optimizer=optimizer, device=device)
        start_step = state["step"]
        if sampler is not None:
            sampler.set_state(state["extra"]["sampler"][str(rank)])
    loggers: list[ScalarLogger] = []
    if writer:
        out.mkdir(parents=True, exist_ok=True)
        cfg_path.write_text(json.dumps(run_config(backend, config, data_info), indent=2))
        jl = JsonlLogger(out / "log.jsonl")
        jl.truncate_after(start_step)
        loggers.append(jl)
        if tensorboard:
            loggers.append(TensorBoardLogger(out / "tensorboard"))
    logger = MultiLogger(*loggers, borrowed=extra_loggers if writer else ())

    if ckpt is None and config.ae_pretrain_steps > 0:
        _pretrain(model, store, split, config, out, writer, progress)

    net = distributed.wrap(model, device) if world > 1 else model
    if config.amp and not native_bfloat16(device):
        warnings.warn(f"RSSMConfig.amp: {device} has no native bfloat16 (no AMX / AVX512-BF16 "
                      "on a CPU): autocast emulates it, many times slower than float32",
                      RuntimeWarning, stacklevel=2)
    last = config.steps if stop_after is None else min(config.steps, stop_after)
    model.train()
    try:
        for step in range(start_step, last):
            arrays = next(batches) if batches is not None else sampler.sample()
            batch = to_batch(arrays, device, extra)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.amp):
                loss, metrics = net(batch)  # forward() is the loss; DDP hooks need forward
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            done = step + 1
            if writer and (done % config.log_every == 0 or done == last):
                logger.log(done, {f"wm/{k}": float(v) for k, v in metrics.items()}
                           | {"wm/grad_norm": float(grad_norm)})
            if done % config.checkpoint_every == 0 or done == last:
                _checkpoint(out, model, optimizer, done, sampler, rank, world, config)
            if progress is not None:
                progress(1)
        if writer and last == config.steps:
            save_module(model, out / "model.safetensors")
    finally:
        logger.close()
        if world > 1:
            torch.distributed.barrier()
    return out


def _pretrain(model, store: EpisodeStore, split: DataSplit, config: Any, out: Path, writer: bool,
              progress: Callable[[int], None] | None) -> None:
    """`pretrain_autoencoder` on single frames of the training episodes, logged to
    ``RUN/pretrain_log.jsonl``. The frames come from random training episodes read into memory
    up to `PRETRAIN_FRAME_BYTES` (reading frames one by one from the store's compressed chunks
    would cost more than the steps). Every rank draws the same frames (same seed), and
    DistributedDataParallel then broadcasts rank 0's weights anyway."""
    from latentshield.worldmodels.rssm.pretrain import pretrain_autoencoder

    rng = np.random.default_rng(config.seed * 1000 + 999)
    frame_bytes = int(np.prod(store.shape("image"))) * store.dtype("image").itemsize
    chunks, total = [], 0
    for episode in rng.permutation(split.train):
        if total >= PRETRAIN_FRAME_BYTES:
            break
        chunks.append(store.episode(int(episode), keys=["image", "proprio"]))
        total += len(chunks[-1]["image"]) * frame_bytes
    frames = {k: np.concatenate([c[k] for c in chunks]) for k in ("image", "proprio")}
    n = len(frames["image"])
    sample = frames["image"][rng.integers(0, n, min(n, 2048))]
    background = torch.from_numpy(np.median(sample, axis=0).astype(np.uint8))

    def batches() -> Iterator[dict[str, torch.Tensor]]:
        while True:
            rows = rng.integers(0, n, config.ae_pretrain_batch)
            yield {k: torch.from_numpy(v[rows]) for k, v in frames.items()}

    logger = None
    if writer:
        logger = JsonlLogger(out / "pretrain_log.jsonl")  # creates `out` if need be
        logger.truncate_after(0)
    model.train()
    try:
        pretrain_autoencoder(
            model, batches(), config.ae_pretrain_steps, lr=config.ae_pretrain_lr, amp=config.amp,
            background=background, foreground_weight=config.ae_pretrain_fg_weight,
            log=None if logger is None else (
                lambda step, loss: logger.log(step, {"ae/image_loss": loss})),
            progress=progress)
    finally:
        if logger is not None:
            logger.close()


def _checkpoint(out: Path, model, optimizer, step: int, sampler, rank: int, world: int,
                config: Any) -> None:
    states = {str(rank): sampler.get_state() if sampler is not None else None}
    if world > 1:
        gathered: list[Any] = [None] * world
        torch.distributed.all_gather_object(gathered, states)
        states = {k: v for d in gathered for k, v in d.items()}
    if rank != 0:
        return
    folder = out / "checkpoints" / f"step_{step:08d}"
    save_checkpoint(folder, model=model, optimizer=optimizer, step=step,
                    extra={"sampler": states})
    ckpts = list_checkpoints(out / "checkpoints")
    for old in ckpts[: -config.keep_checkpoints]:
        shutil.rmtree(old, ignore_errors=True)


__all__ = ["CheckpointError", "DataMismatchError", "DataSplit", "check_store_matches",
           "to_batch", "train_world_model"]
