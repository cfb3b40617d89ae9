"""CLI commands of the whole pipeline: ``demo`` (both papers' experiments at CPU sizes) and
``reproduce`` (one paper's experiment at the paper's sizes); both run `latentshield.demo`'s
pipeline and write a report."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import click

from latentshield.commands import common

__all__ = ["COMMANDS", "demo", "reproduce"]

BENCH_FILE = click.Path(dir_okay=False, exists=True, path_type=Path)


def _stage_bars() -> Callable[[str, int, int], None]:
    """`progress(label, done, total)` for `run_demo`: one tqdm bar per stage label."""
    bars: dict[str, object] = {}

    def progress(label: str, done: int, total: int) -> None:
        from tqdm.auto import tqdm

        bar = bars.get(label)
        if bar is None:
            bar = bars[label] = tqdm(total=total, desc=label, file=sys.stderr, dynamic_ncols=True)
        if not bar.disable and bar.n < total:
            bar.update(done - bar.n)
            if done >= total:
                bar.close()

    return progress


def _experiments(text: str) -> tuple[str, ...]:
    """The experiments of ``--experiments`` (comma-separated; 'both' / 'all': the papers'
    two), in the demo's order, or a `click.BadParameter` naming the valid ones."""
    from latentshield.demo import DEFAULT_EXPERIMENTS, EXPERIMENTS

    names: list[str] = []
    for name in (n.strip() for n in text.split(",")):
        for exp in DEFAULT_EXPERIMENTS if name in ("both", "all") else (name,):
            if exp not in EXPERIMENTS:
                raise click.BadParameter(
                    f"unknown experiment {exp!r}; valid: {', '.join(EXPERIMENTS)}, both, all",
                    param_hint="'--experiments'")
            names.append(exp)
    return tuple(e for e in EXPERIMENTS if e in names)


@click.command()
@click.option("--out", type=common.OUT_DIR, default=Path("report"),
              show_default=True, help="Report folder (report.md, metrics.json, figures).")
@click.option("--work", type=common.OUT_DIR,
              default=Path("runs/demo"), show_default=True,
              help="Folder for stage outputs; finished stages found here are reused.")
@click.option("--preset", type=click.Choice(["tiny", "quick"]), default="quick",
              show_default=True, help="tiny: a few minutes, for tests; quick: the CPU demo.")
@click.option("--experiment", "--experiments", "experiment", default="both",
              show_default=True, metavar="NAMES",
              help="Comma-separated experiments: latent-cbf, anysafe (the papers'; 'both' or "
                   "'all' is the two), pusht (PushT keep-out) and pusht-anysafe (PushT with "
                   "run-time constraints); the PushT ones are not run by default, e.g. "
                   "--experiments pusht,pusht-anysafe or --experiments both,pusht.")
@click.option("--bench", type=BENCH_FILE,
              default=None, help="Filter-latency JSON (bench-filter / benchmarks/"
                                 "filter_speed.py) to report instead of the bench stage's "
                                 "(e.g. one measured on a GPU).")
@click.option("--jobs", type=click.IntRange(min=1), default=2, show_default=True,
              help="Experiment lanes run at the same time, each in its own process with an "
                   "equal share of the torch threads (1: one after the other).")
@click.option("--wm-aux-state/--no-wm-aux-state", default=None,
              help="Train the world models with the simulator's state as a training-only "
                   "auxiliary target (a research option: nothing is image-only then; the "
                   "report and metrics.json say so). Default: off (image-only).")
@click.option("--until", "until", default=None, metavar="STAGE",
              help="Run each chosen experiment's chain up to and including STAGE (a stage "
                   "all of them have, e.g. wm or policy) and stop there, without a report; "
                   "the stages stay in WORK for a later run to reuse.")
def demo(out: Path, work: Path, preset: str, experiment: str, bench: Path | None,
         jobs: int, wm_aux_state: bool | None, until: str | None) -> None:
    """Run the whole pipeline of both papers' experiments and write a report.

    anysafe: collect → gt → hj → wm → proj → calibrate → value-cond, value-fixed →
    closed-loop. latent-cbf: collect → gt → demos → policy → rollouts → merge → wm → nominal
    → margin-gp / margin-classifier → value-gp / value-nogp / value-gp-s1 → filters, and the
    workspace variant gt-ws → margin-gp-ws → value-gp-ws → filters-ws. pusht (with
    --experiments pusht): latent-cbf's chain on PushT keep-out with scripted demonstrations
    and without a ground truth. pusht-anysafe: collect → demos → policy → merge → wm → proj
    → calibrate → value-cond (without the frames near the zones chosen before training) →
    closed-loop at those zones. Finished stages in WORK are reused; a change upstream re-runs
    the stages below it (docs/pipeline.md).
    """
    from latentshield.demo import DemoConfig, run_demo
    from latentshield.demo.experiments import check_until

    cfg = DemoConfig.preset_named(preset)
    if wm_aux_state is not None:
        cfg = cfg.replace(wm_aux_state=wm_aux_state)
    experiments = _experiments(experiment)
    try:
        check_until(experiments, until)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--until") from None
    for claim in (False, True):  # both folders checked before either is claimed
        common.check_out(out, "latentshield.demo-report", claim=claim)
        common.check_out(work, "latentshield.demo-work", claim=claim)
    report = run_demo(out, work, cfg, experiments, progress=_stage_bars(), bench=bench,
                      jobs=jobs, until=until)
    common.echo_json({"out": None if until else str(out), "until": until,
                      "wall_seconds": report["wall_seconds"], "stages": report["stages"]})


@click.command()
@click.argument("experiment", type=click.Choice(["latent-cbf", "anysafe", "both"]))
@click.option("--preset", type=click.Choice(["paper", "quick", "tiny"]), default="paper",
              show_default=True, help="paper: the papers' sizes (GPU); quick / tiny: as demo.")
@click.option("--device", default="cuda", show_default=True,
              help="torch device every training and evaluation stage runs on.")
@click.option("--out", type=common.OUT_DIR, required=True,
              help="Folder for the report (OUT/report) and the stages (OUT/work).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Simulation processes of the collection stages (default: the preset's).")
@common.seed_option()
@click.option("--bench", type=BENCH_FILE,
              default=None, help="Filter-latency JSON to plot in the report.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="With 'both': experiments run at the same time, one process each.")
def reproduce(experiment: str, preset: str, device: str, out: Path, workers: int | None,
              seed: int, bench: Path | None, jobs: int) -> None:
    """Reproduce one paper's experiment at the paper's sizes (the demo's pipeline).

    The paper preset: 128² images, 4000 random episodes, 200 MPPI demonstrations, 20 policy
    checkpoints × 190 OOD rollouts, and the paper preset of every stage (world model 40k steps,
    diffusion policy 500k steps, value 200k updates, margins and projector). Stages are cached
    in OUT/work, so an interrupted run continues where it stopped.

    Expected GPU time: not measured yet (no GPU in this project's sessions so far). Estimate
    for one A100/H100-class GPU: latent-cbf about 12-25 h (diffusion policy 500k steps 5-10 h;
    checkpoint rollouts, whose policy runs on the CPU, several hours; two value runs 1-2 h
    each; filters 1-3 h; world model 0.5-1 h); anysafe about 1.5-3 h (world model, projector,
    two value runs). The reasoning is in docs/pipeline.md.
    """
    from latentshield.demo import DEFAULT_EXPERIMENTS, DemoConfig, run_demo

    common.check_device(device)
    common.check_out(out, "latentshield.reproduce")
    with common.usage_errors():
        cfg = DemoConfig.preset_named(preset, device=device, seed=seed,
                                      **common.given(workers=workers))
    experiments = DEFAULT_EXPERIMENTS if experiment == "both" else (experiment,)
    common.check_out(out, "latentshield.reproduce", claim=True)
    report = run_demo(out / "report", out / "work", cfg, experiments, progress=_stage_bars(),
                      bench=bench, jobs=jobs)
    common.echo_json({"out": str(out / "report"), "stages": report["stages"]})


COMMANDS = (demo, reproduce)
