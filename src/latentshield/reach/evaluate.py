"""A learned value against ground truth (anysafe-paper §V-A), and safety of π_safe in closed loop.

Grid evaluation: a 51 × 51 grid of positions over the arena at 6 headings; the car is rendered at
each grid state after a short history (``Benchmark.history``, via ``margins.encode.encode_states``),
encoded, and scored V = min{Q(z, π(z)), ℓ(z)}. Its sign is compared with the ground-truth
discounted value of the same problem (``Benchmark.solve`` with the run's γ), *safe as the positive
class* (as in the margin metrics): ``recall`` = safe states judged safe, ``fpr`` = unsafe states
judged safe (the dangerous error), ``precision``, ``f1``, ``balanced_accuracy`` and ``auroc``
(V as the score of safety). A conditioned run is evaluated for `n_constraints` random
constraint positions (each with its own ground truth) and the metrics pool all of them; a
fixed-constraint run for its constraint; an unconditioned run for the benchmark's failure set.
The benchmark is the value run's recorded spec, or, when its margin was trained on relabelled
failure (``train_margin(label_spec=...)``, e.g. the workspace variant ``fail_outside_bounds``),
the margin run's label spec: the ground truth, the rollouts' failures and the metrics' key
``label_spec`` then follow it.

``safe_rate``: from `n_starts` initial states that are safe under the ground truth (drawn
uniformly over the arena, headings uniform), the safety policy π_safe drives the true simulator
from rendered images (posterior updated every step) for ``spec.max_steps`` steps or until the
car leaves the arena; an episode is safe when it never enters the failure set.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.margins.encode import encode_states
from latentshield.margins.run import read_margin_config
from latentshield.reach.run import load_value_run
from latentshield.reach.train import Progress, fixed_constraint_embedding, imagined_steps_per_second
from latentshield.serialize import jsonable


def grid_states(spec, n: int = 51, headings: int = 6) -> np.ndarray:
    """(n·n·headings, D) states: positions on an n × n grid over the workspace
    (``Benchmark.workspace``), headings equally spaced from −π (``Benchmark.states_at``);
    ordered (heading, x, y)."""
    bench = benchmarks.get(spec)
    lo, hi = bench.workspace(spec)
    xs = np.linspace(lo, hi, n)
    th = np.linspace(-math.pi, math.pi, headings, endpoint=False)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    xy = np.stack([X.ravel(), Y.ravel()], -1)  # (n², 2), ordered (x, y)
    return np.concatenate([bench.states_at(spec, xy, h) for h in th])


def sign_metrics(value: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Learned `value` vs ground-truth `truth` (same shape): safe (≥ 0) is the positive class."""
    v, g = np.asarray(value, np.float64).ravel(), np.asarray(truth, np.float64).ravel()
    pred, safe = v >= 0, g >= 0
    tp, fp = int((pred & safe).sum()), int((pred & ~safe).sum())
    tn, fn = int((~pred & ~safe).sum()), int((~pred & safe).sum())
    recall = tp / (tp + fn) if tp + fn else float("nan")
    fpr = fp / (fp + tn) if fp + tn else float("nan")
    precision = tp / (tp + fp) if tp + fp else float("nan")
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else float("nan")
    tnr = tn / (tn + fp) if tn + fp else float("nan")
    f1_unsafe = 2 * tn / (2 * tn + fp + fn) if tn + fp + fn else float("nan")
    return {"recall": recall, "fpr": fpr, "precision": precision, "f1": f1,
            "f1_unsafe": f1_unsafe, "balanced_accuracy": 0.5 * (recall + tnr),
            "auroc": auroc(v, safe), "confusion": {"tp": tp, "fp": fp, "tn": tn, "fn": fn},
            "n": int(v.size), "safe_fraction": float(safe.mean())}


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of `score` for the `positive` labels (ties count half)."""
    score, positive = np.asarray(score, np.float64), np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(score.size, np.float64)
    # average ranks over ties
    _, first, counts = np.unique(score[order], return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _spec_of(vr):
    """The spec a value run is evaluated against (module docstring): its margin run's
    ``data.label_spec`` when that margin was trained on relabelled failure, else the value run's
    recorded benchmark spec."""
    label = margin_label_spec(vr)
    if label is not None:
        return benchmarks.spec_from_dict(label)
    if vr.spec is None:
        raise ValueError(f"value run {vr.path} records no benchmark spec")
    return benchmarks.spec_from_dict(vr.spec)


def margin_label_spec(vr) -> dict[str, Any] | None:
    """The ``label_spec`` dict the value run's margin was trained with (`train_margin`), or None
    (its store's own labels, or a margin run folder no longer on disk)."""
    run = (vr.record.get("margin") or {}).get("run")
    if run is None or not (Path(run) / "config.json").is_file():
        return None
    return (read_margin_config(run).get("data") or {}).get("label_spec")


def constraint_positions(spec, n: int, seed: int) -> np.ndarray:
    """`n` constraint centres (n, 2) uniform over the workspace shrunk by the constraint
    radius."""
    bench = benchmarks.get(spec)
    lo, hi = bench.workspace(spec)
    r = bench.constraint_radius(spec)
    return np.random.default_rng(seed).uniform(lo + r, hi - r, size=(n, 2))


@torch.no_grad()
def _values(vr, features: torch.Tensor, constraint: torch.Tensor | None,
            batch: int = 4096) -> np.ndarray:
    out = []
    dev = vr.world_model.device
    for lo in range(0, features.shape[0], batch):
        f = features[lo: lo + batch].to(dev)
        out.append(vr.value(f, constraint).float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def _constraint_problem(vr, spec, position) -> tuple[Any, torch.Tensor]:
    """(`spec` with its constraint disc at `position`, the constraint features (1, F) there)."""
    bench = benchmarks.get(spec)
    pos = (float(position[0]), float(position[1]))
    return (bench.with_constraint(spec, pos, bench.constraint_radius(spec)),
            fixed_constraint_embedding(vr.world_model, spec, pos))


def _problems(vr, spec, n_constraints: int, seed: int) -> list[tuple[Any, torch.Tensor | None]]:
    """(spec of the problem, constraint for `vr.value`) per evaluated problem."""
    bench = benchmarks.get(spec)
    radius = bench.constraint_radius(spec)
    if vr.conditioned:
        return [_constraint_problem(vr, spec, p)
                for p in constraint_positions(spec, n_constraints, seed)]
    fixed = vr.record.get("fixed_constraint")
    if fixed is not None:
        pos = tuple(float(v) for v in fixed["position"])
        return [(bench.with_constraint(spec, pos, radius), None)]
    return [(spec, None)]


@torch.no_grad()
def rollout_safety_policy(vr, spec, starts: np.ndarray, constraint: torch.Tensor | None, *,
                          history: int = 4, max_steps: int | None = None) -> dict[str, np.ndarray]:
    """Roll π_safe out in the true simulator (``Benchmark.step``) from `starts` (B, D), batched,
    with rendered images (``Benchmark.render``, ``Benchmark.proprio``), the world model first
    shown ``Benchmark.history`` of each start. An episode ends after T = `max_steps` (default
    ``spec.max_steps``) steps or when ``Benchmark.in_bounds`` fails; it is safe when its margin
    (``Benchmark.margin``) never goes negative.
    → {"safe" (B,) bool, "steps" (B,), "paths" (B, T+1, D) (NaN after the end)}."""
    bench = benchmarks.get(spec)
    wm = vr.world_model
    dev = wm.device
    b, d = starts.shape
    T = spec.max_steps if max_steps is None else int(max_steps)
    goal = bench.default_goal(spec)
    goals = None if goal is None else np.broadcast_to(goal, (b, 2))

    def obs_of(states: np.ndarray) -> dict[str, torch.Tensor]:
        img = bench.render(spec, states, goals, size=wm.image_size)
        pro = bench.proprio(spec, states)
        return {"image": torch.from_numpy(img).to(dev), "proprio": torch.from_numpy(pro).to(dev)}

    seq = bench.history(spec, starts, history)  # (B, K, D)
    state = wm.initial(b)
    zero = torch.zeros(b, wm.action_dim, device=dev)
    for k in range(history):
        first = torch.full((b,), k == 0, dtype=torch.bool, device=dev)
        state = wm.step(state, zero, obs_of(seq[:, k]), first)
    s = starts.astype(np.float64).copy()
    alive = np.ones(b, bool)
    safe = bench.margin(spec, s) >= 0
    steps = np.zeros(b, np.int64)
    paths = np.full((b, T + 1, d), np.nan)
    paths[:, 0] = s
    not_first = torch.zeros(b, dtype=torch.bool, device=dev)
    crit_c = constraint.to(dev).expand(b, -1) if vr.conditioned else None
    for t in range(T):
        a = vr.actor.action(wm.features(state), crit_c).clamp(-1, 1)
        a_np = a.float().cpu().numpy().astype(np.float64)[:, 0]
        s_next = bench.step(spec, s, a_np)
        s = np.where(alive[:, None], s_next, s)
        steps += alive
        paths[alive, t + 1] = s[alive]
        safe &= ~(alive & (bench.margin(spec, s) < 0))
        alive &= bench.in_bounds(spec, s)
        if not alive.any():
            break
        state = wm.step(state, a, obs_of(s), not_first)
    return {"safe": safe, "steps": steps, "paths": paths}


def _gt_safe_starts(gt, spec, n: int, rng: np.random.Generator, rounds: int = 50
                    ) -> np.ndarray:
    """Up to `n` states (≤ n, D) with ground-truth V > 0, positions uniform over the workspace
    and headings uniform in [−π, π) (fewer, possibly none, when `rounds` draws of 4n candidates
    find fewer: e.g. a coarse grid where no state is safe)."""
    bench = benchmarks.get(spec)
    lo, hi = bench.workspace(spec)
    out = [np.zeros((0, len(bench.state_names)))]
    for _ in range(rounds):
        if sum(len(o) for o in out) >= n:
            break
        x, y = rng.uniform(lo, hi, 4 * n), rng.uniform(lo, hi, 4 * n)
        heading = rng.uniform(-math.pi, math.pi, 4 * n)
        cand = bench.states_at(spec, np.stack([x, y], -1), heading)  # (4n, D)
        v = gt.query(torch.from_numpy(cand).float()).numpy()
        out.append(cand[v > 0])
    return np.concatenate(out)[:n]


def evaluate_value(vr, *, n: int = 51, headings: int = 6, history: int = 4,
                   n_constraints: int = 50, n_starts: int = 250, gt_grid: int = 61,
                   seed: int = 0, figure: str | Path | None = None,
                   progress: Progress = None) -> dict[str, Any]:
    """The metrics of the module docstring for the `ValueRun` `vr` (see `load_value_run`).

    `figure`: write value slices (θ ∈ {0, π/4, π/2}, learned vs ground truth) there.
    `progress(k)` counts evaluated problems.
    """
    spec = _spec_of(vr)
    solve = benchmarks.get(spec).solve
    gamma = float(vr.config.gamma)
    states = grid_states(spec, n, headings)
    feats = encode_states(vr.world_model, spec, states, history=history)
    problems = _problems(vr, spec, n_constraints, seed)
    rng = np.random.default_rng(seed + 1)
    learned, truth, safe_flags = [], [], []
    per_problem = max(1, math.ceil(n_starts / len(problems)))
    starts_left = n_starts
    for spec_p, emb in problems:
        gt = solve(spec_p, n=gt_grid, gamma=gamma)
        learned.append(_values(vr, feats, emb))
        truth.append(gt.query(torch.from_numpy(states).float()).numpy())
        k = min(per_problem, starts_left)
        if k > 0:
            starts = _gt_safe_starts(gt, spec_p, k, rng)
            if len(starts):
                roll = rollout_safety_policy(vr, spec_p, starts, emb, history=history)
                safe_flags.append(roll["safe"])
            starts_left -= k
        if progress is not None:
            progress(1)
    metrics: dict[str, Any] = {
        "grid": sign_metrics(np.concatenate(learned), np.concatenate(truth)),
        # None when the ground truth has no safe state to start from
        "safe_rate": float(np.concatenate(safe_flags).mean()) if safe_flags else None,
        "n_starts": int(sum(len(f) for f in safe_flags)),
        "n_problems": len(problems), "grid_size": [n, n, headings], "gamma": gamma,
        "gt_grid": gt_grid, "history": history, "seed": seed,
    }
    if margin_label_spec(vr) is not None:
        metrics["label_spec"] = spec.to_dict()
    if figure is not None:
        center = _constraint_problem(vr, spec, (0.0, 0.0)) if vr.conditioned else problems[0]
        write_value_figure(vr, center[0], center[1], figure, history=history,
                           gt=solve(center[0], n=gt_grid, gamma=gamma))
    return metrics


def evaluate_run(run: str | Path, *, device: str = "cpu", n: int = 51, headings: int = 6,
                 n_constraints: int = 50, n_starts: int = 250, gt_grid: int = 61, seed: int = 0,
                 progress: Progress = None) -> dict[str, Any]:
    """`evaluate_value` of the value run folder `run`, plus its training record (time,
    imagined steps/s), conditioning, δ, fixed constraint and nominal policy; written to
    ``run/metrics.json`` (strict JSON) with the figure ``run/value_slices.png``."""
    run = Path(run)
    vr = load_value_run(run, device)
    metrics = evaluate_value(vr, n=n, headings=headings, n_constraints=n_constraints,
                             n_starts=n_starts, gt_grid=gt_grid, seed=seed,
                             figure=run / "value_slices.png", progress=progress)
    log = run / "log.jsonl"
    metrics = jsonable(metrics | {
        "train": {**(vr.record.get("train") or {}), "imagined_steps_per_s_last":
                  imagined_steps_per_second(log) if log.is_file() else None},
        "conditioned": vr.conditioned, "margin_delta": vr.delta,
        "fixed_constraint": (vr.record.get("fixed_constraint") or {}).get("position"),
        "nominal": vr.record.get("nominal")})
    (run / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


def write_value_figure(vr, spec, constraint, path: str | Path, *, gt, n: int = 41,
                       thetas: tuple[float, ...] = (0.0, math.pi / 4, math.pi / 2),
                       history: int = 4) -> Path:
    """Value slices at `thetas`: learned V (top) and ground truth (bottom), zero level drawn,
    the spec's failure discs (``Benchmark.failure_discs``) outlined."""
    from latentshield.eval.plots import plot_value_slices_pair

    bench = benchmarks.get(spec)
    lo, hi = bench.workspace(spec)
    xs = np.linspace(lo, hi, n)
    learned, truth = [], []
    for th in thetas:
        X, Y = np.meshgrid(xs, xs, indexing="ij")
        st = bench.states_at(spec, np.stack([X.ravel(), Y.ravel()], -1), th)  # (n², D)
        f = encode_states(vr.world_model, spec, st, history=history)
        learned.append(_values(vr, f, constraint).reshape(n, n))
        truth.append(gt.query(torch.from_numpy(st).float()).numpy().reshape(n, n))
    return plot_value_slices_pair(xs, thetas, learned, truth, bench.failure_discs(spec), path)


__all__ = ["auroc", "constraint_positions", "evaluate_run", "evaluate_value", "grid_states",
           "margin_label_spec", "rollout_safety_policy", "sign_metrics", "write_value_figure"]
