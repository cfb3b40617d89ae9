"""What every ``latentshield`` command shares: the terminal, the parsers, the guards that refuse
bad arguments before any work starts, the mapping of the library's errors to click errors, and
the option sets several commands declare alike.

The CLI is the only place that talks to the terminal: `progress_bar` turns the library's
``progress(n)`` callbacks into tqdm bars on stderr and `echo_json` prints a command's short JSON
summary on stdout. Heavy modules (torch, tqdm, matplotlib, the library's stages) are imported
inside the functions, so that ``latentshield --help`` stays fast.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import json
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import click

F = TypeVar("F", bound=Callable)

# ---------------------------------------------------------------- option sets
RUN_DIR = click.Path(file_okay=False, exists=True, path_type=Path)
OUT_DIR = click.Path(file_okay=False, path_type=Path)
OUT_FILE = click.Path(dir_okay=False, path_type=Path)

ENV_HELP = "Benchmark name, e.g. dubins-gap, dubins-anysafe or pusht-keepout."
CONSTRAINT_HELP = ("Failure-disc centre 'x,y' for benchmarks with a constraint (dubins-anysafe; "
                   "pusht-anysafe, in px).")
DEVICE_HELP = "torch device, e.g. cpu, cuda."

env_option = click.option("--env", "env_name", required=True, help=ENV_HELP)
wm_option = click.option("--wm", "wm_run", type=RUN_DIR, required=True,
                         help="World-model run folder.")
constraint_option = click.option("--constraint", default=None, help=CONSTRAINT_HELP)
device_option = click.option("--device", default="cpu", show_default=True, help=DEVICE_HELP)
max_steps_option = click.option(
    "--max-steps", type=click.IntRange(min=1), default=None,
    help="Steps after which an episode is truncated (default: the spec's).")
steps_option = click.option("--steps", type=click.IntRange(min=1), default=None,
                            help="Override the preset's number of training steps.")
overwrite_option = click.option("--overwrite", is_flag=True,
                                help="Replace an existing store at --out.")
batch_option = click.option(
    "--batch", type=click.IntRange(min=1), default=1, show_default=True,
    help="Episodes stepped together, the policy acting for all of them at once (a diffusion "
         "policy: on PushT a chunk costs 5 ms an episode in a batch of 50, 73 ms alone); equal "
         "to one at a time up to float rounding.")


def option_set(*options: Callable[[F], F]) -> Callable[[F], F]:
    """One decorator for several click options, listed in the order ``--help`` shows them."""
    def decorate(command: F) -> F:
        for option in reversed(options):
            command = option(command)
        return command

    return decorate


def training_options(data_help: str, batch_size_help: str) -> Callable[[F], F]:
    """The options the training commands of a run from an episode store open with: ``--data``,
    ``--out`` (a run folder, or one to continue with ``--resume``), ``--preset``, ``--steps``,
    ``--batch-size``."""
    return option_set(
        click.option("--data", type=RUN_DIR, required=True, help=data_help),
        click.option("--out", type=OUT_DIR, required=True,
                     help="Run folder to create (or to continue with --resume)."),
        click.option("--preset", type=click.Choice(["tiny", "quick", "paper"]),
                     default="quick", show_default=True, help="Model and schedule sizes."),
        steps_option,
        click.option("--batch-size", type=click.IntRange(min=1), default=None,
                     help=batch_size_help),
    )


def seed_option(default: int = 0, help: str | None = None):
    """``--seed``: a non-negative integer, its default shown."""
    return click.option("--seed", type=click.IntRange(min=0), default=default,
                        show_default=True, help=help)


wandb_option = click.option(
    "--wandb", "wandb_project", metavar="PROJECT", default=None,
    help="Also log the scalars and figures to the W&B project PROJECT ([wandb] extra; "
         "WANDB_MODE=offline for no network). A run continued with --resume continues its "
         "W&B run (the id in OUT/wandb_run.json).")

# ``--seed``, ``--device``, ``--resume``, ``--tensorboard`` and ``--wandb`` of a training command.
training_run_options = option_set(
    seed_option(),
    device_option,
    click.option("--resume", is_flag=True,
                 help="Continue the run in --out from its last checkpoint."),
    click.option("--tensorboard", is_flag=True,
                 help="Also write TensorBoard scalars to OUT/tensorboard ([tb] extra)."),
    wandb_option,
)


@contextlib.contextmanager
def wandb_logger(project: str | None, out: Path, command: str, config, *,
                 resume: bool = False, **inputs: object) -> Iterator[list]:
    """``[WandbLogger]`` for ``--wandb PROJECT`` (none, and no wandb import, without it): the
    extra loggers of a training command, finished when the block ends (failed if it raised).
    The W&B config is the run's config plus the command, the run folder and `inputs`."""
    if project is None:
        yield []
        return
    from latentshield.logger import WandbLogger

    record = {"command": command, "run_dir": str(out.resolve()),
              **{k: str(v) if isinstance(v, Path) else v for k, v in inputs.items()},
              **config.to_dict()}
    try:
        logger = WandbLogger(project, out, config=record, resume=resume)
    except ImportError as err:
        raise click.ClickException(str(err)) from None
    except ValueError as err:
        raise click.BadParameter(str(err), param_hint="--wandb") from None
    failed = True
    try:
        yield [logger]
        failed = False
    finally:
        logger.close(failed=failed)


def log_figure(loggers: list, step: int, key: str, path: Path) -> None:
    """The figure `path` (if written) to the `wandb_logger` loggers."""
    if path.is_file():
        for logger in loggers:
            logger.log_image(step, key, path)


# ---------------------------------------------------------------- the terminal
@contextlib.contextmanager
def progress_bar(total: int | None, desc: str, unit: str) -> Iterator[Callable[[int], None]]:
    """A tqdm bar on stderr exposed as the library's ``progress(n)`` callback."""
    from tqdm.auto import tqdm

    with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True) as bar:
        yield bar.update


def echo_json(obj: dict) -> None:
    """A command's summary on stdout: indented JSON with sorted keys."""
    click.echo(json.dumps(obj, indent=2, sort_keys=True))


# ---------------------------------------------------------------- parsers
def split_list(text: str) -> list[str]:
    """The non-empty, stripped items of a comma-separated list."""
    return [part.strip() for part in text.split(",") if part.strip()]


def parse_floats(text: str, n: int, what: str) -> tuple[float, ...]:
    """`n` finite comma-separated numbers, or a bad parameter named `what`."""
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


def given(**values: object) -> dict:
    """The `values` that are not None: the options a command passes on as overrides."""
    return {k: v for k, v in values.items() if v is not None}


def env_overrides(size: int | None, constraint: str | None) -> dict:
    """Spec overrides from ``--size`` and ``--constraint`` (those given)."""
    overrides = given(image_size=size)
    if constraint is not None:
        overrides["constraint"] = parse_floats(constraint, 2, "--constraint")
    return overrides


def benchmark_spec(env: str, overrides: dict):
    """`benchmarks.spec(env, **overrides)`, an unknown name a bad ``--env``, a bad override a
    usage error."""
    from latentshield import benchmarks

    try:
        return benchmarks.spec(env, **overrides)
    except KeyError as err:
        raise click.BadParameter(str(err.args[0]), param_hint="--env") from None
    except (TypeError, ValueError) as err:
        raise click.UsageError(str(err)) from None


# ---------------------------------------------------------------- guards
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
            raise click.BadParameter(f"{device}: this machine has {torch.cuda.device_count()} "
                                     "CUDA device(s)", param_hint=param_hint)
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


def check_constraint(env: str, constraint: str | None) -> None:
    """Refuse --constraint for a benchmark without a run-time constraint (dubins-gap)."""
    if constraint is None:
        return
    from latentshield import benchmarks

    default = benchmark_spec(env, {})
    if benchmarks.get(default).constraint_centre(default) is None:
        raise click.BadParameter(f"{env} has no run-time constraint (dubins-anysafe and "
                                 "pusht-anysafe have one); leave --constraint out",
                                 param_hint="--constraint")


# ---------------------------------------------------------------- errors
def error_message(err: Exception) -> str:
    """What an error says: a KeyError's message rather than its repr (``'…'`` in quotes)."""
    return str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)


def maps_errors(*also: type[Exception], key_hint: str | None = None) -> Callable[[F], F]:
    """Decorator of a command's callback: the library's expected errors become click errors
    with their message and no traceback.

    Every `ValueError` (the library's own errors subclass it: `StoreError`, `CheckpointError`,
    `UpstreamMismatchError`, `OutputError`, `FilterInputError`, `DataMismatchError`, …) and
    `FileExistsError`, and the types in `also` (e.g. `TypeError`, `KeyError`, `RuntimeError`),
    become `click.ClickException` (exit 1). With `key_hint`, a `KeyError` (a name no registry
    knows) is a bad value of that option instead (`click.BadParameter`, exit 2). Click's own
    errors pass through, so a guard inside the command keeps its message.
    """
    expected = (ValueError, FileExistsError, *also)

    def decorate(command: F) -> F:
        @functools.wraps(command)
        def run(*args, **kwargs):
            try:
                return command(*args, **kwargs)
            except KeyError as err:
                if key_hint is not None:
                    raise click.BadParameter(error_message(err), param_hint=key_hint) from None
                if KeyError not in also:
                    raise
                raise click.ClickException(error_message(err)) from None
            except expected as err:
                raise click.ClickException(error_message(err)) from None

        return run  # type: ignore[return-value]

    return decorate


@contextlib.contextmanager
def usage_errors(*types: type[Exception]) -> Iterator[None]:
    """A bad argument found by the library as a usage error (exit 2): the errors of `types`
    (default `TypeError` and `ValueError`, what a preset with bad overrides raises)."""
    caught = types or (TypeError, ValueError)
    try:
        yield
    except caught as err:
        raise click.UsageError(str(err)) from None


_READ_ONLY_ERRNOS = (errno.EACCES, errno.EPERM, errno.EROFS)


class MainGroup(click.Group):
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
