"""World-model features of states, images and whole episodes, computed without gradients.

Shapes: N samples, E episodes, F features, K history frames, S image side, P proprio dims.

* `encode_states(wm, spec, states (N, 3))` renders a Dubins car at each state together with a
  short straight-line history driving into it, and returns the posterior features (N, F) after
  the last frame — the way to put a grid of states (figures, ground-truth comparisons) into the
  latent space;
* `encode_observations(wm, images (N, S, S, 3))` encodes single images (e.g. constraint
  images) as the first frame of an episode (one posterior step from the initial state with
  ``is_first``), exactly how the first frame of every stored episode is encoded;
* `episode_features(wm, store, episodes)` runs the posterior along whole stored episodes and
  returns a `FeatureSet` with the labels needed to train and evaluate margins.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from latentshield.data import EpisodeStore

EPISODE_KEYS = ("image", "proprio", "action", "is_first", "state", "failure")


def straight_history(spec, states: np.ndarray, history: int) -> np.ndarray:
    """(N, 3) states → (N, K, 3): K states one time step apart driving straight (a = 0) into
    each state, the last being the state itself (exact for both integrators at a = 0)."""
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 3:
        raise ValueError(f"states must be (N, 3), got {states.shape}")
    if not np.isfinite(states).all():
        raise ValueError("states must be finite")
    if isinstance(history, bool) or not isinstance(history, int) or history < 1:
        raise ValueError(f"history must be a positive integer, got {history!r}")
    back = np.arange(history - 1, -1, -1, dtype=np.float64) * spec.speed * spec.dt  # (K,)
    heading = np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], -1)  # (N, 2)
    out = np.repeat(states[:, None, :], history, 1)
    out[:, :, :2] -= back[None, :, None] * heading[:, None, :]
    return out


@torch.no_grad()
def encode_states(wm, spec, states, *, history: int = 4, goal: Sequence[float] | None = None,
                  batch: int = 256) -> torch.Tensor:
    """Posterior features (N, F) (CPU, float32) of a Dubins car at `states` (N, 3).

    Each state is seen after a history of `history` frames driving straight into it (zero
    actions, ``is_first`` on the first frame), rendered at the world model's image size with
    proprio (cos θ, sin θ) as in the environment. `goal` (x, y) is drawn on benchmarks with a
    goal; None draws it at the middle of the spec's goal range.
    """
    from latentshield.benchmarks.dubins.render import render_batch

    if wm.proprio_dim != 2:
        raise ValueError(f"encode_states renders Dubins observations (proprio (cos θ, sin θ)), "
                         f"but the world model expects proprio of size {wm.proprio_dim}")
    seq = straight_history(spec, states, history)  # (N, K, 3)
    n = seq.shape[0]
    goals = None
    if spec.has_goal:
        g = (spec.goal_x, float(np.mean(spec.goal_y_range))) if goal is None else goal
        goals = np.broadcast_to(np.asarray(g, dtype=np.float64), (n * history, 2))
    dev = wm.device
    out = []
    for lo in range(0, n, batch):
        part = seq[lo: lo + batch]
        b = part.shape[0]
        flat = part.reshape(-1, 3)
        g = None if goals is None else goals[: flat.shape[0]]
        images = render_batch(spec, flat, g, size=wm.image_size)
        images = images.reshape(b, history, wm.image_size, wm.image_size, 3)
        proprio = np.stack([np.cos(part[..., 2]), np.sin(part[..., 2])], -1).astype(np.float32)
        obs = {"image": torch.from_numpy(images).to(dev),
               "proprio": torch.from_numpy(proprio).to(dev)}
        actions = torch.zeros(b, history, wm.action_dim, device=dev)
        first = torch.zeros(b, history, dtype=torch.bool, device=dev)
        first[:, 0] = True
        state = wm.observe(obs, actions, first)
        out.append(wm.features(state)[:, -1].float().cpu())
    if not out:
        return torch.zeros(0, wm.feature_dim)
    return torch.cat(out)


def check_images(wm, images) -> np.ndarray:
    """(N, S, S, 3) or (S, S, 3) uint8 images of the world model's size → (N, S, S, 3) uint8.

    A wrong shape or dtype is a ValueError saying what was expected.
    """
    if isinstance(images, torch.Tensor):
        images = images.detach().cpu().numpy()
    arr = np.asarray(images)
    s = wm.image_size
    if arr.dtype != np.uint8:
        raise ValueError(f"images must be uint8 (values 0–255), got dtype {arr.dtype}")
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[1:] != (s, s, 3):
        raise ValueError(f"images must be ({s}, {s}, 3) (or (N, {s}, {s}, 3)) uint8 to match "
                         f"the world model, got shape {tuple(np.asarray(images).shape)}")
    return arr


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

        obs = {"image": torch.from_numpy(pad("image")).to(dev),
               "proprio": torch.from_numpy(pad("proprio")).to(dev)}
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
