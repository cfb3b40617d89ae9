"""CLI commands of the filters stage: ``eval-filter`` and ``bench-filter``.

Registered on the ``latentshield`` group in ``latentshield.cli``.

* ``eval-filter``: closed-loop episodes of the true simulator with a nominal policy filtered by
  each requested filter (`latentshield.filters.evaluate`); writes OUT/metrics.json,
  OUT/trajectories.png and OUT/episode.gif.
* ``bench-filter``: sampled-CBF latency against the number of action samples
  (`latentshield.filters.bench`); writes a JSON file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import click

from latentshield.commands import common

if TYPE_CHECKING:
    from latentshield.filters.results import FilterRow

__all__ = ["COMMANDS", "bench_filter_command", "eval_filter_command"]

FILTER_EVAL = "latentshield.filter-eval"


def _filter_names(text: str) -> list[str]:
    from latentshield.filters.evaluate import FILTER_NAMES

    names = common.split_list(text)
    if not names:
        raise click.BadParameter("give at least one filter", param_hint="--filters")
    for name in names:
        if name not in FILTER_NAMES:
            raise click.BadParameter(f"unknown filter {name!r}; valid filters are "
                                     f"{', '.join(FILTER_NAMES)}", param_hint="--filters")
    if len(set(names)) != len(names):
        raise click.BadParameter(f"filters must be distinct, got {text!r}", param_hint="--filters")
    return names


def _alphas(text: str) -> tuple[float, ...]:
    from latentshield.filters.evaluate import parse_alphas

    try:
        values = [float(v) for v in common.split_list(text)]
    except ValueError:
        raise click.BadParameter(f"must be comma-separated numbers, got {text!r}",
                                 param_hint="--alphas") from None
    try:
        return parse_alphas(values)
    except ValueError as err:
        raise click.BadParameter(str(err), param_hint="--alphas") from None


def _eps(value: float, hint: str) -> float:
    from latentshield.filters.admissibility import check_eps

    try:
        return check_eps(value)
    except ValueError as err:
        raise click.BadParameter(str(err), param_hint=hint) from None


def _ints(text: str, hint: str) -> list[int]:
    try:
        values = [int(v) for v in common.split_list(text)]
    except ValueError:
        raise click.BadParameter(f"must be comma-separated integers, got {text!r}",
                                 param_hint=hint) from None
    if not values or min(values) < 1:
        raise click.BadParameter(f"must be positive integers, got {text!r}", param_hint=hint)
    return values


def _gif_row(rows: Sequence[FilterRow]) -> FilterRow:
    """The `FilterRow` the GIF shows: the learned value's first CBF row (the rows with an α),
    else its least-restrictive row, else the first row."""
    learned = [r for r in rows if r.value is None]
    return next((r for r in learned if r.alpha is not None),
                next((r for r in learned if r.kind == "least_restrictive"), rows[0]))


@click.command("eval-filter")
@click.option("--env", "env_name", default="dubins-gap", show_default=True,
              help="Benchmark name; must be the one the value run was trained on.")
@click.option("--value", "value_path", type=click.Path(path_type=Path), required=True,
              help="Value run folder (train-value): world model, margin, critic, actor.")
@click.option("--policy", default="mppi", show_default=True,
              help="Nominal policy: mppi, random, a trained diffusion policy's run folder, or "
                   "lerobot:MODULE:FACTORY (a LeRobot-style policy, or a LeRobotNominal, "
                   "returned by FACTORY() from a module on sys.path or a .py file).")
@click.option("--filters", "filter_list", default="none,lr,cbf", show_default=True,
              help="Comma-separated rows: none, lr (least-restrictive), cbf (model-free sampled "
                   "CBF, one row per alpha), cbf_mb (model-based sampled CBF, per alpha).")
@click.option("--alphas", "alpha_list", default="0.7,0.85,0.95", show_default=True,
              help="Comma-separated CBF rates α in [0, 1] (0: the plain test Q ≥ ε).")
@click.option("--eps", type=float, default=0.1, show_default=True,
              help="ε of the least-restrictive test Q ≥ ε and of the CBF test.")
@click.option("--episodes", type=click.IntRange(min=1), default=100, show_default=True,
              help="Episodes per filter row (the same starts for every row).")
@common.seed_option(1000, help="Episode seeds as in collect / eval-policy (default as "
                                "eval-policy's, not the demonstrations' 0).")
@common.max_steps_option
@click.option("--ood", is_flag=True,
              help="Start anywhere in the state space instead of the policy's start box.")
@click.option("--precision", type=click.Choice(["float32", "bfloat16"]), default="float32",
              show_default=True,
              help="bfloat16: model-free CBF through a bf16 split critic confirmed in float32 "
                   "near the threshold; model-based under bf16 autocast.")
@common.device_option
@click.option("--out", type=common.OUT_DIR, required=True,
              help="Folder for metrics.json, trajectories.png and episode.gif.")
@click.option("--gif/--no-gif", default=True, show_default=True, help="Write OUT/episode.gif.")
@click.option("--oracle", is_flag=True,
              help="Add oracle rows: the same filters, sampler and α scored with the ground "
                   "truth at the true state (rows oracle_<row>_eps<ε>, ε in metres).")
@click.option("--oracle-eps", "oracle_eps_list", default=None,
              help="Comma-separated ε (metres) of the oracle rows [default: --eps and 0.05].")
@click.option("--oracle-grid", type=click.IntRange(min=5), default=61, show_default=True,
              help="Grid points per axis of the oracle's ground-truth solve (and, for a "
                   "conditioned value, of the solve that checks the starts).")
@click.option("--calibration", "calibrations", multiple=True,
              type=click.Path(exists=True, path_type=Path),
              help="Conditioned value (dubins-anysafe): a `calibrate` output folder (or its "
                   "metrics.json, or the demo's calibrate folder); repeat for each radius.")
@click.option("--deltas", "delta_list", default=None,
              help="Conditioned value: radius:δ pairs, e.g. 0.3:-0.90,0.4:-0.85,0.5:-0.77.")
@click.option("--constraints", "n_constraints", type=click.IntRange(min=1), default=10,
              show_default=True,
              help="Conditioned value: constraint images drawn from dataset frames.")
@click.option("--margin", "cc_margin", type=float, default=0.1, show_default=True,
              help="Conditioned value: the run-time addition to δ of anysafe eq. 8.")
@click.option("--fallback", type=click.Choice(["actor", "best", "lookahead"]), default="actor",
              show_default=True,
              help="Conditioned value: what replaces a refused nominal: the safety actor "
                   "(anysafe's), the best one-step score of a 25-point action grid and the "
                   "actor's action, or those held for --horizon imagined steps and scored by "
                   "their worst margin and terminal value.")
@click.option("--horizon", type=click.IntRange(min=1), default=16, show_default=True,
              help="Conditioned value: imagined steps of --fallback lookahead.")
@click.option("--commit", type=click.FloatRange(min=0), default=None,
              help="Conditioned value, --fallback best|lookahead: keep the previous step's "
                   "fallback while it scores within COMMIT of the best (default: off).")
@click.option("--fallback-rule", "rule", type=click.Choice(["best", "nearest"]), default="best",
              show_default=True,
              help="Conditioned value, --fallback best|lookahead: the best-scoring sample "
                   "replaces a refused nominal, or the one nearest the nominal among those "
                   "scoring above the filter's threshold.")
@click.option("--hysteresis", type=click.FloatRange(min=0), default=None,
              help="Conditioned value: after a refused step the nominal must score "
                   "HYSTERESIS above the threshold to be kept again (default: off).")
@click.option("--switch", type=click.Choice(["value", "backup"]), default="value",
              show_default=True,
              help="Conditioned value: what judges the nominal: the imagined value of its "
                   "successor (anysafe eq. 8), or whether one of 25 grid actions held for "
                   "--horizon imagined steps after it still clears the threshold.")
@click.option("--sampler", type=click.Choice(["default", "local"]), default="default",
              show_default=True,
              help="Sampled-CBF candidates: default (a grid over the action box: 27 for 1-D, "
                   "963 for 2-D actions) or local (dense around the nominal: the nominal, the "
                   "safe action, 8 points between them, 5 radii x 16 directions).")
@common.batch_option
@common.maps_errors(TypeError, KeyError)
def eval_filter_command(env_name: str, value_path: Path, policy: str, filter_list: str,
                        alpha_list: str, eps: float, episodes: int, seed: int,
                        max_steps: int | None, ood: bool, precision: str, device: str,
                        out: Path, gif: bool, oracle: bool, oracle_eps_list: str | None,
                        oracle_grid: int, calibrations: tuple[Path, ...],
                        delta_list: str | None, n_constraints: int, cc_margin: float,
                        fallback: str, horizon: int, commit: float | None, rule: str,
                        hysteresis: float | None, switch: str, sampler: str, batch: int) -> None:
    """Evaluate safety filters in closed loop on the true simulator.

    A constraint-conditioned value run (dubins-anysafe) is evaluated with anysafe's eq. 8
    filter instead: per calibrated radius (--calibration / --deltas), episodes from
    ground-truth-safe starts with a goal behind the constraint, a goal-seeking nominal and one
    of --constraints dataset images per episode (`filters.evaluate_constraints`).

    Writes OUT/metrics.json (every row's metrics, task success first), OUT/table.md (the
    closed-loop table; each latent row's ratio to its oracle row with --oracle),
    OUT/trajectories.png and OUT/episode.gif."""
    names = _filter_names(filter_list)
    alphas = _alphas(alpha_list) if any(n.startswith("cbf") for n in names) else ()
    _eps(eps, "--eps")
    oracle_eps: list[float] = []
    if oracle_eps_list is not None and not oracle:
        raise click.BadParameter("needs --oracle", param_hint="--oracle-eps")
    if oracle:
        if not any(n != "none" for n in names):
            raise click.BadParameter("--oracle needs a filter row besides none",
                                     param_hint="--filters")
        try:
            oracle_eps = ([float(v) for v in common.split_list(oracle_eps_list)]
                          if oracle_eps_list is not None else [eps, 0.05])
        except ValueError:
            raise click.BadParameter(f"must be comma-separated numbers, got "
                                     f"{oracle_eps_list!r}", param_hint="--oracle-eps") from None
        if not oracle_eps:
            raise click.BadParameter("give finite numbers", param_hint="--oracle-eps")
        for v in oracle_eps:
            _eps(v, "--oracle-eps")
        oracle_eps = list(dict.fromkeys(oracle_eps))
    if not value_path.exists():
        raise click.BadParameter(f"value run {str(value_path)!r} does not exist",
                                 param_hint="--value")
    from latentshield.benchmarks import registry
    from latentshield.reach.run import load_value_run, read_value_config

    if env_name not in registry.names():
        raise click.BadParameter(f"unknown benchmark {env_name!r}; valid names are "
                                 f"{registry.names()}", param_hint="--env")
    try:
        record = read_value_config(value_path)
    except (FileExistsError, TypeError, ValueError, KeyError) as err:
        raise click.ClickException(f"--value: {common.error_message(err)}") from None
    trained_on = (record.get("spec") or {}).get("name")
    if trained_on is not None and trained_on != env_name:
        raise click.BadParameter(f"the value run {str(value_path)!r} was trained on "
                                 f"{trained_on!r}, not {env_name!r}", param_hint="--env")
    common.check_device(device)
    common.check_out(out, FILTER_EVAL)
    if record.get("conditioned"):
        if oracle:
            raise click.BadParameter("oracle rows exist for fixed-constraint values only",
                                     param_hint="--oracle")
        _eval_constraint_filter(value_path, _deltas(calibrations, delta_list, record),
                                episodes, seed, max_steps, device, out, n_constraints,
                                cc_margin, oracle_grid, fallback, horizon, commit, rule,
                                hysteresis, switch, batch)
        return
    for name, given in (("--commit", commit is not None), ("--fallback-rule", rule != "best"),
                        ("--hysteresis", hysteresis is not None), ("--switch", switch != "value")):
        if given:
            raise click.BadParameter("chooses the fallback of a constraint-conditioned "
                                     "value's filter; this value run is not conditioned",
                                     param_hint=name)
    if calibrations or delta_list is not None:
        raise click.BadParameter(f"the value run {str(value_path)!r} is not "
                                 "constraint-conditioned", param_hint="--calibration/--deltas")

    from latentshield.eval.trajectories import plot_filter_trajectories, write_filter_gif
    from latentshield.filters.evaluate import evaluate_filters, make_sampler, standard_filters
    from latentshield.policies.diffusion import ood_start

    run = load_value_run(value_path, device)
    rows = standard_filters(run, names, alphas=alphas, eps=eps, precision=precision,
                            sampler=make_sampler(sampler, int(run.world_model.action_dim)))
    oracle_info = None
    if oracle:
        from latentshield.filters.evaluate import evaluation_spec
        from latentshield.filters.oracle import oracle_rows, solve_oracle

        spec, _ = evaluation_spec(env_name, run)
        truth = solve_oracle(spec, gamma=float(run.config.gamma), grid=oracle_grid, device=device)
        rows.update(oracle_rows(truth, spec, [n for n in names if n != "none"],
                                alphas=alphas, eps_values=oracle_eps))
        oracle_info = {"eps": oracle_eps, "grid": oracle_grid,
                       "gamma": float(run.config.gamma), "eps_units": "metres"}
    overrides = ood_start(env_name) if ood else None
    with common.progress_bar(episodes * len(rows), "eval-filter", "episode") as bar:
        results = evaluate_filters(env_name, run, policy, rows, episodes, seed,
                                   max_steps=max_steps, progress=bar,
                                   env_overrides=overrides, device=device, batch=batch)

    from latentshield.filters.results import ORACLE
    from latentshield.filters.table import add_oracle_ratios, closed_loop_table

    common.check_out(out, FILTER_EVAL, claim=True)
    filters = add_oracle_ratios(results.metrics, eps) if oracle else results.metrics
    table_rows = [{"row": row.name, "eps": row.eps if row.value == ORACLE else
                   None if row.kind == "none" else eps, **filters[row.name]}
                  for row in results.rows]
    record = results.to_dict()
    metrics = {
        "filters": filters, "oracle": oracle_info, "value_run": str(value_path), "policy": policy,
        "episodes": results.episodes,
        "config": {"env": env_name, "filters": names, "rows": list(rows), "alphas": list(alphas),
                   "eps": eps, "episodes": episodes, "seed": seed,
                   "max_steps": results.max_steps, "ood": ood, "precision": precision,
                   "device": device, "env_overrides": record["env_overrides"],
                   "action_scale": results.action_scale, "spec": record["spec"]}}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    (out / "table.md").write_text(closed_loop_table(table_rows))
    plot_filter_trajectories(results.spec, results, out / "trajectories.png",
                             title=f"{env_name}, nominal {policy}, ε = {eps:g}")
    files = {"metrics": str(out / "metrics.json"), "table": str(out / "table.md"),
             "trajectories": str(out / "trajectories.png")}
    if gif:
        row = _gif_row(results.rows).name
        ep = results.trajectories[row][0]
        write_filter_gif(ep["states"], results.spec, out / "episode.gif",
                         goal=ep["goal"], intervened=ep["intervened"], failure=ep["failure"],
                         title=row)
        files["gif"] = str(out / "episode.gif")
    keys = ("safe_goal_rate", "safe_goal_ci", "safety_rate", "goal_rate", "override_mean",
            "intervention_rate", "min_margin_mean", "oracle_ratio", "latency_ms")
    summary = {name: {k: m[k] for k in keys if k in m} for name, m in filters.items()}
    common.echo_json({"out": str(out), "files": files, "filters": summary})


def _check_calibration(data: dict, source: Path, record: dict | None) -> None:
    """Refuse a calibration of another projector or world model than the value run's.

    A calibration records the digests of the projector and world-model runs it calibrated
    (``projector_digest``, ``world_model_digest``); they must be those the value run `record`
    was trained with. A calibration without digests (written before they were recorded) warns.
    """
    import warnings

    from latentshield.provenance import ProvenanceWarning, recorded_digest

    if record is None:
        return
    for key, entry, what in (("projector_digest", record.get("margin"), "projector"),
                             ("world_model_digest", record.get("world_model"), "world-model")):
        theirs, ours = data.get(key), recorded_digest(entry)
        if theirs is None or ours is None:
            warnings.warn(f"calibration {source} or its value run records no {what} digest, so "
                          f"it cannot be checked that δ was calibrated for this {what}",
                          ProvenanceWarning, stacklevel=2)
        elif theirs != ours:
            raise click.BadParameter(
                f"{source} calibrated the {what} run with digest {theirs[:12]}…, but the value "
                f"run was trained with the {what} run {entry.get('run')} (digest "
                f"{ours[:12]}…): its δ belongs to another {what}", param_hint="--calibration")


def _deltas(calibrations: tuple[Path, ...], text: str | None,
            record: dict | None = None) -> dict[float, float]:
    """radius → δ from `calibrate` outputs and/or ``r:δ`` pairs (later ones win); each
    calibration is checked against the value run's `record` (`_check_calibration`)."""
    out: dict[float, float] = {}
    for path in calibrations:
        folder = path if path.is_dir() else path.parent
        demo, single = folder / "calibration.json", folder / "metrics.json"
        source = path if path.is_file() else (demo if demo.is_file() else single)
        try:
            data = json.loads(source.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise click.BadParameter(f"{source}: not a calibration ({err})",
                                     param_hint="--calibration") from None
        rows = data.get("rows", [data]) if isinstance(data, dict) else []
        found = [(float(r["radius"]), float(r["delta"])) for r in rows
                 if isinstance(r, dict) and "radius" in r and "delta" in r]
        if not found:
            raise click.BadParameter(f"{source} holds no calibrated radius and δ",
                                     param_hint="--calibration")
        _check_calibration(data, source, record)
        out.update(found)
    for part in common.split_list(text or ""):
        try:
            r, d = (float(v) for v in part.split(":"))
        except ValueError:
            raise click.BadParameter(f"expected radius:δ pairs, got {part!r}",
                                     param_hint="--deltas") from None
        if not (math.isfinite(r) and r > 0 and math.isfinite(d)):
            raise click.BadParameter(f"radius must be > 0 and δ finite, got {part!r}",
                                     param_hint="--deltas")
        out[r] = d
    if not out:
        raise click.BadParameter("a conditioned value run needs the calibrated δ of each "
                                 "radius", param_hint="--calibration/--deltas")
    return dict(sorted(out.items()))


def _eval_constraint_filter(value_path: Path, deltas: dict[float, float], episodes: int,
                            seed: int, max_steps: int | None, device: str, out: Path,
                            n_constraints: int, margin: float, grid: int, fallback: str,
                            horizon: int, commit: float | None, rule: str,
                            hysteresis: float | None, switch: str, batch: int) -> None:
    from latentshield.filters.evaluate_constraints import evaluate_constraint_filter
    from latentshield.reach.run import load_value_run

    if not math.isfinite(margin):
        raise click.BadParameter(f"must be finite, got {margin}", param_hint="--margin")
    run = load_value_run(value_path, device)
    with common.progress_bar(episodes * (len(deltas) + 1), "eval-filter", "episode") as bar:
        result = evaluate_constraint_filter(run, n_constraints, deltas, episodes, seed,
                                            margin=margin, max_steps=max_steps, gt_grid=grid,
                                            fallback=fallback, horizon=horizon, commit=commit,
                                            rule=rule, hysteresis=hysteresis, switch=switch,
                                            batch=batch, progress=bar)
    common.check_out(out, FILTER_EVAL, claim=True)
    result = {**result, "value_run": str(value_path)}
    (out / "metrics.json").write_text(json.dumps(result, indent=2, sort_keys=True))
    keys = ("kept_rate", "kept_ci95", "mean_min_distance", "goal_rate", "override_mean",
            "intervention_rate")
    summary = {r: {"filter": {k: row["filter"].get(k) for k in keys},
                   "none": {k: row["none"].get(k) for k in keys}}
               for r, row in result["rows"].items()}
    common.echo_json({"out": str(out), "files": {"metrics": str(out / "metrics.json")},
                      "deltas": result["deltas"], "thresholds": result["thresholds"],
                      "rows": summary})


@click.command("bench-filter")
@click.option("--samples", "sample_list", default="10,30,50,3800,7600", show_default=True,
              help="Comma-separated sample counts (multiples of 19 use the Table 10 sampler).")
@click.option("--action-dim", type=click.IntRange(min=1), default=7, show_default=True)
@click.option("--device", default="cpu", show_default=True, help="cpu or cuda.")
@click.option("--precision", type=click.Choice(["float32", "bfloat16", "both"]),
              default="both", show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=15, show_default=True,
              help="Timed filter calls per cell.")
@click.option("--warmup", type=click.IntRange(min=0), default=3, show_default=True)
@click.option("--kinds", "kind_list", default="model_free,model_based", show_default=True,
              help="Comma-separated: model_free, model_based.")
@click.option("--chunk", type=click.IntRange(min=1), default=1024, show_default=True,
              help="Model-based imagination chunk size.")
@click.option("--band", type=click.FloatRange(min=0), default=0.02, show_default=True,
              help="Float32 re-check band of the bf16 split critic (0: pure bf16 decisions).")
@click.option("--compile", "compile_", is_flag=True,
              help="torch.compile the bf16 split critic (compiles in the warm-up calls).")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="torch CPU threads (default: torch's).")
@common.seed_option()
@click.option("--feature-dim", type=click.IntRange(min=2), default=544, hidden=True)
@click.option("--hidden", "hidden_list", default="512,512,512", hidden=True)
@click.option("--out", type=common.OUT_FILE, required=True, help="JSON file to write.")
@common.maps_errors(RuntimeError)
def bench_filter_command(sample_list: str, action_dim: int, device: str, precision: str,
                         repeats: int, warmup: int, kind_list: str, chunk: int, band: float,
                         compile_: bool, threads: int | None, seed: int, feature_dim: int,
                         hidden_list: str, out: Path) -> None:
    """Time sampled-CBF filter calls against the number of action samples."""
    common.check_file_out(out)
    samples = _ints(sample_list, "--samples")
    hidden = _ints(hidden_list, "--hidden")
    kinds = common.split_list(kind_list)
    import torch

    from latentshield.filters.bench import KINDS, bench_filter, n_cells

    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise click.BadParameter(f"kinds must be among {', '.join(KINDS)}, got {kind_list!r}",
                                 param_hint="--kinds")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise click.BadParameter("CUDA is not available here", param_hint="--device")
    if threads is not None:
        torch.set_num_threads(threads)
    cells = n_cells(len(samples), precision, kinds)
    with common.progress_bar(cells, "bench-filter", "cell") as bar:
        result = bench_filter(samples, action_dim, device, precision, repeats,
                              warmup=warmup, chunk_size=chunk, kinds=kinds,
                              feature_dim=feature_dim, hidden=hidden, seed=seed,
                              band=band, compile=compile_, progress=bar)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    keys = ("kind", "critic", "samples", "precision", "median_ms", "p95_ms")
    common.echo_json({"out": str(out), "device": result["device"], "threads": result["threads"],
                      "rows": [{k: r[k] for k in keys} for r in result["rows"]]})


COMMANDS = (eval_filter_command, bench_filter_command)
