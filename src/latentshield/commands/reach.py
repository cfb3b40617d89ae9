"""CLI commands of the reachability stage: ``train-value`` and ``eval-value``.

Registered on the ``latentshield`` group in ``latentshield.cli``.
"""

from __future__ import annotations

from pathlib import Path

import click

from latentshield.commands import common

__all__ = ["COMMANDS", "eval_value_command", "train_value_command"]


def _position(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"expected 'x,y', got {text!r}",
                                 param_hint="--constraint") from None
    return x, y


def _evaluate(run: Path, device: str, n: int, headings: int, constraints: int, starts: int,
              seed: int) -> dict:
    from latentshield.reach.evaluate import evaluate_run
    from latentshield.reach.run import read_value_config

    total = constraints if read_value_config(run)["conditioned"] else 1
    with common.progress_bar(total, "eval-value", "problem") as update:
        return evaluate_run(run, device=device, n=n, headings=headings, n_constraints=constraints,
                            n_starts=starts, seed=seed, progress=update)


_eval_options = common.option_set(
    click.option("--grid", "grid_n", type=click.IntRange(min=2), default=51, show_default=True,
                 help="Positions per axis of the evaluation grid."),
    click.option("--headings", type=click.IntRange(min=1), default=6, show_default=True,
                 help="Headings of the evaluation grid."),
    click.option("--constraints", type=click.IntRange(min=1), default=50, show_default=True,
                 help="Constraint positions a conditioned run is averaged over."),
    click.option("--starts", type=click.IntRange(min=1), default=250, show_default=True,
                 help="Ground-truth-safe initial states for safe_rate."),
)


@click.command("train-value")
@common.wm_option
@click.option("--margin", "margin_run", type=common.RUN_DIR, required=True,
              help="Margin run folder.")
@click.option("--nominal", default="none", show_default=True,
              help="Nominal policy mixed into imagination: none, or a diffusion-policy run.")
@click.option("--mix", type=click.FloatRange(0, 1), default=0.5, show_default=True,
              help="Probability that an imagined episode is driven by the nominal policy.")
@click.option("--conditioned", is_flag=True,
              help="Condition critic and actor on a constraint embedding (projector margin; "
                   "each episode draws its constraint from dataset images).")
@click.option("--hindsight", type=click.FloatRange(0, 1), default=None,
              help="With --conditioned: the share of imagined episodes whose constraint is a "
                   "later frame of their start's data episode (on the path the data took) "
                   "instead of a random dataset frame. Default: the preset's (0).")
@click.option("--constraint", "constraint", default=None,
              help="Fixed constraint position 'x,y' for a projector margin (e.g. 0,0).")
@click.option("--delta", type=float, default=None,
              help="Similarity-margin threshold δ (default: the nominal δ of the benchmark's "
                   "constraint radius; or the delta `latentshield calibrate` wrote).")
@click.option("--bootstrap", type=click.Choice(["actor", "paper", "stored"]), default="actor",
              show_default=True,
              help="Bootstrap action a′ of the critic's target: actor (π̄(z′) for every "
                   "transition: Q(z, a) = 'a, then π_safe', what the filters read), paper "
                   "(latent-cbf eq. 7: π̄(z′) for safety-policy transitions, the stored next "
                   "nominal action for nominal ones) or stored (the stored next action for "
                   "every transition).")
@click.option("--preset", type=click.Choice(["tiny", "quick", "paper"]), default="quick",
              show_default=True)
@click.option("--updates", type=click.IntRange(min=1), default=None,
              help="Override the preset's number of DDPG updates.")
@common.seed_option()
@click.option("--out", type=common.OUT_DIR, required=True, help="Value run folder to create.")
@click.option("--device", default="cpu", show_default=True)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its checkpoint.")
@click.option("--tensorboard", is_flag=True, help="Also write TensorBoard scalars ([tb] extra).")
@common.wandb_option
@click.option("--eval/--no-eval", "do_eval", default=True, show_default=True,
              help="Evaluate against ground truth afterwards (OUT/metrics.json).")
@_eval_options
@common.maps_errors(KeyError)
def train_value_command(wm_run: Path, margin_run: Path, nominal: str, mix: float,
                        conditioned: bool, hindsight: float | None, constraint: str | None,
                        delta: float | None,
                        bootstrap: str, preset: str, updates: int | None, seed: int,
                        out: Path, device: str, resume: bool, tensorboard: bool,
                        wandb_project: str | None, do_eval: bool, grid_n: int, headings: int,
                        constraints: int, starts: int) -> None:
    """Learn a safety value (critic + safety actor) by DDPG in the world model's imagination."""
    from latentshield.margins.run import read_margin_config
    from latentshield.reach.config import ValueConfig
    from latentshield.reach.nominal import load_nominal
    from latentshield.reach.run import RUN_FORMAT
    from latentshield.reach.train import train_value

    common.check_device(device)
    common.check_out(out, RUN_FORMAT)
    kind = read_margin_config(margin_run)["kind"]
    if kind != "projector":
        for option, given in (("--delta", delta is not None),
                              ("--constraint", constraint is not None),
                              ("--conditioned", conditioned),
                              ("--hindsight", hindsight is not None)):
            if given:
                raise click.BadParameter(
                    f"applies to a projector (similarity) margin; {margin_run} is a {kind} "
                    "margin", param_hint=option)
    overrides: dict = {"mix": mix, "seed": seed, "bootstrap": bootstrap,
                       **common.given(updates=updates)}
    if hindsight is not None:
        if not conditioned:
            raise click.BadParameter("relabels the constraints of a conditioned value; pass "
                                     "--conditioned", param_hint="--hindsight")
        overrides["hindsight"] = hindsight
    config = ValueConfig.preset_named(preset, **overrides)
    policy = load_nominal(nominal, device=device, seed=seed)
    with common.wandb_logger(wandb_project, out, "train-value", config, resume=resume,
                             wm=wm_run, margin=margin_run, nominal=nominal) as extra:
        with common.progress_bar(config.updates, "train-value", "update") as update:
            train_value(wm_run, margin_run, out, config, nominal=policy, nominal_name=nominal,
                        conditioned=conditioned, fixed_constraint=_position(constraint),
                        margin_delta=delta, device=device, resume=resume,
                        tensorboard=tensorboard, progress=update, extra_loggers=extra)
        if do_eval:
            metrics = _evaluate(out, device, grid_n, headings, constraints, starts, seed)
            common.log_figure(extra, config.updates, "value/slices", out / "value_slices.png")
            for logger in extra:
                logger.summary({"eval": {"grid": metrics["grid"],
                                         "safe_rate": metrics["safe_rate"]}})
    if do_eval:
        common.echo_json({"grid": metrics["grid"], "safe_rate": metrics["safe_rate"]})


@click.command("eval-value")
@click.option("--value", "value_run", type=common.RUN_DIR, required=True, help="Value run folder.")
@click.option("--device", default="cpu", show_default=True)
@common.seed_option()
@_eval_options
@common.maps_errors(KeyError)
def eval_value_command(value_run: Path, device: str, seed: int, grid_n: int, headings: int,
                       constraints: int, starts: int) -> None:
    """Evaluate a value run against ground truth; write RUN/metrics.json, value_slices.png."""
    common.check_device(device)
    metrics = _evaluate(value_run, device, grid_n, headings, constraints, starts, seed)
    common.echo_json({"grid": metrics["grid"], "safe_rate": metrics["safe_rate"]})


COMMANDS = (train_value_command, eval_value_command)
