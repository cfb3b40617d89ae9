"""World-model features of states, images and whole episodes, computed without gradients.

Shapes: N samples, E episodes, F features, K history frames, S image side, P proprio dims,
D state dims.

* `encode_states(wm, spec, states (N, D))`: the posterior features (N, F) of rendered states,
  each after a short history leading into it — the way to put a grid of states (figures,
  ground-truth comparisons) into the latent space;
* `encode_observations(wm, images (N, S, S, 3))`: single images (e.g. constraint images) seen
  as the first frame of an episode, exactly how the first frame of every stored episode is
  encoded;
* `episode_features(wm, store, episodes)`: the posterior along whole stored episodes, as a
  `FeatureSet` with the labels needed to train and evaluate margins.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.data import EpisodeStore
from latentshield.margins.metrics import _np

EPISODE_KEYS = ("image", "proprio", "action", "is_first", "state", "failure")


@torch.no_grad()
def encode_states(wm, spec, states, *, history: int = 4, goal: Sequence[float] | None = None,
                  batch: int = 256) -> torch.Tensor:
    """Posterior features (N, F) (CPU, float32) of `spec`'s benchmark at `states` (N, D).

    Each state is seen after a history of `history` frames leading into it (``Benchmark.history``:
    for the Dubins car, driving straight; zero actions, ``is_first`` on the first frame), rendered
    at the world model's image size (``Benchmark.render``) with the proprio the environment
    observes (``Benchmark.proprio``; (cos θ, sin θ) for the Dubins car). `goal` (2,) is drawn on
    benchmarks with a goal; None draws the benchmark's ``default_goal`` (for the Dubins car the
    middle of the spec's goal range).
    """
    bench = benchmarks.get(spec)
    seq = bench.history(spec, states, history)  # (N, K, D)
    n, d = seq.shape[0], seq.shape[-1]
    p = bench.proprio(spec, seq[:1]).shape[-1]
    if wm.proprio_dim != p:
        raise ValueError(f"encode_states renders {spec.name!r} observations with proprio of "
                         f"size {p}, but the world model expects proprio of size "
                         f"{wm.proprio_dim}")
    default = bench.default_goal(spec)
    goals = None if default is None else np.broadcast_to(
        np.asarray(default if goal is None else goal, dtype=np.float64), (n * history, 2))
    dev = wm.device
    out = []
    for lo in range(0, n, batch):
        part = seq[lo: lo + batch]
        b = part.shape[0]
        flat = part.reshape(-1, d)
        g = None if goals is None else goals[: flat.shape[0]]
        images = bench.render(spec, flat, g, size=wm.image_size)
        images = images.reshape(b, history, wm.image_size, wm.image_size, 3)
        proprio = bench.proprio(spec, part)  # (b, K, P) float32
        obs = {"image": torch.from_numpy(images).to(dev),
               "proprio": torch.from_numpy(proprio).to(dev)}
        actions = torch.zeros(b, history, wm.action_dim, device=dev)
        first = torch.zeros(b, history, dtype=torch.bool, device=dev)
        first[:, 0] = True
        state = wm.observe(obs, actions, first)
        out.append(wm.features(state)[:, -1].float().cpu())
    return torch.cat(out) if out else torch.zeros(0, wm.feature_dim)


def check_images(wm, images) -> np.ndarray:
    """(N, S, S, 3) or (S, S, 3) uint8 images of the world model's size → (N, S, S, 3) uint8.

    A wrong shape or dtype is a ValueError saying what was expected.
    """
    arr = _np(images)
    s = wm.image_size
    if arr.dtype != np.uint8:
        raise ValueError(f"images must be uint8 (values 0–255), got dtype {arr.dtype}")
    batch = arr[None] if arr.ndim == 3 else arr
    if batch.ndim != 4 or batch.shape[1:] != (s, s, 3):
        raise ValueError(f"images must be ({s}, {s}, 3) (or (N, {s}, {s}, 3)) uint8 to match "
                         f"the world model, got shape {tuple(arr.shape)}")
    return batch


@torch.no_grad()
def encode_observations(wm, images, proprio=None, *, batch: int = 256) -> torch.Tensor:
    """Features (N, F) (CPU, float32) of single observations seen as first frames.

    images (N, S, S, 3) uint8 (or one (S, S, 3)); proprio (N, P) or (P,), or None for zeros (no
    proprioceptive evidence; for the Dubins car zeros are the mean of (cos θ, sin θ) over
    headings). One posterior step from `initial` with ``is_first`` set.
    """
    imgs = check_images(wm, images)
    n = imgs.shape[0]
    if proprio is None:
        prop = np.zeros((n, wm.proprio_dim), dtype=np.float32)
    else:
        prop = np.asarray(proprio, dtype=np.float32)
        if prop.ndim == 1:
            prop = np.tile(prop, (n, 1))
        if prop.shape != (n, wm.proprio_dim) or not np.isfinite(prop).all():
            raise ValueError(f"proprio must be finite ({n}, {wm.proprio_dim}), got "
                             f"{prop.shape}")
    dev = wm.device
    out = []
    for lo in range(0, n, batch):
        im = torch.from_numpy(np.ascontiguousarray(imgs[lo: lo + batch])).to(dev)
        pr = torch.from_numpy(np.ascontiguousarray(prop[lo: lo + batch])).to(dev)
        b = im.shape[0]
        state = wm.step(wm.initial(b), torch.zeros(b, wm.action_dim, device=dev),
                        {"image": im, "proprio": pr}, torch.ones(b, dtype=torch.bool, device=dev))
        out.append(wm.features(state).float().cpu())
    return torch.cat(out)


@dataclass(frozen=True)
class FeatureSet:
    """Posterior features of whole episodes, concatenated in episode order.

    features (N, F) float32 CPU tensor; failure (N,) bool; state (N, S) float64 privileged
    states; episode (N,) int64 store episode ids; lengths (E,) rows per episode (N = Σ lengths).
    """

    features: torch.Tensor
    failure: np.ndarray
    state: np.ndarray
    episode: np.ndarray
    lengths: np.ndarray

    def __len__(self) -> int:
        return int(self.features.shape[0])

    @property
    def positions(self) -> np.ndarray:
        """(N, 2) privileged positions (x, y)."""
        return self.state[:, :2]

    def split_points(self) -> np.ndarray:
        """Row offsets (E + 1,) of the episodes."""
        return np.concatenate([[0], np.cumsum(self.lengths)])


@torch.no_grad()
def episode_features(wm, store: EpisodeStore, episodes: Sequence[int] | np.ndarray, *,
                     batch: int = 32, progress: Callable[[int], None] | None = None
                     ) -> FeatureSet:
    """Posterior features along whole episodes of `store` (detached, CPU).

    Episodes are processed `batch` at a time, padded at the end to the longest (the posterior is
    causal, so padding never changes earlier rows). `progress(n)` gets the number of episodes
    just encoded.
    """
    episodes = np.asarray(episodes, dtype=np.int64)
    if episodes.ndim != 1 or episodes.size == 0:
        raise ValueError("episodes must be a non-empty 1-D list of episode indices")
    if store.image_size != wm.image_size:
        raise ValueError(f"{store.path}: images are {store.image_size}² but the world model "
                         f"reads {wm.image_size}²")
    dev = wm.device
    feats, fails, states, ids, lengths = [], [], [], [], []
    for lo in range(0, episodes.size, batch):
        eps = [store.episode(int(i), EPISODE_KEYS) for i in episodes[lo: lo + batch]]
        lens = [len(e["is_first"]) for e in eps]
        t = max(lens)

        def pad(key: str, eps=eps, t=t) -> np.ndarray:
            rows = [np.concatenate([e[key], np.repeat(e[key][-1:], t - len(e[key]), 0)])
                    for e in eps]
            return np.stack(rows)

        obs = {k: torch.from_numpy(pad(k)).to(dev) for k in ("image", "proprio")}
        act = torch.from_numpy(pad("action")).to(dev)
        first = torch.from_numpy(pad("is_first")).to(dev)
        first[:, 1:] = False  # padding repeats the last row; never restart there
        f = wm.features(wm.observe(obs, act, first)).float().cpu()
        for k, (e, n) in enumerate(zip(eps, lens, strict=True)):
            feats.append(f[k, :n])
            fails.append(e["failure"].astype(bool))
            states.append(e["state"].astype(np.float64))
            ids.append(np.full(n, episodes[lo + k], dtype=np.int64))
            lengths.append(n)
        if progress is not None:
            progress(len(eps))
    return FeatureSet(torch.cat(feats), np.concatenate(fails), np.concatenate(states),
                      np.concatenate(ids), np.asarray(lengths, dtype=np.int64))
