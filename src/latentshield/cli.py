"""The ``latentshield`` command line: one sub-command per pipeline stage.

The CLI is the only place that talks to the terminal: it turns the library's ``progress``
callbacks into tqdm bars and prints short JSON summaries of what it wrote.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import click

from latentshield import __version__


# ---------------------------------------------------------------- helpers
@contextlib.contextmanager
def progress_bar(total: int, desc: str, unit: str) -> Iterator[Callable[[int], None]]:
    """A tqdm bar on stderr exposed as the library's ``progress(n)`` callback."""
    from tqdm.auto import tqdm

    with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True) as bar:
        yield bar.update


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{what} must be {n} comma-separated numbers, got {text!r}")
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise click.BadParameter(f"{what} must be {n} finite comma-separated numbers, got {text!r}")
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


ENV_HELP = "Benchmark name, e.g. dubins-gap or dubins-anysafe."
CONSTRAINT_HELP = "Failure-disc centre 'x,y' for benchmarks with a constraint (dubins-anysafe)."


# ---------------------------------------------------------------- the group
@click.group(context_settings={"help_option_names": ["-h", "--help"]})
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

    spec = _spec(env_name, _env_overrides(size, constraint))
    s = np.array(_floats(state, 3, "--state"))
    goal = None
    if spec.has_goal:
        gy = float(np.mean(spec.goal_y_range)) if goal_y is None else goal_y
        goal = np.array([spec.goal_x, gy])
    image = render_frame(spec, s, goal)
    out.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(out, image)
    _echo_json({"out": str(out), "shape": list(image.shape), "env": spec.name})


if __name__ == "__main__":  # pragma: no cover
    main()
