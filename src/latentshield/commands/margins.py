"""CLI commands of the margins stage: ``train-margin``, ``calibrate`` and ``plot-margins``.

Registered on the ``latentshield`` group in ``latentshield.cli``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import click

from latentshield.commands import common

__all__ = ["COMMANDS", "calibrate_command", "plot_margins_command", "train_margin_command"]

CALIBRATION = "latentshield.calibration"


@click.command("train-margin")
@common.wm_option
@click.option("--kind", type=click.Choice(["classifier", "gp", "projector"]), required=True,
              help="classifier: hinge sign loss (NoGP); gp: smooth WGAN-GP margin; projector: "
                   "anysafe failure projector (similarity margin).")
@click.option("--out", type=common.OUT_DIR, required=True, help="Margin run folder to create.")
@click.option("--preset", type=click.Choice(["tiny", "quick", "paper"]), default="quick",
              show_default=True, help="Network and schedule sizes.")
@common.steps_option
@common.seed_option()
@click.option("--data", "eval_data", type=common.RUN_DIR, default=None,
              help="Episode store whose trajectories the metrics use (e.g. nominal-policy "
                   "rollouts; all its episodes). Default: the held-out episodes of the "
                   "world model's training store.")
@click.option("--train-data", type=common.RUN_DIR, default=None,
              help="Episode store to train on (its training split). Default: the world "
                   "model's training store.")
@click.option("--history", type=click.IntRange(min=1), default=4, show_default=True,
              help="Frames of straight driving before a rendered grid state (figures, "
                   "constraint images).")
@click.option("--figure/--no-figure", default=True, show_default=True,
              help="Write OUT/margin_slices.png.")
@common.device_option
@click.option("--tensorboard", is_flag=True, help="Also write TensorBoard scalars ([tb] extra).")
@common.wandb_option
@click.option("--fail-outside-bounds", is_flag=True,
              help="Relabel failure from the stored states with leaving the arena as failure "
                   "too (the training store's spec with fail_outside_bounds; classifier and "
                   "gp only).")
@common.maps_errors(KeyError)
def train_margin_command(wm_run: Path, kind: str, out: Path, preset: str, steps: int | None,
                         seed: int, eval_data: Path | None, train_data: Path | None,
                         history: int, figure: bool, device: str, tensorboard: bool,
                         wandb_project: str | None, fail_outside_bounds: bool) -> None:
    """Train a margin function on frozen world-model features; write OUT/metrics.json."""
    from latentshield.data import EpisodeStore
    from latentshield.margins.config import config_for
    from latentshield.margins.run import RUN_FORMAT
    from latentshield.margins.train import store_spec, train_margin, world_model_store

    common.check_device(device)
    common.check_out(out, RUN_FORMAT)
    with common.usage_errors():
        config = config_for(kind, preset, seed=seed, **common.given(steps=steps))
    label_spec = None
    if fail_outside_bounds:
        path = train_data if train_data is not None else world_model_store(wm_run)[0]
        base = store_spec(EpisodeStore.open(path))
        if base is None:
            raise click.ClickException(f"{path} records no benchmark spec to relabel with")
        label_spec = base.replace(fail_outside_bounds=True)
    with common.wandb_logger(wandb_project, out, "train-margin", config, kind=kind,
                             wm=wm_run) as extra:
        with common.progress_bar(None, "encode", "episode") as enc, \
                common.progress_bar(config.steps, f"train-margin {kind}", "step") as bar:
            metrics = train_margin(wm_run, out, config, data=train_data, eval_data=eval_data,
                                   label_spec=label_spec, device=device, history=history,
                                   figure=figure, tensorboard=tensorboard, progress=bar,
                                   encode_progress=enc, extra_loggers=extra)
        for logger in extra:
            logger.summary({"eval": metrics})
    keys = ("f1", "confusion", "smoothness_mean", "smoothness_std", "abs_margin_mean",
            "pair_mse")
    common.echo_json({"out": str(out), "kind": kind,
                      **{k: metrics[k] for k in keys if k in metrics}})


@click.command("calibrate")
@common.wm_option
@click.option("--projector", "projector_run", type=common.RUN_DIR, required=True,
              help="Margin run of kind projector.")
@click.option("--alpha", type=click.FloatRange(0, 1, min_open=True, max_open=True),
              default=0.005, show_default=True, help="Miss rate: recall ≥ 1 − alpha.")
@click.option("--radius", type=click.FloatRange(0, min_open=True), default=0.5,
              show_default=True,
              help="Pairs whose positions lie within this distance [m] are positive.")
@click.option("--out", type=common.OUT_DIR, required=True, help="Folder for metrics.json.")
@click.option("--data", type=common.RUN_DIR, default=None,
              help="Labelled episode store. Default: the world model's training store, "
                   "held-out episodes (another store: all its episodes).")
@click.option("--frames", type=click.IntRange(min=2), default=3000, show_default=True,
              help="Frames per half of a calibration/test split (a pool of 2 × FRAMES "
                   "held-out frames).")
@click.option("--confidence", type=click.FloatRange(0, 1, min_open=True, max_open=True),
              default=0.9, show_default=True,
              help="Probability that the recall of the calibrated δ is ≥ 1 − α (training-"
                   "conditional rank); 1 − α then holds for this calibration, not only on "
                   "average.")
@click.option("--splits", type=click.IntRange(min=1), default=20, show_default=True,
              help="Random calibration/test splits of the frames over which the held-out "
                   "recall (mean, 5th percentile) is measured.")
@common.seed_option()
@common.device_option
@common.maps_errors(KeyError)
def calibrate_command(wm_run: Path, projector_run: Path, alpha: float, radius: float, out: Path,
                      data: Path | None, frames: int, confidence: float, splits: int,
                      seed: int, device: str) -> None:
    """Conformally calibrate a projector's threshold δ on held-out frames.

    One score per frame (its least similar positive partner), so a held-out frame has all its
    positive pairs flagged with probability ≥ 1 − alpha; δ uses all scored frames, the recall
    is checked on SPLITS random half/half splits.
    """
    from latentshield.data import EpisodeStore
    from latentshield.margins.calibrate import calibrate_projector
    from latentshield.margins.projector import SimilarityMargin
    from latentshield.margins.run import load_margin
    from latentshield.margins.train import eval_episodes, world_model_store
    from latentshield.provenance import run_digest
    from latentshield.serialize import jsonable
    from latentshield.worldmodels.registry import load_world_model

    common.check_device(device)
    common.check_out(out, CALIBRATION)
    margin = load_margin(projector_run, device, world_model_run=wm_run)
    if not isinstance(margin, SimilarityMargin):
        raise click.ClickException(f"{projector_run} is a {margin.kind} margin; calibrate "
                                   "needs a run of kind projector")
    wm = load_world_model(wm_run, device)
    default_store, holdout = world_model_store(wm_run)
    path = data if data is not None else default_store
    store = EpisodeStore.open(path)
    episodes, which = eval_episodes(path, default_store, len(store), holdout)
    with common.progress_bar(int(episodes.size), "calibrate: encode", "episode") as bar:
        result = calibrate_projector(wm, margin, store, episodes, alpha=alpha, radius=radius,
                                     frames=frames, splits=splits, seed=seed,
                                     confidence=confidence, progress=bar)
    result |= {"store": str(Path(path).resolve()), "episodes": which,
               "projector": str(projector_run.resolve()), "world_model": str(wm_run.resolve()),
               "projector_digest": run_digest(projector_run),
               "world_model_digest": run_digest(wm_run)}
    common.check_out(out, CALIBRATION, claim=True)
    (out / "metrics.json").write_text(json.dumps(jsonable(result), indent=2, sort_keys=True))
    keys = ("delta", "unit", "n_units", "n_pairs", "recall", "recall_p5", "fpr")
    common.echo_json({"out": str(out), **{k: result[k] for k in keys}})


def _point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"a point must be 'x,y', got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise click.BadParameter(f"a point must be finite, got {text!r}")
    return x, y


@click.command("plot-margins")
@common.wm_option
@click.option("--margin", "margin_runs", type=common.RUN_DIR, multiple=True, required=True,
              help="Margin run folder; repeat to compare (e.g. classifier and gp).")
@click.option("--out", type=common.OUT_FILE, required=True, help="PNG file to write.")
@click.option("--theta", type=float, default=0.0, show_default=True, help="Heading [rad].")
@click.option("--grid", "n", type=click.IntRange(min=3), default=41, show_default=True,
              help="Grid points per axis.")
@click.option("--constraint", "constraints", multiple=True,
              help="Constraint position 'x,y' for projector runs; repeat for several panels "
                   "(default: the benchmark's constraint and the point at 75 % / 30 % of the "
                   "workspace, (0.75, -0.6) on the Dubins benchmarks).")
@click.option("--delta", type=float, default=None,
              help="Threshold δ of projector runs (default: the nominal δ of the benchmark's "
                   "constraint radius).")
@click.option("--history", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--device", default="cpu", show_default=True)
@common.maps_errors(KeyError)
def plot_margins_command(wm_run: Path, margin_runs: tuple[Path, ...], out: Path, theta: float,
                         n: int, constraints: tuple[str, ...], delta: float | None,
                         history: int, device: str) -> None:
    """Margins over the (x, y) plane side by side (latent-cbf Fig. 2, anysafe Fig. 3)."""

    from latentshield import benchmarks
    from latentshield.data import EpisodeStore
    from latentshield.eval.plots import plot_margin_slices
    from latentshield.margins.encode import encode_states
    from latentshield.margins.evaluate import margin_slice, workspace_point
    from latentshield.margins.projector import SimilarityMargin, nominal_delta
    from latentshield.margins.run import load_margin, read_margin_config
    from latentshield.margins.train import store_spec, world_model_store
    from latentshield.worldmodels.registry import load_world_model

    common.check_device(device)
    common.check_image_path(out)
    common.check_file_out(out)
    points = [_point(c) for c in constraints]
    kinds = {run: read_margin_config(run)["kind"] for run in margin_runs}
    if "projector" not in kinds.values():
        for option, given in (("--delta", delta is not None), ("--constraint", points)):
            if given:
                raise click.BadParameter(
                    f"{option} applies to projector (similarity) margins; "
                    f"{', '.join(f'{r} is a {k} margin' for r, k in kinds.items())}",
                    param_hint=option)
    wm = load_world_model(wm_run, device)
    store_path, _ = world_model_store(wm_run)
    spec = store_spec(EpisodeStore.open(store_path))
    if spec is None:
        raise click.ClickException(f"{store_path}: the store names no Dubins benchmark spec")
    bench = benchmarks.get(spec)
    circles = list(bench.failure_discs(spec))
    panels = []
    x = y = None
    for run in margin_runs:
        margin = load_margin(run, device, world_model_run=wm_run)
        if isinstance(margin, SimilarityMargin):
            radius = bench.constraint_radius(spec)
            d = nominal_delta(radius, bench.similarity_unit(spec)) if delta is None else delta
            centre = bench.constraint_centre(spec) or workspace_point(bench, spec, 0.5, 0.5)
            for cx, cy in points or [centre, workspace_point(bench, spec, 0.75, 0.3)]:
                zc = encode_states(wm, spec, bench.states_at(spec, [[cx, cy]]), history=history)[0]
                x, y, v = margin_slice(wm, margin, spec, n=n, theta=theta, constraint=zc,
                                       delta=d, history=history)
                panels.append((f"{run.name}: constraint ({cx:.2f}, {cy:.2f}), δ = {d:.3f}",
                               v, [(cx, cy, radius)]))
        else:
            x, y, v = margin_slice(wm, margin, spec, n=n, theta=theta, history=history)
            panels.append((f"{run.name} ({margin.kind})", v, circles))
    path = plot_margin_slices(x, y, panels, out, title=f"margins at θ = {theta:.2f} rad")
    common.echo_json({"out": str(path), "panels": [p[0] for p in panels]})


COMMANDS = (train_margin_command, calibrate_command, plot_margins_command)
