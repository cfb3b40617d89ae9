"""The closed-loop stages (the latent-cbf filters table, anysafe eq. 8) and the filter-latency
bench; the filters stage's row plan."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from latentshield.demo.config import DemoConfig
from latentshield.demo.stages.data import filter_batch
from latentshield.demo.stages.training import calibrated_delta
from latentshield.filters.results import ORACLE, FilterEvaluation, FilterRow
from latentshield.serialize import jsonable as _jsonable


def closed_loop_stage(cfg: DemoConfig, value_run: Path, calibration: Path,
                      progress: Callable[[int], None], policy_run: Path | None = None,
                      truth: bool = True) -> Callable[[Path], dict[str, Any]]:
    """anysafe eq. 8 in closed loop (`evaluate_constraint_filter`): the conditioned value's
    filter with the calibrated δ of every radius, constraint images from dataset frames (the
    frames nearest `cfg.closed_loop_zones` when it names positions, else
    `cfg.closed_loop_constraints` spread ones), a nominal that drives through the constraint:
    the diffusion policy `policy_run`, or the Dubins car's goal-seeking one. `truth`: the
    benchmark has a ground truth to check the starts with (grid `cfg.grid`)."""
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.filters.evaluate_constraints import (
            constraints_at,
            evaluate_constraint_filter,
        )
        from latentshield.policies.diffusion import load_diffusion_policy
        from latentshield.reach.run import load_value_run

        deltas = {r: calibrated_delta(calibration, r) for r in cfg.calib_radii}
        missing = [r for r, d in deltas.items() if d is None]
        if missing:
            raise ValueError(f"no calibrated δ at radius {missing}; see {calibration}")
        vr = load_value_run(value_run, cfg.device)
        constraints: Any = cfg.closed_loop_constraints
        if cfg.closed_loop_zones:
            constraints = constraints_at(vr, cfg.closed_loop_zones, tolerance=cfg.zone_near)
        policy = (None if policy_run is None else
                  load_diffusion_policy(policy_run, device=cfg.device, seed=cfg.seed))
        result = evaluate_constraint_filter(
            vr, constraints, deltas, cfg.closed_loop_episodes, cfg.seed,
            margin=cfg.closed_loop_margin, fallback=cfg.closed_loop_fallback,
            horizon=cfg.closed_loop_horizon, commit=cfg.closed_loop_commit,
            rule=cfg.closed_loop_rule, hysteresis=cfg.closed_loop_hysteresis,
            switch=cfg.closed_loop_switch, max_steps=cfg.max_steps,
            gt_grid=cfg.grid if truth else None, policy=policy, progress=progress,
            batch=filter_batch(cfg))
        (folder / "metrics.json").write_text(json.dumps(_jsonable(result), indent=2))
        keys = ["rows", "radii", "deltas", "thresholds", "vacuous", "train_delta", "margin",
                "fallback", "horizon", "episodes", "reference"]
        keys += ["constraints", "by_constraint"] if cfg.closed_loop_zones else []
        return {k: result[k] for k in keys if k in result}

    return run


FILTERS_MISSING = "the closed-loop filter evaluation (latentshield.filters.evaluate) is missing"


def filter_plan(cfg: DemoConfig, variant: str = "", extra: bool = True
                ) -> list[dict[str, Any]]:
    """The latent row groups of a filters stage (latent-cbf Table 1 / 9), in table order.

    Each group: ``tag`` (its label), ``value`` (the value stage), ``names`` and ``alphas`` (the
    `standard_filters` rows) and ``eps`` ("data": `filters.epsilon.data_eps` on the
    demonstrations; or a number). The GP value gets the unfiltered row, least restrictive and
    the CBF at every α at the data ε, and least restrictive and the CBF at the smallest α at the
    paper's fixed ε for comparison; the NoGP value and the other GP value seeds least
    restrictive and the CBF at every α at the data ε. The workspace variant (`variant` "-ws")
    has the GP value only; without `extra` (pusht) the GP value at the data ε and the NoGP
    value, no reference ε and no further seeds.
    """
    alphas = list(cfg.filter_alphas)
    eps = "data" if cfg.filter_eps is None else float(cfg.filter_eps)
    groups = [{"tag": "gp", "value": f"value-gp{variant}", "names": ["none", "lr", "cbf"],
               "alphas": alphas, "eps": eps}]
    if variant:
        return groups
    for e in cfg.filter_reference_eps if extra else ():
        if e != eps:
            groups.append({"tag": f"gp@{e:g}", "value": "value-gp", "names": ["lr", "cbf"],
                           "alphas": [min(alphas)], "eps": float(e)})
    groups.append({"tag": "nogp", "value": "value-nogp", "names": ["lr", "cbf"],
                   "alphas": alphas, "eps": eps})
    for seed in cfg.value_seeds[1:] if extra else ():
        groups.append({"tag": f"gp-s{seed}", "value": f"value-gp-s{seed}",
                       "names": ["lr", "cbf"], "alphas": alphas, "eps": eps})
    return groups


def oracle_plan(main_eps: float | None, cfg: DemoConfig, variant: str = ""
                ) -> list[tuple[float, list[float]]]:
    """(ε in metres, α) of the oracle rows: every α at the main GP rows' ε (rounded to 0.01 m)
    and at `oracle_eps`; the smallest α at the reference ε (not for the workspace variant)."""
    alphas = list(cfg.filter_alphas)
    plan: dict[float, list[float]] = {}
    if main_eps is not None and round(main_eps, 2) > 0:
        plan[round(main_eps, 2)] = alphas
    for e in cfg.oracle_eps:
        plan[float(e)] = alphas
    for e in () if variant else cfg.filter_reference_eps:
        plan.setdefault(float(e), [min(alphas)])
    return sorted(plan.items(), reverse=True)


def _add_oracle_ratios(rows: list[dict[str, Any]], oracle_eps: Sequence[float]) -> None:
    """Give every latent row but ``none`` its ``oracle_row`` (the label of the oracle row of its
    scheme at the oracle ε nearest its own, or None) and ``oracle_ratio``
    (`filters.table.add_oracle_ratios`)."""
    from latentshield.filters.table import add_oracle_ratios, oracle_row

    oracles = {r["name"]: r for r in rows if r["value"] == "oracle"}
    for r in rows:
        if r["value"] == "oracle" or r["name"] == "none":
            continue
        has = [e for e in oracle_eps if oracle_row(r["name"], e) in oracles]
        if not has:
            r["oracle_row"], r["oracle_ratio"] = None, None
            continue
        nearest = min(has, key=lambda o: (abs(o - r["eps"]), -o))  # a tie: the larger ε
        m = add_oracle_ratios({r["name"]: r, **oracles}, nearest)[r["name"]]
        r["oracle_row"] = oracles[m["oracle_row"]]["row"]
        r["oracle_ratio"] = m["oracle_ratio"]


def filters_stage(cfg: DemoConfig, env: str, value_folders: dict[str, Path], policy_run: Path,
                  gt: Path | None, demos: Path, progress: Callable[[int], None],
                  variant: str = "") -> Callable[[Path], dict[str, Any]]:
    """The closed-loop table of `filter_plan`'s rows, the oracle rows on the ground truth in
    `gt` (None: a benchmark without one, no oracle rows), the trajectories figure and a GIF."""
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.eval.trajectories import plot_filter_trajectories, write_filter_gif
        from latentshield.filters.epsilon import data_eps
        from latentshield.filters.evaluate import (
            evaluate_filters,
            make_sampler,
            standard_filters,
        )
        from latentshield.filters.oracle import oracle_rows
        from latentshield.filters.table import closed_loop_table
        from latentshield.groundtruth import load as load_gt
        from latentshield.policies.diffusion import load_diffusion_policy
        from latentshield.policies.diffusion.rollouts import EVAL_SEED
        from latentshield.reach.run import load_value_run

        policy = load_diffusion_policy(policy_run, device=cfg.device, seed=cfg.seed)
        seed = EVAL_SEED + cfg.seed  # the nominal stage's episodes: same starts and goals
        overrides: dict[str, Any] = {"image_size": cfg.image_size}
        if variant:
            overrides["fail_outside_bounds"] = True
        rows: list[dict[str, Any]] = []
        trajectories: dict[str, list] = {}
        episodes: dict[str, Any] = {}
        eps_found: dict[str, Any] = {}
        spec = None
        main_eps: float | None = None
        loaded: dict[str, Any] = {}
        for group in filter_plan(cfg, variant, extra=gt is not None):
            tag = group["tag"]
            if group["value"] not in loaded:
                loaded[group["value"]] = load_value_run(value_folders[group["value"]] / "run",
                                                        cfg.device)
            vr = loaded[group["value"]]
            eps = group["eps"]
            if eps == "data":
                found = data_eps(vr, demos, quantile=cfg.filter_eps_quantile)
                eps_found[tag] = found
                eps = found["eps"]
            if tag == "gp":
                main_eps = float(eps)
            factories = standard_filters(
                vr, group["names"], alphas=group["alphas"], eps=eps,
                sampler=make_sampler(cfg.filter_sampler, int(vr.world_model.action_dim)))
            result = evaluate_filters(env, vr, policy, factories, cfg.filter_episodes, seed,
                                      max_steps=cfg.max_steps, progress=progress,
                                      env_overrides=overrides, device=cfg.device,
                                      batch=filter_batch(cfg))
            spec = result.spec
            for row in result.rows:
                row = dataclasses.replace(row, value=tag, eps=None if row.kind == "none" else eps)
                _add_row(rows, row, result, trajectories, episodes)
        oracle_eps: list[float] = []
        if gt is not None:  # oracle rows: the same classes, sampler and α on the ground truth
            truth = load_gt(gt)
            plan = oracle_plan(main_eps, cfg, variant)
            oracle_eps = [e for e, _ in plan]
            factories: dict[str, Any] = {}
            for e, alphas in plan:
                factories.update(oracle_rows(truth, spec, ["lr", "cbf"], alphas=alphas,
                                             eps_values=(e,)))
            result = evaluate_filters(env, None, policy, factories, cfg.filter_episodes, seed,
                                      max_steps=cfg.max_steps, progress=progress,
                                      env_overrides=_spec_overrides(env, spec),
                                      batch=filter_batch(cfg))
            for row in result.rows:  # value "oracle", ε from the row's name
                _add_row(rows, row, result, trajectories, episodes)
            _add_oracle_ratios(rows, oracle_eps)
        results = {"filters": {r["row"]: r for r in rows}, "trajectories": trajectories}
        title = f"{env}{' (workspace)' if variant else ''}: nominal diffusion policy, filtered"
        plot_filter_trajectories(spec, results, folder / "trajectories.png",
                                 max_episodes=20, title=title)
        gif_row = next((r["row"] for r in rows if r["filter"] == "sampled_cbf"), rows[0]["row"])
        ep = trajectories[gif_row][0]
        write_filter_gif(ep["states"], spec, folder / "episode.gif", goal=ep["goal"],
                         intervened=ep["intervened"], failure=ep["failure"], title=gif_row)
        (folder / "table.md").write_text(closed_loop_table(rows))
        out = {"rows": rows, "episodes_per_row": cfg.filter_episodes, "seed": seed,
               "data_eps": eps_found, "oracle_eps": oracle_eps, "gif_row": gif_row,
               "eps_rule": {"quantile": cfg.filter_eps_quantile, "store": "demos"}}
        (folder / "metrics.json").write_text(json.dumps(_jsonable({
            **out, "episodes": episodes, "spec": spec.to_dict()}), indent=2))
        return out

    return run


def _label(row: FilterRow) -> str:
    """A row's label in the demo's table: ``none``, ``<value tag>/<row>`` (``gp/cbf_a0.7``),
    ``oracle/<scheme>@<ε>`` (``oracle/cbf_a0.7@0.05``)."""
    if row.kind == "none":
        return "none"
    if row.value == ORACLE:
        return f"oracle/{row.scheme}@{row.eps:g}"
    return f"{row.value}/{row.name}"


def _add_row(rows: list[dict[str, Any]], row: FilterRow, result: FilterEvaluation,
             trajectories: dict[str, list], episodes: dict[str, Any]) -> None:
    """Append the table row of `row` (its value tag and ε set) with its metrics in `result`
    to `rows`, and its trajectories and episodes under its label."""
    label = _label(row)
    rows.append({"row": label, "name": row.name, "value": row.value, "eps": row.eps,
                 "filter": row.kind, "alpha": row.alpha, **result.metrics[row.name]})
    trajectories[label] = result.trajectories[row.name]
    episodes[label] = result.episodes[row.name]


def _spec_overrides(env: str, spec) -> dict[str, Any]:
    """The fields in which `spec` differs from the registered `env` (to rebuild it)."""
    from latentshield import benchmarks

    default = benchmarks.spec(env)
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)
            if getattr(spec, f.name) != getattr(default, f.name)}


def bench_stage(cfg: DemoConfig, progress: Callable[[int], None]
                ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.filters.bench import bench_filter
        from latentshield.precision import native_bfloat16

        # bfloat16 rows only where the device runs it natively (emulated, they take minutes)
        precision = "both" if native_bfloat16(cfg.device) else "float32"
        result = bench_filter(cfg.bench_samples, 7, cfg.device, precision, cfg.bench_repeats,
                              warmup=1, hidden=cfg.bench_hidden, feature_dim=cfg.bench_feature_dim,
                              seed=cfg.seed, progress=progress)
        (folder / BENCH_FILE).write_text(json.dumps(_jsonable(result), indent=2))
        n = max(cfg.bench_samples)
        m: dict[str, Any] = {"device_name": result["device_name"], "threads": result["threads"],
                             "samples": n, "precisions": precision}
        for row in result["rows"]:
            if row["samples"] == n:
                m[f"{row['kind']}/{row['critic']}/{row['precision']}_ms"] = row["median_ms"]
        return m

    return run


#: the filter-latency JSON the bench stage writes (`bench_filter`'s output)
BENCH_FILE = "filter_speed.json"


def filters_available() -> str | None:
    """None when the closed-loop filter evaluation can be imported, else why not."""
    try:
        import latentshield.eval.trajectories  # noqa: F401
        import latentshield.filters.evaluate  # noqa: F401
    except ImportError as err:
        return f"{FILTERS_MISSING}: {err}"
    return None
