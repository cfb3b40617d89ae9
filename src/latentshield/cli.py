"""The ``latentshield`` command line: one sub-command per pipeline stage.

The CLI is the only place that talks to the terminal: it turns the library's ``progress``
callbacks into tqdm bars and prints short JSON summaries of what it wrote.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import click

from latentshield import __version__


# ---------------------------------------------------------------- helpers
@contextlib.contextmanager
def progress_bar(total: int | None, desc: str, unit: str) -> Iterator[Callable[[int], None]]:
    """A tqdm bar on stderr exposed as the library's ``progress(n)`` callback."""
    from tqdm.auto import tqdm

    with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True) as bar:
        yield bar.update


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(
            f"{what} must be {n} comma-separated numbers, got {text!r}"
        ) from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise click.BadParameter(
            f"{what} must be {n} finite comma-separated numbers, got {text!r}"
        )
    return values


def _env_overrides(size: int | None, constraint: str | None) -> dict:
    overrides: dict = {}
    if size is not None:
        overrides["image_size"] = size
    if constraint is not None:
        overrides["constraint"] = _floats(constraint, 2, "--constraint")
    return overrides


def _spec(env: str, overrides: dict):
    from latentshield import benchmarks

    try:
        return benchmarks.spec(env, **overrides)
    except KeyError as err:
        raise click.BadParameter(str(err.args[0]), param_hint="--env") from None
    except (TypeError, ValueError) as err:
        raise click.UsageError(str(err)) from None


def _echo_json(obj: dict) -> None:
    click.echo(json.dumps(obj, indent=2, sort_keys=True))


def check_device(device: str, param_hint: str = "--device") -> str:
    """`device` unchanged, or a usage error when torch cannot use it here (a malformed name, or
    CUDA / MPS on a torch that has none)."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise click.BadParameter(f"{device!r} is not a torch device (e.g. cpu, cuda, cuda:1)",
                                 param_hint=param_hint) from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise click.BadParameter(
                f"{device}: CUDA is not available here (this torch {torch.__version__} has no "
                "CUDA or sees no GPU); use --device cpu", param_hint=param_hint)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise click.BadParameter(f"{device}: this machine has "
                                     f"{torch.cuda.device_count()} CUDA device(s)",
                                     param_hint=param_hint)
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise click.BadParameter(f"{device}: MPS is not available here; use --device cpu",
                                 param_hint=param_hint)
    return device


def check_out(path: Path, kind: str, *, claim: bool = False) -> Path:
    """`outputs.check_output` (or, with `claim`, `outputs.claim_output`: create the folder and
    mark a result folder) with its refusal as a click error."""
    from latentshield.outputs import OutputError, check_output, claim_output

    try:
        return (claim_output if claim else check_output)(path, kind)
    except OutputError as err:
        raise click.ClickException(str(err)) from None


def check_file_out(path: Path) -> Path:
    """`outputs.check_file_output` with its refusal as a click error."""
    from latentshield.outputs import OutputError, check_file_output

    try:
        return check_file_output(path)
    except OutputError as err:
        raise click.ClickException(str(err)) from None


def check_image_path(path: Path, param_hint: str = "--out") -> Path:
    """`path` unchanged if its extension names an image format matplotlib writes."""
    from matplotlib.figure import Figure

    formats = sorted(Figure().canvas.get_supported_filetypes())
    ext = path.suffix[1:].lower()
    if ext not in formats:
        got = f"'.{ext}'" if ext else "no extension"
        raise click.BadParameter(f"{path}: {got}; the image format is read from the extension, "
                                 f"one of {', '.join('.' + f for f in formats)}",
                                 param_hint=param_hint)
    return path


def _check_constraint(env: str, constraint: str | None) -> None:
    """Refuse --constraint for a benchmark without a run-time constraint (dubins-gap)."""
    if constraint is None:
        return
    from latentshield import benchmarks

    try:
        default = benchmarks.spec(env)
    except KeyError as err:
        raise click.BadParameter(str(err.args[0]), param_hint="--env") from None
    if default.constraint is None:
        raise click.BadParameter(f"{env} has no run-time constraint (only dubins-anysafe "
                                 "has); leave --constraint out", param_hint="--constraint")


_READ_ONLY_ERRNOS = (errno.EACCES, errno.EPERM, errno.EROFS)


class _Main(click.Group):
    """The command group; a permission error anywhere becomes a message naming the path."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except OSError as err:
            if err.errno not in _READ_ONLY_ERRNOS:
                raise
            from latentshield.outputs import read_only_message

            raise click.ClickException(read_only_message(err.filename or "--out", err)
                                       ) from None


ENV_HELP = "Benchmark name, e.g. dubins-gap or dubins-anysafe."
GROUND_TRUTH = "latentshield.ground-truth"
CONSTRAINT_HELP = "Failure-disc centre 'x,y' for benchmarks with a constraint (dubins-anysafe)."


# ---------------------------------------------------------------- the group
@click.group(cls=_Main, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="latentshield")
def main() -> None:
    """latentshield: safety filters for image-based robot policies, learned in latent space.

    Stages: render → collect → gt (ground truth) → … Each writes a self-describing folder.
    """


@main.command()
@click.option("--env", "env_name", required=True, help=ENV_HELP)
@click.option("--state", required=True, help="Car state 'x,y,theta' (metres, radians).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="PNG file to write.")
@click.option("--size", type=int, default=None, help="Image side in pixels (default: the spec's).")
@click.option("--goal-y", type=float, default=None,
              help="Goal y for benchmarks with a goal (default: the middle of its range).")
@click.option("--constraint", default=None, help=CONSTRAINT_HELP)
def render(env_name: str, state: str, out: Path, size: int | None, goal_y: float | None,
           constraint: str | None) -> None:
    """Render one frame of a benchmark at a given state to a PNG."""
    import matplotlib.image
    import numpy as np

    from latentshield.benchmarks.dubins.render import render as render_frame

    check_image_path(out)
    _check_constraint(env_name, constraint)
    spec = _spec(env_name, _env_overrides(size, constraint))
    s = np.array(_floats(state, 3, "--state"))
    check_file_out(out)
    goal = None
    if spec.has_goal:
        gy = float(np.mean(spec.goal_y_range)) if goal_y is None else goal_y
        goal = np.array([spec.goal_x, gy])
    image = render_frame(spec, s, goal)
    out.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(out, image)
    _echo_json({"out": str(out), "shape": list(image.shape), "env": spec.name})


@main.command()
@click.option("--env", "env_name", required=True, help=ENV_HELP)
@click.option("--policy", default="random", show_default=True,
              help="Data-collection policy: random, mppi, or the path of a trained "
                   "diffusion-policy run or one of its checkpoints.")
@click.option("--episodes", type=click.IntRange(min=1), required=True,
              help="Number of episodes in the finished store.")
@click.option("--max-steps", type=click.IntRange(min=1), default=None,
              help="Steps after which an episode is truncated (default: the spec's).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Store directory to create.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Collection seed; episode i depends only on (seed, i).")
@click.option("--workers", type=click.IntRange(min=0), default=1, show_default=True,
              help="Simulation processes (0: one per CPU core); the store is the same for any.")
@click.option("--size", type=click.IntRange(min=8), default=None,
              help="Image side in pixels (default: the spec's).")
@click.option("--constraint", default=None, help=CONSTRAINT_HELP)
@click.option("--overwrite", is_flag=True, help="Replace an existing store at --out.")
@click.option("--resume", is_flag=True,
              help="Extend an interrupted collection at --out (same env, policy and seed).")
def collect(env_name: str, policy: str, episodes: int, max_steps: int | None, out: Path,
            seed: int, workers: int, size: int | None, constraint: str | None,
            overwrite: bool, resume: bool) -> None:
    """Collect episodes of a benchmark into a chunked, compressed episode store."""
    import os

    from latentshield.data import EpisodeStore, StoreError
    from latentshield.data import collect as collect_episodes
    from latentshield.outputs import STORE

    _check_constraint(env_name, constraint)
    check_out(out, STORE)
    overrides = _env_overrides(size, constraint)
    workers = workers or os.cpu_count() or 1
    done = 0
    if resume and out.is_dir() and any(out.iterdir()):
        try:
            with EpisodeStore.open(out) as existing:
                done = min(len(existing), episodes)
        except StoreError as err:
            raise click.ClickException(str(err)) from None
    try:
        with progress_bar(episodes, "collect", "episode") as update:
            if done:
                update(done)
            summary = collect_episodes(
                env_name, policy, episodes=episodes, out=out, max_steps=max_steps, seed=seed,
                workers=workers, env_overrides=overrides, progress=update, overwrite=overwrite,
                resume=resume,
            )
    except KeyError as err:
        raise click.BadParameter(str(err.args[0]), param_hint="--env/--policy") from None
    except (StoreError, TypeError, ValueError) as err:
        raise click.ClickException(str(err)) from None
    _echo_json(summary)


@main.command("merge-data")
@click.argument("sources", nargs=-1, required=True,
                type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Store directory to create.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the episode shuffle.")
@click.option("--no-shuffle", is_flag=True, help="Keep the sources' order (no shuffle).")
@click.option("--overwrite", is_flag=True, help="Replace an existing store at --out.")
def merge_data(sources: tuple[Path, ...], out: Path, seed: int, no_shuffle: bool,
               overwrite: bool) -> None:
    """Merge episode stores of one benchmark (e.g. random + nominal + checkpoint rollouts)."""
    from latentshield.data import EpisodeStore, StoreError, merge_stores
    from latentshield.outputs import STORE

    check_out(out, STORE)
    try:
        total = 0
        for path in sources:
            with EpisodeStore.open(path) as store:
                total += len(store)
        with progress_bar(total, "merge", "episode") as update:
            summary = merge_stores(list(sources), out, shuffle=not no_shuffle, seed=seed,
                                   overwrite=overwrite, progress=update)
    except (StoreError, ValueError) as err:
        raise click.ClickException(str(err)) from None
    _echo_json(summary)


@main.command("check-store")
@click.argument("store", type=click.Path(exists=True, file_okay=False, path_type=Path))
def check_store(store: Path) -> None:
    """Read every chunk of an episode store and report the damaged episodes (exit 1 if any)."""
    from latentshield.data import EpisodeStore, StoreError

    try:
        with EpisodeStore.open(store, check_chunks=False) as s:
            n_chunks = sum(-(-s.total_steps // s.chunk_steps(k)) for k in s.keys)
            with progress_bar(n_chunks, "check-store", "chunk") as update:
                damage = s.verify(progress=update)
            summary = {
                "store": str(store), "format_version": s.format_version,
                "checksums": s.has_checksums, "episodes": len(s), "steps": s.total_steps,
                "chunks_checked": n_chunks,
                "damaged_episodes": sorted({e for d in damage for e in d.episodes}),
                "damaged_chunks": [d.to_dict() for d in damage], "ok": not damage,
            }
            if not s.has_checksums:
                summary["note"] = (f"format version {s.format_version}: this store carries no "
                                   "checksums, so only missing or undecodable chunks are "
                                   "detected (merge-data rewrites it with checksums)")
    except StoreError as err:
        raise click.ClickException(str(err)) from None
    _echo_json(summary)
    if damage:
        raise SystemExit(1)


@main.command()
@click.option("--env", "env_name", required=True, help=ENV_HELP)
@click.option("--constraint", default=None, help=CONSTRAINT_HELP)
@click.option("--grid", "n", type=click.IntRange(min=3), default=61, show_default=True,
              help="Grid points per axis for x and y.")
@click.option("--n-theta", type=click.IntRange(min=3), default=None,
              help="Grid points for θ (periodic; default: same as --grid).")
@click.option("--gamma", type=click.FloatRange(0, 1, min_open=True), default=1.0,
              show_default=True,
              help="Discount γ: < 1 solves V = (1-γ)ℓ + γ min{ℓ, max_a V(f)}; 1 solves "
                   "V = min{ℓ, max_a V(f)}.")
@click.option("--actions", "n_actions", type=click.IntRange(min=2), default=3, show_default=True,
              help="Number of evenly spaced normalised actions in [-1, 1].")
@click.option("--tol", type=float, default=1e-6, show_default=True,
              help="Stop when max |V_k+1 - V_k| falls below this.")
@click.option("--max-iters", type=click.IntRange(min=1), default=10_000, show_default=True)
@click.option("--device", default="cpu", show_default=True, help="torch device, e.g. cpu, cuda.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for value.npz, metrics.json and value_slices.png.")
def gt(env_name: str, constraint: str | None, n: int, n_theta: int | None, gamma: float,
       n_actions: int, tol: float, max_iters: int, device: str, out: Path) -> None:
    """Solve a benchmark's ground-truth safety value function on a grid."""
    from latentshield.eval.plots import plot_value_slices
    from latentshield.groundtruth import solve

    check_device(device)
    _check_constraint(env_name, constraint)
    check_out(out, GROUND_TRUTH)
    spec = _spec(env_name, _env_overrides(None, constraint))
    try:
        with progress_bar(None, "value iteration", "sweep") as progress:
            vf = solve(spec, n=n, n_theta=n_theta, gamma=gamma, n_actions=n_actions, tol=tol,
                       max_iters=max_iters, device=device, progress=progress)
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    check_out(out, GROUND_TRUTH, claim=True)
    vf.save(out)
    metrics = vf.metrics()
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    grid = vf.grid
    plot_value_slices(
        grid.x.numpy(), grid.y.numpy(), grid.theta.numpy(), vf.V.cpu().numpy(),
        out / "value_slices.png",
        circles=[(c.cx, c.cy, c.r) for c in spec.failure_circles],
        title=f"ground truth {spec.name}, γ = {gamma}",
    )
    _echo_json({"out": str(out), **metrics})


def _stage_bars() -> Callable[[str, int, int], None]:
    """`progress(label, done, total)` for `run_demo`: one tqdm bar per stage label."""
    bars: dict[str, object] = {}

    def progress(label: str, done: int, total: int) -> None:
        from tqdm.auto import tqdm

        bar = bars.get(label)
        if bar is None:
            bar = bars[label] = tqdm(total=total, desc=label, file=sys.stderr,
                                     dynamic_ncols=True)
        if not bar.disable and bar.n < total:
            bar.update(done - bar.n)
            if done >= total:
                bar.close()

    return progress


@main.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("report"),
              show_default=True, help="Report folder (report.md, metrics.json, figures).")
@click.option("--work", type=click.Path(file_okay=False, path_type=Path),
              default=Path("runs/demo"), show_default=True,
              help="Folder for stage outputs; finished stages found here are reused.")
@click.option("--preset", type=click.Choice(["tiny", "quick"]), default="quick",
              show_default=True, help="tiny: a few minutes, for tests; quick: the CPU demo.")
@click.option("--experiment", type=click.Choice(["both", "all", "latent-cbf", "anysafe"]),
              default="both", show_default=True,
              help="Run one paper's experiment or both ('all' is an alias of 'both').")
@click.option("--bench", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              default=None, help="Filter-latency JSON (bench-filter / benchmarks/"
                                 "filter_speed.py) to report instead of the bench stage's "
                                 "(e.g. one measured on a GPU).")
@click.option("--jobs", type=click.IntRange(min=1), default=2, show_default=True,
              help="Experiments run at the same time, each in its own process with an equal "
                   "share of the torch threads (1: one after the other).")
def demo(out: Path, work: Path, preset: str, experiment: str, bench: Path | None,
         jobs: int) -> None:
    """Run the whole pipeline of both papers' experiments and write a report.

    anysafe: collect → gt → hj → wm → proj → calibrate → value-cond, value-fixed.
    latent-cbf: collect → gt → demos → policy → rollouts → merge → wm → nominal →
    margin-classifier / margin-gp → value-nogp / value-gp → filters. Finished stages in WORK
    are reused; a change upstream re-runs the stages below it (docs/pipeline.md).
    """
    from latentshield.demo import EXPERIMENTS, DemoConfig, run_demo

    cfg = DemoConfig.preset_named(preset)
    experiments = tuple(EXPERIMENTS) if experiment in ("all", "both") else (experiment,)
    check_out(out, "latentshield.demo-report")
    check_out(work, "latentshield.demo-work")
    check_out(out, "latentshield.demo-report", claim=True)
    check_out(work, "latentshield.demo-work", claim=True)
    progress = _stage_bars()

    report = run_demo(out, work, cfg, experiments, progress=progress, bench=bench, jobs=jobs)
    _echo_json({"out": str(out), "wall_seconds": report["wall_seconds"],
                "stages": report["stages"]})


@main.command()
@click.argument("experiment", type=click.Choice(["latent-cbf", "anysafe", "both"]))
@click.option("--preset", type=click.Choice(["paper", "quick", "tiny"]), default="paper",
              show_default=True, help="paper: the papers' sizes (GPU); quick / tiny: as demo.")
@click.option("--device", default="cuda", show_default=True,
              help="torch device every training and evaluation stage runs on.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for the report (OUT/report) and the stages (OUT/work).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Simulation processes of the collection stages (default: the preset's).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--bench", type=click.Path(dir_okay=False, exists=True, path_type=Path),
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
    from latentshield.demo import EXPERIMENTS, DemoConfig, run_demo

    check_device(device)
    check_out(out, "latentshield.reproduce")
    overrides: dict = {"device": device, "seed": seed}
    if workers is not None:
        overrides["workers"] = workers
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise click.UsageError(f"--device {device}: CUDA is not available here; pass "
                                   "--device cpu (slow at the paper preset)")
    try:
        cfg = DemoConfig.preset_named(preset, **overrides)
    except (TypeError, ValueError) as err:
        raise click.UsageError(str(err)) from None
    experiments = tuple(EXPERIMENTS) if experiment == "both" else (experiment,)
    check_out(out, "latentshield.reproduce", claim=True)
    progress = _stage_bars()

    report = run_demo(out / "report", out / "work", cfg, experiments, progress=progress,
                      bench=bench, jobs=jobs)
    _echo_json({"out": str(out / "report"), "stages": report["stages"]})


@main.command("train-wm")
@click.option("--data", type=click.Path(file_okay=False, exists=True, path_type=Path),
              required=True, help="Episode store to train on.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Run folder to create (or to continue with --resume).")
@click.option("--preset", type=click.Choice(["tiny", "quick", "paper"]), default="quick",
              show_default=True, help="Model and schedule sizes.")
@click.option("--steps", type=click.IntRange(min=1), default=None,
              help="Override the preset's number of training steps.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None,
              help="Override the preset's batch size (per process under torchrun).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--device", default="cpu", show_default=True, help="torch device, e.g. cpu, cuda.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--tensorboard", is_flag=True,
              help="Also write TensorBoard scalars to OUT/tensorboard ([tb] extra).")
@click.option("--compile", "compile_", is_flag=True, help="torch.compile the CNN encoder/decoder.")
@click.option("--channels-last/--no-channels-last", default=None,
              help="channels-last convolutions (default: off; faster on GPU only).")
@click.option("--amp", is_flag=True,
              help="bfloat16 autocast (CUDA, or CPUs with AMX / AVX512-BF16).")
@click.option("--eval/--no-eval", "do_eval", default=True, show_default=True,
              help="Evaluate on held-out episodes afterwards (writes OUT/metrics.json).")
def train_wm(data: Path, out: Path, preset: str, steps: int | None, batch_size: int | None,
             seed: int, device: str, resume: bool, tensorboard: bool, compile_: bool,
             channels_last: bool | None, amp: bool, do_eval: bool) -> None:
    """Train a world model (RSSM) offline on an episode store.

    Under `torchrun --nproc_per_node K latentshield train-wm ...` it trains with
    DistributedDataParallel; only rank 0 writes.
    """
    from latentshield.checkpoint import CheckpointError
    from latentshield.data import EpisodeStore, StoreError
    from latentshield.worldmodels.registry import RUN_FORMAT
    from latentshield.worldmodels.rssm import RSSMConfig
    from latentshield.worldmodels.train import train_world_model

    check_device(device)
    check_out(out, RUN_FORMAT)
    try:
        store = EpisodeStore.open(data)
    except StoreError as err:
        raise click.ClickException(str(err)) from None
    overrides: dict = {"seed": seed, "proprio_dim": store.shape("proprio")[0],
                       "action_dim": store.shape("action")[0]}
    if preset == "tiny":
        overrides["image_size"] = store.image_size
    for key, value in (("steps", steps), ("batch_size", batch_size),
                       ("channels_last", channels_last)):
        if value is not None:
            overrides[key] = value
    if compile_:
        overrides["compile"] = True
    if amp:
        overrides["amp"] = True
    try:
        config = RSSMConfig.preset_named(preset, **overrides)
    except (TypeError, ValueError) as err:
        raise click.UsageError(str(err)) from None
    import os

    rank = int(os.environ.get("RANK", "0"))
    try:
        if rank == 0:
            done = 0
            from latentshield.worldmodels.registry import latest_checkpoint

            if resume and (ck := latest_checkpoint(out)) is not None:
                done = config.ae_pretrain_steps + int(ck.name.split("_")[1])
            with progress_bar(config.total_steps, "train-wm", "step") as bar:
                bar(done)
                train_world_model(data, out, config, resume=resume, device=device,
                                  progress=bar, tensorboard=tensorboard)
        else:
            train_world_model(data, out, config, resume=resume, device=device)
    except (StoreError, CheckpointError, FileExistsError, ValueError) as err:
        raise click.ClickException(str(err)) from None
    if rank != 0:
        return
    summary: dict = {"out": str(out), "steps": config.steps}
    if do_eval:
        summary["metrics"] = _evaluate_run(out, data, device)
    _echo_json(summary)


def _evaluate_run(run: Path, data: Path, device: str) -> dict:
    from latentshield.data import EpisodeStore
    from latentshield.worldmodels.evaluate import evaluate_world_model
    from latentshield.worldmodels.registry import load_world_model
    from latentshield.worldmodels.train import DataSplit

    model = load_world_model(run, device)
    store = EpisodeStore.open(data)
    split = DataSplit.of(len(store), model.config.holdout_fraction)
    metrics = evaluate_world_model(model, store, train_episodes=split.train,
                                   heldout_episodes=split.heldout, seed=model.config.seed,
                                   figure=run / "open_loop.png")
    (run / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


def _register_stage_commands() -> None:
    """Sub-commands defined beside their stage in `latentshield.commands`."""
    from latentshield.commands.filters import COMMANDS as filter_commands
    from latentshield.commands.margins import COMMANDS as margin_commands
    from latentshield.commands.policies import eval_policy, rollout_checkpoints_cmd, train_policy
    from latentshield.commands.reach import COMMANDS as reach_commands

    for command in (*margin_commands, train_policy, eval_policy, rollout_checkpoints_cmd,
                    *reach_commands, *filter_commands):
        main.add_command(command)


_register_stage_commands()


if __name__ == "__main__":  # pragma: no cover
    main()
