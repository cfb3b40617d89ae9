"""CLI command of the ground-truth stage: ``gt``, a benchmark's safety value on a grid
(`latentshield.groundtruth.solve`, the spec's `Benchmark.solve`); writes OUT/value.npz,
OUT/metrics.json and OUT/value_slices.png."""

from __future__ import annotations

import json
from pathlib import Path

import click

from latentshield.commands import common

__all__ = ["COMMANDS", "gt"]

GROUND_TRUTH = "latentshield.ground-truth"


@click.command()
@common.env_option
@common.constraint_option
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
@common.device_option
@click.option("--out", type=common.OUT_DIR, required=True,
              help="Folder for value.npz, metrics.json and value_slices.png.")
def gt(env_name: str, constraint: str | None, n: int, n_theta: int | None, gamma: float,
       n_actions: int, tol: float, max_iters: int, device: str, out: Path) -> None:
    """Solve a benchmark's ground-truth safety value function on a grid."""
    from latentshield import benchmarks
    from latentshield.eval.plots import plot_value_slices
    from latentshield.groundtruth import solve

    common.check_device(device)
    common.check_constraint(env_name, constraint)
    common.check_out(out, GROUND_TRUTH)
    spec = common.benchmark_spec(env_name, common.env_overrides(None, constraint))
    with common.usage_errors(ValueError), \
            common.progress_bar(None, "value iteration", "sweep") as progress:
        vf = solve(spec, n=n, n_theta=n_theta, gamma=gamma, n_actions=n_actions, tol=tol,
                   max_iters=max_iters, device=device, progress=progress)
    common.check_out(out, GROUND_TRUTH, claim=True)
    vf.save(out)
    metrics = vf.metrics()
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    grid = vf.grid
    plot_value_slices(grid.x.numpy(), grid.y.numpy(), grid.theta.numpy(), vf.V.cpu().numpy(),
                      out / "value_slices.png", title=f"ground truth {spec.name}, γ = {gamma}",
                      circles=list(benchmarks.get(spec).failure_discs(spec)))
    common.echo_json({"out": str(out), **metrics})


COMMANDS = (gt,)
