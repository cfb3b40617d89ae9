"""Constraints of a conditioned value run's imagined episodes (anysafe eq. 7): posterior
features of dataset frames, optionally kept away from given positions, optionally relabelled in
hindsight to a later frame of the episode the imagined start comes from."""

from __future__ import annotations

import numpy as np
import torch

from latentshield.config import POSITIVE_INT

__all__ = ["ConstraintSampler"]


class ConstraintSampler:
    """Constraint embeddings of random dataset frames: posterior features after `context`
    frames (anysafe §IV: constraints are drawn from the dataset's images).

    `exclude` (M, 2) positions with `exclude_radius` (the benchmark's position unit): frames
    whose position (`Benchmark.position` of the window's last state) lies within the radius of
    one of them are never drawn, so a value can be evaluated at constraints it did not train
    on; windows are drawn again until `num` are kept. It needs the store's states and spec.

    `hindsight` (a fraction in [0, 1]): given the imagined episodes' start windows
    (``sample(starts=...)``, the `ImaginationEnv` window with its ``episode`` and ``offset``),
    that share of the episodes instead get as constraint a later frame of the very episode
    their start comes from, 1 to `hindsight_steps` steps after the start's last frame (uniform,
    cut at the episode's end), so the constraint lies where the data went from that start: on
    the car's path rather than anywhere in the workspace (hindsight relabelling, as of goals in
    HER). A hindsight frame near an excluded position, or a start at its episode's last window,
    keeps its random constraint. With 0 (the default) the draws are exactly the random ones.
    """

    def __init__(self, world_model, store, episodes: np.ndarray, *, num: int, context: int,
                 seed: int, exclude: np.ndarray | None = None,
                 exclude_radius: float = 0.0, hindsight: float = 0.0,
                 hindsight_steps: int = 32) -> None:
        from latentshield.data import WindowSampler

        if not 0.0 <= float(hindsight) <= 1.0:
            raise ValueError(f"hindsight must be a fraction in [0, 1], got {hindsight!r}")
        self.hindsight = float(hindsight)
        self.hindsight_steps = POSITIVE_INT("hindsight_steps", hindsight_steps)
        self._hindsight_rng = np.random.default_rng([seed, 7])
        self.context = int(context)
        self._lengths = np.asarray(store.lengths, dtype=np.int64)

        keys = ("image", "proprio", "action", "is_first")
        self._exclude = None
        if exclude is not None:
            from latentshield import benchmarks
            from latentshield.margins.train import store_spec

            spec = store_spec(store)
            if "state" not in store.keys or spec is None:
                raise ValueError(f"{store.path}: excluding constraint positions needs the "
                                 "store's privileged states and its benchmark spec")
            self._exclude = np.asarray(exclude, dtype=np.float64).reshape(-1, 2)
            self._radius = float(exclude_radius)
            self._position = lambda states: benchmarks.get(spec).position(spec, states)
            keys = (*keys, "state")
        self.wm = world_model
        self.num = int(num)
        self._sampler = WindowSampler(store, num, context, seed=seed, keys=keys,
                                      episodes=episodes)

    def _windows(self) -> dict[str, np.ndarray]:
        w = self._sampler.sample()
        if self._exclude is None:
            return w
        parts: list[dict[str, np.ndarray]] = []
        kept = 0
        for _ in range(_MAX_EXCLUDE_DRAWS):
            keep = self._far_from_excluded(w)
            parts.append({k: v[keep] for k, v in w.items()})
            kept += int(keep.sum())
            if kept >= self.num:
                return {k: np.concatenate([p[k] for p in parts])[:self.num] for k in w}
            w = self._sampler.sample()
        raise ValueError(f"fewer than {self.num} constraint frames lie {self._radius} from the "
                         f"excluded positions in {_MAX_EXCLUDE_DRAWS} batches")

    def _far_from_excluded(self, w: dict[str, np.ndarray]) -> np.ndarray:
        """(B,) whether each window's last frame lies outside every excluded disc."""
        if self._exclude is None:
            return np.ones(w["image"].shape[0], dtype=bool)
        xy = self._position(w["state"][:, -1])
        return np.hypot(xy[:, None, 0] - self._exclude[None, :, 0],
                        xy[:, None, 1] - self._exclude[None, :, 1]).min(axis=1) >= self._radius

    def _relabel(self, w: dict[str, np.ndarray], starts: dict[str, np.ndarray]
                 ) -> dict[str, np.ndarray]:
        """`w` with the hindsight share of its rows replaced (see the class docstring)."""
        ep = np.asarray(starts["episode"], dtype=np.int64)
        off = np.asarray(starts["offset"], dtype=np.int64)
        if ep.shape != (self.num,) or off.shape != (self.num,):
            raise ValueError(f"starts must give {self.num} episodes and offsets, got "
                             f"{ep.shape} and {off.shape}")
        rng = self._hindsight_rng
        chosen = rng.random(self.num) < self.hindsight
        steps = rng.integers(1, self.hindsight_steps + 1, self.num)
        last = self._lengths[ep] - self.context  # the last window start of each episode
        later = np.minimum(off + steps, last)
        chosen &= later > off
        if not chosen.any():
            return w
        h = self._sampler.windows_at(ep[chosen], later[chosen])
        keep = self._far_from_excluded(h)
        rows = np.flatnonzero(chosen)[keep]
        out = {k: v.copy() for k, v in w.items()}
        for k in out:
            out[k][rows] = h[k][keep]
        return out

    @torch.no_grad()
    def sample(self, starts: dict[str, np.ndarray] | None = None) -> torch.Tensor:
        """(num, F) constraint features; `starts` (the imagined episodes' start windows, with
        ``episode`` and ``offset``) is needed for, and only used by, hindsight constraints."""
        w = self._windows()
        if self.hindsight > 0:
            if starts is None:
                raise ValueError("hindsight constraints need the episodes' start windows: "
                                 "sample(starts=env.last_window)")
            w = self._relabel(w, starts)
        dev = self.wm.device
        post = self.wm.observe({k: torch.from_numpy(w[k]).to(dev) for k in ("image", "proprio")},
                               torch.from_numpy(w["action"]).to(dev),
                               torch.from_numpy(w["is_first"]).to(dev))
        return self.wm.features(post)[:, -1].float()

    def get_state(self) -> dict:
        if self.hindsight == 0:  # as before hindsight existed, so older checkpoints resume
            return self._sampler.get_state()
        return {"windows": self._sampler.get_state(),
                "hindsight": self._hindsight_rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        if "windows" in state:
            self._sampler.set_state(state["windows"])
            self._hindsight_rng.bit_generator.state = state["hindsight"]
        else:
            self._sampler.set_state(state)


#: batches a `ConstraintSampler` with excluded positions draws before giving up
_MAX_EXCLUDE_DRAWS = 100
