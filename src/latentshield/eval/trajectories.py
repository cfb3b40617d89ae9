"""Figures of filtered closed-loop episodes: xy paths per filter row, and a GIF of one episode.

* `plot_filter_trajectories(spec, results, path)`: one panel per filter row with the
  benchmark's workspace (`Benchmark.draw_workspace`: for the Dubins car the arena bounds, the
  failure discs, obstacles filled and an invisible constraint disc dashed, and the goal line)
  and each episode's goal (`Benchmark.draw_goal`), every episode's planar path
  (`Benchmark.position`) with the steps where the filter intervened drawn in another colour,
  starts as dots and the first failure state of each unsafe episode as a red cross.
* `write_filter_gif(states, spec, path)`: the episode rendered with the benchmark's own renderer
  (`Benchmark.render`), one frame per state, intervention steps framed in orange and failure
  states in red; written with matplotlib's `PillowWriter`.

`results` is the `FilterEvaluation` that `latentshield.filters.evaluate.evaluate_filters`
returns (with trajectories), its ``to_dict()``, or a mapping row name → list of episode records
with ``states`` (T+1, D), ``intervened`` (T,), ``failure`` (T+1,) and ``goal`` (2,) or None.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from latentshield import benchmarks
from latentshield.eval.plots import _pyplot, _save

__all__ = ["plot_filter_trajectories", "write_filter_gif"]

PATH_COLOR = "tab:blue"
INTERVENED_COLOR = "tab:orange"
FAILURE_COLOR = "tab:red"


def _rows(results: Any) -> tuple[dict[str, list], dict[str, Any]]:
    """(row name → episode records, row name → metrics) from any form of `results`."""
    if not isinstance(results, Mapping):  # a FilterEvaluation
        if results.trajectories is None:
            raise ValueError("results hold no trajectories (run evaluate_filters with "
                             "record_trajectories=True)")
        return dict(results.trajectories), dict(results.metrics)
    if "trajectories" in results:
        return dict(results["trajectories"]), dict(results.get("filters") or {})
    if "filters" in results and "episodes" in results:
        raise ValueError("results hold no trajectories (run evaluate_filters with "
                         "record_trajectories=True)")
    return {k: list(v) for k, v in results.items()}, {}


def _flags(values: Sequence[bool], n: int) -> np.ndarray:
    """(n,) bool: the first n of `values`, padded with False."""
    out = np.zeros(n, dtype=bool)
    given = np.asarray(values, dtype=bool)[:n]
    out[: len(given)] = given
    return out


def _draw_episode(ax, bench: benchmarks.Benchmark, spec: Any, ep: Mapping[str, Any]) -> None:
    from matplotlib.collections import LineCollection

    xy = np.asarray(bench.position(spec, np.asarray(ep["states"], dtype=np.float64)))
    if len(xy) >= 2:
        segments = np.stack([xy[:-1], xy[1:]], axis=1)  # segment t: s_t → s_{t+1} under a_t
        hit = _flags(ep.get("intervened", ()), len(segments))
        colors = [INTERVENED_COLOR if h else PATH_COLOR for h in hit]
        widths = [2.0 if h else 1.0 for h in hit]
        ax.add_collection(LineCollection(segments, colors=colors, linewidths=widths,
                                         alpha=0.8, zorder=2))
    ax.plot(*xy[0], "o", ms=3, color="k", zorder=3)
    failure = np.asarray(ep.get("failure", ()), dtype=bool)
    if failure.any():
        k = int(np.argmax(failure))
        ax.plot(*xy[min(k, len(xy) - 1)], "x", ms=7, mew=2, color=FAILURE_COLOR, zorder=4)
    goal = ep.get("goal")
    if goal is not None:
        bench.draw_goal(ax, spec, goal)


def plot_filter_trajectories(spec: Any, results: Any,
                             path: str | Path, *, max_episodes: int | None = None,
                             title: str = "") -> Path:
    """One panel per filter row of every episode's xy path (metres); → `path` (a PNG).

    Segments of steps where the filter intervened are orange (thicker), the rest blue; dots are
    starts, red crosses first failure states. Panel titles give the row's safety and goal
    rates and intervention rate when `results` carries metrics. `max_episodes` caps the paths
    drawn per panel (default: all).
    """
    spec = benchmarks.as_spec(spec)
    bench = benchmarks.get(spec)
    rows, metrics = _rows(results)
    if not rows:
        raise ValueError("no filter rows to plot")
    plt = _pyplot()
    n = len(rows)
    ncols = min(n, 4)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.4 * ncols, 3.5 * nrows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (name, episodes) in zip(axes.flat, rows.items(), strict=False):
        bench.draw_workspace(ax, spec)
        for ep in list(episodes)[:max_episodes]:
            _draw_episode(ax, bench, spec, ep)
        m = metrics.get(name)
        label = name
        if m:
            sg = m.get("safe_goal_rate")
            lead = "" if sg is None else f"safe∧goal {sg:.0%}  "
            label += (f"\n{lead}safe {m['safety_rate']:.0%}  goal {m['goal_rate']:.0%}  "
                      f"interv. {m['intervention_rate']:.0%}")
        ax.set_title(label, fontsize=9)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=PATH_COLOR, label="nominal executed"),
               Line2D([], [], color=INTERVENED_COLOR, lw=2, label="filter intervened"),
               Line2D([], [], marker="x", ls="", color=FAILURE_COLOR, mew=2, label="failure")]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, -0.02))
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return _save(plt, fig, path)


def write_filter_gif(frames_or_states: np.ndarray, spec: Any,
                     path: str | Path, fps: int = 10, *, goal: Sequence[float] | None = None,
                     intervened: Sequence[bool] | None = None,
                     failure: Sequence[bool] | None = None, size: int = 128,
                     title: str = "") -> Path:
    """A GIF of one episode; → `path`.

    spec: the benchmark spec or its dict. frames_or_states: rendered frames (T+1, S, S, 3)
    uint8, or states (T+1, D) that are rendered here with the benchmark's renderer at `size`²
    pixels (with `goal` (2,) on a benchmark with a goal).
    intervened (T,): step t's action a_t was the filter's, not the nominal — frame t (the state
    the action was chosen at) gets an orange border and the label "filter" (the last frame,
    after the last action, reads "end"); failure (T+1,): frames in the failure set get a red
    border and the label "FAILURE". fps: frames per second.
    """
    spec = benchmarks.as_spec(spec)
    bench = benchmarks.get(spec)
    data = np.asarray(frames_or_states)
    if data.ndim == 2 and data.shape[1] == len(bench.state_names):
        goals = None
        if goal is not None and bench.default_goal(spec) is not None:
            goals = np.repeat(np.asarray(goal, dtype=np.float64)[None], len(data), 0)
        frames = bench.render(spec, data.astype(np.float64), goals, size=size)
    elif data.ndim == 4 and data.shape[-1] == 3:
        frames = data.astype(np.uint8)
    else:
        raise ValueError(f"frames_or_states must be frames (T, S, S, 3) or states "
                         f"(T, {len(bench.state_names)}), got shape {data.shape}")
    if not isinstance(fps, int | float) or fps <= 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    t_frames = len(frames)
    hit = _flags(() if intervened is None else intervened, t_frames)
    n_actions = t_frames if intervened is None else min(len(intervened), t_frames)
    bad = _flags(() if failure is None else failure, t_frames)

    plt = _pyplot()
    from matplotlib.animation import PillowWriter

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(3.2, 3.4))
    ax.set_xticks([])
    ax.set_yticks([])
    image = ax.imshow(frames[0], interpolation="nearest")
    label = ax.set_title(title, fontsize=9)
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi=80):
        for t in range(t_frames):
            image.set_data(frames[t])
            color = FAILURE_COLOR if bad[t] else INTERVENED_COLOR if hit[t] else "0.6"
            width = 4 if (bad[t] or hit[t]) else 1
            for side in ax.spines.values():
                side.set_edgecolor(color)
                side.set_linewidth(width)
            state = ("FAILURE" if bad[t] else "filter" if hit[t] else
                     "end" if t >= n_actions else "nominal")
            label.set_text(f"{title + '  ' if title else ''}t = {t}  {state}")
            writer.grab_frame()
    plt.close(fig)
    return path
