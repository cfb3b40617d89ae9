"""CLI commands of the nominal-policy stage: ``train-policy``, ``eval-policy`` and
``rollout-checkpoints``.

Register them on the main group with ``main.add_command(train_policy)`` (and likewise
`eval_policy`, `rollout_checkpoints_cmd`). Collecting with a trained policy needs no command of
its own: ``latentshield collect --policy RUN`` (or ``diffusion:RUN``, or a checkpoint folder).
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import click

__all__ = ["eval_policy", "rollout_checkpoints_cmd", "train_policy"]

ENV_HELP = "Benchmark name, e.g. dubins-gap."
POLICY_EVAL = "latentshield.policy-eval"
POLICY_HELP = ("A trained diffusion policy: its run folder, or one of its checkpoints "
               "RUN/checkpoints/step_N.")


@contextlib.contextmanager
def _bar(total: int | None, desc: str, unit: str) -> Iterator[Callable[[int], None]]:
    from tqdm.auto import tqdm

    with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True) as bar:
        yield bar.update


def _echo_json(obj: dict) -> None:
    click.echo(json.dumps(obj, indent=2, sort_keys=True))


def _errors():
    from latentshield.checkpoint import CheckpointError
    from latentshield.data import StoreError

    return (CheckpointError, StoreError, FileExistsError, TypeError, ValueError)


@click.command("train-policy")
@click.option("--data", type=click.Path(file_okay=False, exists=True, path_type=Path),
              required=True, help="Episode store of demonstrations (e.g. collect --policy mppi).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Run folder to create (or to continue with --resume).")
@click.option("--preset", type=click.Choice(["tiny", "quick", "paper"]), default="quick",
              show_default=True, help="Model and schedule sizes.")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Override the preset's number of training steps.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None,
              help="Override the preset's batch size.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Override the preset's peak learning rate.")
@click.option("--denoiser", type=click.Choice(["unet", "mlp"]), default=None,
              help="Noise-prediction network (default: the preset's, a 1-D U-Net).")
@click.option("--checkpoint-every", type=click.IntRange(min=1), default=None,
              help="Steps between checkpoints (default: the preset's); the checkpoints are "
                   "what rollout-checkpoints rolls out.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--device", default="cpu", show_default=True, help="torch device, e.g. cpu, cuda.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--tensorboard", is_flag=True,
              help="Also write TensorBoard scalars to OUT/tensorboard ([tb] extra).")
def train_policy(data: Path, out: Path, preset: str, steps: int | None, batch_size: int | None,
                 lr: float | None, denoiser: str | None, checkpoint_every: int | None,
                 seed: int, device: str, resume: bool, tensorboard: bool) -> None:
    """Train the diffusion nominal policy on demonstrations in an episode store."""
    from latentshield.cli import check_device, check_out
    from latentshield.data import EpisodeStore
    from latentshield.policies.diffusion import DiffusionPolicyConfig, train_diffusion_policy
    from latentshield.policies.diffusion.run import (
        RUN_FORMAT,
        checkpoint_step,
        checkpoints,
        run_summary,
    )

    check_device(device)
    check_out(out, RUN_FORMAT)
    try:
        store = EpisodeStore.open(data)
    except _errors() as err:
        raise click.ClickException(str(err)) from None
    with store:
        overrides: dict = {"seed": seed, "proprio_dim": store.shape("proprio")[0],
                           "action_dim": store.shape("action")[0]}
        if preset == "tiny":
            overrides["image_size"] = store.image_size
        for key, value in (("steps", steps), ("batch_size", batch_size), ("lr", lr),
                           ("denoiser", denoiser), ("checkpoint_every", checkpoint_every)):
            if value is not None:
                overrides[key] = value
        try:
            config = DiffusionPolicyConfig.preset_named(preset, **overrides)
        except (TypeError, ValueError) as err:
            raise click.UsageError(str(err)) from None
        done = 0
        if resume:
            resumable = [p for p in checkpoints(out) if (p / "optimizer.safetensors").is_file()]
            done = checkpoint_step(resumable[-1]) if resumable else 0
        try:
            with _bar(config.steps, "train-policy", "step") as bar:
                bar(done)
                train_diffusion_policy(store, out, config, device=device, progress=bar,
                                       resume=resume, tensorboard=tensorboard)
        except _errors() as err:
            raise click.ClickException(str(err)) from None
    summary = run_summary(out)
    summary.pop("data", None)
    _echo_json(summary)


@click.command("eval-policy")
@click.option("--policy", "policy_path", required=True, help=POLICY_HELP)
@click.option("--env", "env_name", default="dubins-gap", show_default=True, help=ENV_HELP)
@click.option("--episodes", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for the rollouts store (OUT/rollouts) and OUT/metrics.json.")
@click.option("--seed", type=click.IntRange(min=0), default=1000, show_default=True,
              help="Collection seed (not the demonstrations' 0, whose starts it would replay).")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--max-steps", type=click.IntRange(min=1), default=None,
              help="Steps after which an episode is truncated (default: the spec's).")
@click.option("--ood", is_flag=True,
              help="Start anywhere in the state space instead of the demonstrations' box.")
@click.option("--device", default="cpu", show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace an existing OUT/rollouts store.")
def eval_policy(policy_path: str, env_name: str, episodes: int, out: Path, seed: int,
                workers: int, max_steps: int | None, ood: bool, device: str,
                overwrite: bool) -> None:
    """Roll a trained policy out unfiltered; report its safe and goal rates."""
    from latentshield.cli import check_device, check_out
    from latentshield.policies.diffusion import evaluate_policy, load_diffusion_policy, ood_start

    check_device(device)
    check_out(out, POLICY_EVAL)
    try:
        policy = load_diffusion_policy(policy_path, device=device)
        check_out(out, POLICY_EVAL, claim=True)
        overrides = ood_start(env_name) if ood else None
        with _bar(episodes, "eval-policy", "episode") as bar:
            metrics = evaluate_policy(policy, env_name, episodes=episodes, out=out / "rollouts",
                                      seed=seed, workers=workers, max_steps=max_steps,
                                      env_overrides=overrides, overwrite=overwrite,
                                      progress=bar)
    except KeyError as err:
        raise click.BadParameter(str(err.args[0]), param_hint="--env") from None
    except _errors() as err:
        raise click.ClickException(str(err)) from None
    metrics["policy"] = policy_path
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    _echo_json({k: v for k, v in metrics.items() if k != "collect"} | {"out": str(out)})


@click.command("rollout-checkpoints")
@click.option("--policy", "run", type=click.Path(file_okay=False, path_type=Path),
              required=True, help="A trained diffusion policy's run folder.")
@click.option("--env", "env_name", default="dubins-gap", show_default=True, help=ENV_HELP)
@click.option("--episodes", type=click.IntRange(min=1), required=True,
              help="Episodes per checkpoint.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Episode store to create (world-model data).")
@click.option("--steps", "step_list", default=None,
              help="Comma-separated checkpoint steps to roll out (default: all).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--max-steps", type=click.IntRange(min=1), default=None,
              help="Steps after which an episode is truncated (default: the spec's).")
@click.option("--overwrite", is_flag=True, help="Replace an existing store at --out.")
def rollout_checkpoints_cmd(run: Path, env_name: str, episodes: int, out: Path,
                            step_list: str | None, seed: int, workers: int,
                            max_steps: int | None, overwrite: bool) -> None:
    """Roll out a run's intermediate checkpoints from out-of-distribution starts (§9.2)."""
    from latentshield.cli import check_out
    from latentshield.outputs import STORE
    from latentshield.policies.diffusion import rollout_checkpoints
    from latentshield.policies.diffusion.run import checkpoints

    check_out(out, STORE)
    steps = None
    if step_list is not None:
        try:
            steps = [int(s) for s in step_list.split(",")]
        except ValueError:
            raise click.BadParameter(f"must be comma-separated integers, got {step_list!r}",
                                     param_hint="--steps") from None
    n = len(steps) if steps is not None else len(checkpoints(run))
    try:
        with _bar(n * episodes, "rollout-checkpoints", "episode") as bar:
            summary = rollout_checkpoints(run, env_name, episodes, out, steps=steps, seed=seed,
                                          workers=workers, max_steps=max_steps,
                                          overwrite=overwrite, progress=bar)
    except KeyError as err:
        raise click.BadParameter(str(err.args[0]), param_hint="--env") from None
    except _errors() as err:
        raise click.ClickException(str(err)) from None
    _echo_json(summary)
