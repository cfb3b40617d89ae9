"""Constraints at known positions, for closed-loop evaluation of a conditioned filter (anysafe
eq. 8): images of the world model's store whose privileged state says where they show the robot
(or the T).

`dataset_constraints`: K ≥ 1 (10 by default) frames of the world model's store,
each the image of the car at a position (x_c, y_c) that the frame's privileged state gives. They
come from the world model's held-out episodes, at least `context` rows into an episode, with
centres at least `edge` metres inside the arena (0.9: |x_c|, |y_c| ≤ 0.6 on dubins-anysafe,
which leaves room for a start and a goal on both sides), chosen by farthest-point sampling from a
seeded first pick, so they are distinct and spread. z_c is the posterior feature of the
`context`-frame window ending at the frame, which is how `reach.constraints.ConstraintSampler` draws
the constraints a conditioned value run trains on. They are kept in a
`margins.constraints.ConstraintLibrary` (image and embedding) with their centres.
`constraints_at` takes instead the frame nearest each of K positions chosen beforehand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.filters.admissibility import is_finite_real
from latentshield.filters.base import check_count
from latentshield.margins.constraints import ConstraintLibrary

__all__ = ["PlacedConstraints", "constraints_at", "dataset_constraints", "spec_of"]


def spec_of(value_run: Any) -> Any:
    if value_run.spec is None:
        raise ValueError(f"value run {value_run.path} records no benchmark spec")
    return benchmarks.spec_from_dict(value_run.spec)


@dataclass(frozen=True)
class PlacedConstraints:
    """K constraints and the positions their images show: `library` (K names, in order, each
    with embedding (F,) and image (S, S, 3)) and `centres` (K, 2) metres, row k ↔ name k."""

    library: ConstraintLibrary
    centres: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.centres, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 1 or not np.isfinite(c).all():
            raise ValueError(f"centres must be finite (K, 2) with K ≥ 1, got shape {c.shape}")
        if c.shape[0] != len(self.library):
            raise ValueError(f"{c.shape[0]} centres for a library of {len(self.library)} "
                             "constraints")
        object.__setattr__(self, "centres", c.copy())

    def __len__(self) -> int:
        return int(self.centres.shape[0])

    @property
    def names(self) -> list[str]:
        return self.library.names

    def embedding(self, k: int) -> torch.Tensor:
        """z_c (F,) of constraint k."""
        return self.library.embedding(self.names[k])


def _farthest_points(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of `k` points (N, 2): a random first one, then each the farthest from those
    chosen; a repeat (all remaining points coincide with chosen ones) is an error."""
    chosen = [int(rng.integers(points.shape[0]))]
    dist = np.hypot(*(points - points[chosen[0]]).T)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 0.0:
            raise ValueError(f"only {len(chosen)} distinct constraint positions are available; "
                             f"asked for {k}")
        chosen.append(nxt)
        dist = np.minimum(dist, np.hypot(*(points - points[nxt]).T))
    return np.asarray(chosen)


def _candidate_frames(value_run: Any, data: str | Path | None, edge: float,
                      every_episode: bool = False) -> tuple[Any, np.ndarray, np.ndarray]:
    """The frames a constraint may be drawn from: (store, rows (N,), positions (N, 2)), at
    least ``context`` rows into an episode of `data` (default: the world model's held-out
    episodes, or all of its episodes with `every_episode`), their position at least `edge`
    inside the workspace."""
    from latentshield.data import EpisodeStore
    from latentshield.margins.train import eval_episodes, store_spec, world_model_store

    wm = value_run.world_model
    wm_run = Path(value_run.record["world_model"]["run"])
    train_store, holdout = world_model_store(wm_run)
    store_path = train_store if data is None else Path(data)
    store = EpisodeStore.open(store_path)
    if store.image_size != wm.image_size:
        raise ValueError(f"{store.path}: images are {store.image_size}² but the world model "
                         f"reads {wm.image_size}²")
    if "state" not in store.keys:
        raise ValueError(f"{store.path} holds no privileged state to place constraints with")
    spec = store_spec(store) or spec_of(value_run)
    bench = benchmarks.get(spec)
    episodes, _ = eval_episodes(store_path, train_store, len(store), holdout)
    if every_episode:
        episodes = np.arange(len(store))
    context = int(value_run.config.context)
    lo, hi = bench.workspace(spec)
    rows, positions = [], []
    states = store.read("state")
    for e in episodes:
        start, length = int(store.starts[e]), int(store.lengths[e])
        r = np.arange(start + context - 1, start + length)
        xy = bench.position(spec, states[r])
        inside = np.all((xy >= lo + edge) & (xy <= hi - edge), axis=1)
        rows.append(r[inside])
        positions.append(xy[inside])
    rows_a = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    if rows_a.size == 0:
        raise ValueError(f"{store.path}: no frame shows the robot at least {edge} inside the "
                         "workspace (after the first context rows of an episode)")
    return store, rows_a, np.concatenate(positions)


@torch.no_grad()
def _library(value_run: Any, store: Any, rows: np.ndarray, positions: np.ndarray
             ) -> PlacedConstraints:
    """Constraints c0, c1, … from the frames `rows` of `store`: the posterior feature of each
    ``context``-frame window ending there, its last image, and its position."""
    wm = value_run.world_model
    context = int(value_run.config.context)
    dev = wm.device
    windows = {k: np.stack([store.read(k, int(r) - context + 1, int(r) + 1) for r in rows])
               for k in ("image", "proprio", "action", "is_first")}
    post = wm.observe({"image": torch.from_numpy(windows["image"]).to(dev),
                       "proprio": torch.from_numpy(windows["proprio"]).to(dev)},
                      torch.from_numpy(windows["action"]).to(dev),
                      torch.from_numpy(windows["is_first"]).to(dev))
    feats = wm.features(post)[:, -1].float().cpu()
    lib = ConstraintLibrary.for_world_model(wm, Path(value_run.record["world_model"]["run"]))
    for j in range(len(rows)):
        lib.add(f"c{j}", feats[j], delta=float(value_run.delta), image=windows["image"][j, -1])
    return PlacedConstraints(lib, positions)


def dataset_constraints(value_run: Any, n: int = 10, *, seed: int = 0, edge: float = 0.9,
                        data: str | Path | None = None) -> PlacedConstraints:
    """`n` constraints from frames of the world model's store (see the module docstring).

    value_run: a conditioned `ValueRun`; its world model encodes the frames and its config's
    ``context`` sets the window. data: another store (then all its episodes are candidates;
    default the world model's training store, its held-out episodes). edge: the minimum
    distance (m) of a centre from the arena's edge. Each constraint's library δ is the run's
    δ_train (the evaluation passes its own δ per radius).
    """
    check_count("n", n)
    if not is_finite_real(edge) or edge < 0:
        raise ValueError(f"edge must be a non-negative number of metres, got {edge!r}")
    store, rows, pos = _candidate_frames(value_run, data, float(edge))
    pick = _farthest_points(pos, n, np.random.default_rng(seed))
    return _library(value_run, store, rows[pick], pos[pick])


def constraints_at(value_run: Any, positions: Any, *, tolerance: float,
                   data: str | Path | None = None) -> PlacedConstraints:
    """One constraint per position (K, 2) chosen beforehand: the candidate frame (as in
    `dataset_constraints`, edge 0) whose position lies nearest to it, within `tolerance`
    (the benchmark's position unit), from the held-out episodes where one lies that near, else
    from any episode of the store (a position the held-out split never reaches; the value's
    training keeps such frames out when told to, `train_value(exclude_constraints=...)`). The
    constraints' centres are those frames' positions, where their images show the robot (or
    the T)."""
    pts = np.asarray(positions, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1 or not np.isfinite(pts).all():
        raise ValueError(f"positions must be finite (K, 2) with K ≥ 1, got {positions!r}")
    tol = float(tolerance)
    if isinstance(tolerance, bool) or not math.isfinite(tol) or tol <= 0:
        raise ValueError(f"tolerance must be a positive distance, got {tolerance!r}")
    picked_rows = np.zeros(len(pts), np.int64)
    picked_pos = np.zeros((len(pts), 2))
    todo = np.ones(len(pts), bool)
    for every in (False, True):
        store, rows, pos = _candidate_frames(value_run, data, 0.0, every_episode=every)
        d = np.hypot(pos[None, :, 0] - pts[:, None, 0], pos[None, :, 1] - pts[:, None, 1])
        pick = d.argmin(axis=1)
        near = todo & (d[np.arange(len(pts)), pick] <= tol)
        picked_rows[near], picked_pos[near] = rows[pick[near]], pos[pick[near]]
        todo &= ~near
        if not todo.any() or data is not None:
            break
    if todo.any():
        raise ValueError(f"{store.path}: no frame lies within {tol} of the positions "
                         f"{pts[todo].tolist()}")
    return _library(value_run, store, picked_rows, picked_pos)
