"""CLI command of the world-model stage: ``train-wm``, an RSSM trained offline on an episode
store (`latentshield.worldmodels.train`), evaluated on held-out episodes afterwards
(OUT/metrics.json, OUT/open_loop.png)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from latentshield.commands import common

__all__ = ["COMMANDS", "train_wm"]


@click.command("train-wm")
@common.training_options("Episode store to train on.",
                         "Override the preset's batch size (per process under torchrun).")
@common.training_run_options
@click.option("--compile", "compile_", is_flag=True, help="torch.compile the CNN encoder/decoder.")
@click.option("--channels-last/--no-channels-last", default=None,
              help="channels-last convolutions (default: off; faster on GPU only).")
@click.option("--amp", is_flag=True,
              help="bfloat16 autocast (CUDA, or CPUs with AMX / AVX512-BF16).")
@click.option("--eval/--no-eval", "do_eval", default=True, show_default=True,
              help="Evaluate on held-out episodes afterwards (writes OUT/metrics.json).")
@common.maps_errors()
def train_wm(data: Path, out: Path, preset: str, steps: int | None, batch_size: int | None,
             seed: int, device: str, resume: bool, tensorboard: bool,
             wandb_project: str | None, compile_: bool, channels_last: bool | None, amp: bool,
             do_eval: bool) -> None:
    """Train a world model (RSSM) offline on an episode store.

    Under `torchrun --nproc_per_node K latentshield train-wm ...` it trains with
    DistributedDataParallel; only rank 0 writes. With --device cuda each rank trains on
    cuda:LOCAL_RANK.
    """
    import os

    from latentshield.data import EpisodeStore
    from latentshield.worldmodels.registry import RUN_FORMAT, latest_checkpoint
    from latentshield.worldmodels.rssm import RSSMConfig
    from latentshield.worldmodels.train import train_world_model

    common.check_device(device)
    common.check_out(out, RUN_FORMAT)
    store = EpisodeStore.open(data)
    overrides: dict = {"seed": seed, "proprio_dim": store.shape("proprio")[0],
                       "action_dim": store.shape("action")[0],
                       **common.given(steps=steps, batch_size=batch_size,
                                      channels_last=channels_last)}
    if preset == "tiny":
        overrides["image_size"] = store.image_size
    if compile_:
        overrides["compile"] = True
    if amp:
        overrides["amp"] = True
    with common.usage_errors():
        config = RSSMConfig.preset_named(preset, **overrides)
    rank = int(os.environ.get("RANK", "0"))
    if rank != 0:  # only rank 0 writes, TensorBoard and W&B included
        train_world_model(data, out, config, resume=resume, device=device)
        return
    done = 0
    if resume and (ck := latest_checkpoint(out)) is not None:
        done = config.ae_pretrain_steps + int(ck.name.split("_")[1])
    with common.wandb_logger(wandb_project, out, "train-wm", config, resume=resume,
                             data=data) as extra:
        with common.progress_bar(config.total_steps, "train-wm", "step") as bar:
            bar(done)
            train_world_model(data, out, config, resume=resume, device=device, progress=bar,
                              tensorboard=tensorboard, extra_loggers=extra)
        summary: dict = {"out": str(out), "steps": config.steps}
        if do_eval:
            summary["metrics"] = _evaluate_run(out, data, device)
            common.log_figure(extra, config.steps, "wm/open_loop", out / "open_loop.png")
            for logger in extra:
                logger.summary({"eval": summary["metrics"]})
    common.echo_json(summary)


def _evaluate_run(run: Path, data: Path, device: str) -> dict:
    from latentshield.data import DataSplit, EpisodeStore
    from latentshield.worldmodels.evaluate import evaluate_world_model
    from latentshield.worldmodels.registry import load_world_model

    model = load_world_model(run, device)
    store = EpisodeStore.open(data)
    split = DataSplit.of(len(store), model.config.holdout_fraction)
    metrics = evaluate_world_model(model, store, train_episodes=split.train,
                                   heldout_episodes=split.heldout, seed=model.config.seed,
                                   figure=run / "open_loop.png")
    (run / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


COMMANDS = (train_wm,)
