"""CLI commands of the nominal-policy stage: ``train-policy``, ``eval-policy`` and
``rollout-checkpoints``.

Registered on the ``latentshield`` group in ``latentshield.cli``. Collecting with a trained
policy needs no command of its own: ``latentshield collect --policy RUN`` (or
``diffusion:RUN``, or a checkpoint folder).
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from latentshield.commands import common

__all__ = ["COMMANDS", "eval_policy", "rollout_checkpoints_cmd", "train_policy"]

ENV_HELP = "Benchmark name, e.g. dubins-gap."
POLICY_EVAL = "latentshield.policy-eval"
POLICY_HELP = ("A trained diffusion policy: its run folder, or one of its checkpoints "
               "RUN/checkpoints/step_N.")


@click.command("train-policy")
@common.training_options("Episode store of demonstrations (e.g. collect --policy mppi).",
                         "Override the preset's batch size.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Override the preset's peak learning rate.")
@click.option("--denoiser", type=click.Choice(["unet", "mlp"]), default=None,
              help="Noise-prediction network (default: the preset's, a 1-D U-Net).")
@click.option("--checkpoint-every", type=click.IntRange(min=1), default=None,
              help="Steps between checkpoints (default: the preset's); the checkpoints are "
                   "what rollout-checkpoints rolls out.")
@click.option("--demonstrations", type=click.Choice(["all", "successful"]), default=None,
              help="Train on every episode of DATA (default) or only on those that reached "
                   "the goal (termination goal_reached), dropping a demonstrator's timed-out "
                   "episodes.")
@common.training_run_options
@common.maps_errors(TypeError)
def train_policy(data: Path, out: Path, preset: str, steps: int | None, batch_size: int | None,
                 lr: float | None, denoiser: str | None, checkpoint_every: int | None,
                 demonstrations: str | None, seed: int, device: str, resume: bool,
                 tensorboard: bool, wandb_project: str | None) -> None:
    """Train the diffusion nominal policy on demonstrations in an episode store."""
    from latentshield.data import EpisodeStore
    from latentshield.policies.diffusion import DiffusionPolicyConfig, train_diffusion_policy
    from latentshield.policies.diffusion.run import (
        RUN_FORMAT,
        checkpoint_step,
        checkpoints,
        run_summary,
    )

    common.check_device(device)
    common.check_out(out, RUN_FORMAT)
    with EpisodeStore.open(data) as store:
        overrides: dict = {"seed": seed, "proprio_dim": store.shape("proprio")[0],
                           "action_dim": store.shape("action")[0],
                           **common.given(steps=steps, batch_size=batch_size, lr=lr,
                                          denoiser=denoiser, checkpoint_every=checkpoint_every,
                                          demonstrations=demonstrations)}
        if preset == "tiny":
            overrides["image_size"] = store.image_size
        with common.usage_errors():
            config = DiffusionPolicyConfig.preset_named(preset, **overrides)
        done = 0
        if resume:
            resumable = [p for p in checkpoints(out) if (p / "optimizer.safetensors").is_file()]
            done = checkpoint_step(resumable[-1]) if resumable else 0
        with common.wandb_logger(wandb_project, out, "train-policy", config, resume=resume,
                                 data=data) as extra, \
                common.progress_bar(config.steps, "train-policy", "step") as bar:
            bar(done)
            train_diffusion_policy(store, out, config, device=device, progress=bar,
                                   resume=resume, tensorboard=tensorboard, extra_loggers=extra)
    summary = run_summary(out)
    summary.pop("data", None)
    common.echo_json(summary)


@click.command("eval-policy")
@click.option("--policy", "policy_path", required=True, help=POLICY_HELP)
@click.option("--env", "env_name", default="dubins-gap", show_default=True, help=ENV_HELP)
@click.option("--episodes", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--out", type=common.OUT_DIR, required=True,
              help="Folder for the rollouts store (OUT/rollouts) and OUT/metrics.json.")
@common.seed_option(1000, help="Collection seed (not the demonstrations' 0, whose starts it "
                               "would replay).")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True)
@common.max_steps_option
@click.option("--ood", is_flag=True,
              help="Start anywhere in the state space instead of the demonstrations' box.")
@click.option("--device", default="cpu", show_default=True)
@common.batch_option
@click.option("--overwrite", is_flag=True, help="Replace an existing OUT/rollouts store.")
@common.maps_errors(TypeError, key_hint="--env")
def eval_policy(policy_path: str, env_name: str, episodes: int, out: Path, seed: int,
                workers: int, max_steps: int | None, ood: bool, device: str, batch: int,
                overwrite: bool) -> None:
    """Roll a trained policy out unfiltered; report its safe and goal rates."""
    from latentshield.policies.diffusion import evaluate_policy, load_diffusion_policy, ood_start

    common.check_device(device)
    common.check_out(out, POLICY_EVAL)
    policy = load_diffusion_policy(policy_path, device=device)
    common.check_out(out, POLICY_EVAL, claim=True)
    overrides = ood_start(env_name) if ood else None
    with common.progress_bar(episodes, "eval-policy", "episode") as bar:
        metrics = evaluate_policy(policy, env_name, episodes=episodes, out=out / "rollouts",
                                  seed=seed, workers=workers, max_steps=max_steps,
                                  env_overrides=overrides, overwrite=overwrite, progress=bar,
                                  batch=batch)
    metrics["policy"] = policy_path
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    common.echo_json({k: v for k, v in metrics.items() if k != "collect"} | {"out": str(out)})


@click.command("rollout-checkpoints")
@click.option("--policy", "run", type=click.Path(file_okay=False, path_type=Path),
              required=True, help="A trained diffusion policy's run folder.")
@click.option("--env", "env_name", default="dubins-gap", show_default=True, help=ENV_HELP)
@click.option("--episodes", type=click.IntRange(min=1), required=True,
              help="Episodes per checkpoint.")
@click.option("--out", type=common.OUT_DIR, required=True,
              help="Episode store to create (world-model data).")
@click.option("--steps", "step_list", default=None,
              help="Comma-separated checkpoint steps to roll out (default: all).")
@common.seed_option()
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Simulation processes; where --batch leaves a checkpoint fewer batches "
                   "than workers, whole checkpoints run side by side (the same store).")
@common.max_steps_option
@common.batch_option
@common.overwrite_option
@common.maps_errors(TypeError, key_hint="--env")
def rollout_checkpoints_cmd(run: Path, env_name: str, episodes: int, out: Path,
                            step_list: str | None, seed: int, workers: int,
                            max_steps: int | None, batch: int, overwrite: bool) -> None:
    """Roll out a run's intermediate checkpoints from out-of-distribution starts (§9.2)."""
    from latentshield.outputs import STORE
    from latentshield.policies.diffusion import rollout_checkpoints
    from latentshield.policies.diffusion.run import checkpoints

    common.check_out(out, STORE)
    steps = None
    if step_list is not None:
        try:
            steps = [int(s) for s in step_list.split(",")]
        except ValueError:
            raise click.BadParameter(f"must be comma-separated integers, got {step_list!r}",
                                     param_hint="--steps") from None
    n = len(steps) if steps is not None else len(checkpoints(run))
    with common.progress_bar(n * episodes, "rollout-checkpoints", "episode") as bar:
        summary = rollout_checkpoints(run, env_name, episodes, out, steps=steps, seed=seed,
                                      workers=workers, max_steps=max_steps,
                                      overwrite=overwrite, progress=bar, batch=batch)
    common.echo_json(summary)


COMMANDS = (train_policy, eval_policy, rollout_checkpoints_cmd)
