"""Training examples of the diffusion policy from an `EpisodeStore`: observation and action
windows, and a batch sampler that holds the store's arrays in memory.

An example is anchored at an observation o_t of an episode with L rows (t = 0 … L−2, every row
that was followed by an action) and holds

    observations  o_{t−T_o+1} … o_t        (T_o = obs_horizon; before o_0, o_0 is repeated)
    target chunk  a_t … a_{t+H_a−1}        (H_a = action_horizon)

The store keeps o_t with a_{t−1} (row t's ``action`` produced o_t), so a_t is at row t + 1 and
the chunk is rows t+1 … t+H_a. Actions past the episode's end (row L−1 holds its last action
a_{L−2}) are filled by repeating that last action, as Chi et al. pad their sequences; the
policy thus learns to keep steering as it was when a demonstration ended, typically at the goal.
"""

from __future__ import annotations

import numpy as np

from latentshield.data.store import EpisodeStore

__all__ = ["WindowBatcher", "training_episodes", "window_rows"]


def window_rows(starts: np.ndarray, lengths: np.ndarray, obs_horizon: int,
                action_horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Global store rows of every example: → (obs rows (M, T_o), action rows (M, H_a)) int64.

    `starts` (E,) and `lengths` (E,) are episodes' first rows and row counts; episodes of one
    row (no action) give no example. See the module docstring for the windows and padding.
    """
    starts = np.asarray(starts, dtype=np.int64)
    lengths = np.asarray(lengths, dtype=np.int64)
    if starts.shape != lengths.shape or starts.ndim != 1:
        raise ValueError("starts and lengths must be 1-D arrays of equal length")
    n = np.clip(lengths - 1, 0, None)  # examples per episode: t = 0 … L−2
    if n.sum() == 0:
        return (np.zeros((0, obs_horizon), np.int64), np.zeros((0, action_horizon), np.int64))
    episode = np.repeat(np.arange(len(starts)), n)
    t = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)  # local anchor index
    first = starts[episode][:, None]
    last = (starts[episode] + lengths[episode] - 1)[:, None]
    obs = first + np.clip(t[:, None] + np.arange(-obs_horizon + 1, 1)[None], 0, None)
    act = np.minimum(first + t[:, None] + np.arange(1, action_horizon + 1)[None], last)
    return obs.astype(np.int64), act.astype(np.int64)


def training_episodes(store: EpisodeStore, demonstrations: str = "all") -> np.ndarray:
    """Indices of the episodes of `store` that train the policy (`DiffusionPolicyConfig.
    demonstrations`): all, or those whose metadata ``termination`` is ``goal_reached``.
    Raises ValueError when none is left."""
    every = np.arange(len(store), dtype=np.int64)
    if demonstrations == "all":
        return every
    if demonstrations != "successful":
        raise ValueError(f"demonstrations must be 'all' or 'successful', got {demonstrations!r}")
    ok = np.array([t == "goal_reached" for t in store.terminations()], dtype=bool)
    if not ok.any():
        raise ValueError(f"{store.path}: no episode reached the goal (metadata termination "
                         f"'goal_reached') among {len(store)}; train on all of them "
                         "(demonstrations='all') or collect more demonstrations")
    return every[ok]


class WindowBatcher:
    """Random batches of examples from `store` (all episodes, or those in `episodes`).

    Images, proprio and actions of the chosen episodes are read into memory once (a 200-episode
    64² store is about 70 MB). ``sample(batch_size)`` draws examples uniformly with replacement
    from the batcher's numpy Generator (`get_state` / `set_state` make it resumable) and returns
    ``images`` (B, T_o, S, S, 3) uint8, ``proprio`` (B, T_o, P) float32 and ``actions``
    (B, H_a, A) float32. With `random_shift` s > 0, every example's frames are shifted by the
    same random offset in [−s, s]² pixels (edges replicated), the augmentation of Chi et al.
    """

    def __init__(self, store: EpisodeStore, obs_horizon: int, action_horizon: int, *,
                 seed: int = 0, random_shift: int = 0,
                 episodes: np.ndarray | None = None) -> None:
        ep = np.arange(len(store)) if episodes is None else np.asarray(episodes, np.int64)
        starts, lengths = store.starts[ep], store.lengths[ep]
        rows = np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lengths, strict=True)]
                              ) if len(ep) else np.zeros(0, np.int64)
        # Re-index the chosen episodes contiguously in memory.
        local_starts = np.cumsum(lengths) - lengths
        self.obs_rows, self.action_rows = window_rows(local_starts, lengths, obs_horizon,
                                                      action_horizon)
        if len(self.obs_rows) == 0:
            raise ValueError(f"{store.path}: no training examples (every episode has a single "
                             "step, or there are no episodes)")
        self.images = self._read(store, "image", rows)
        self.proprio = self._read(store, "proprio", rows).astype(np.float32)
        self.actions = self._read(store, "action", rows).astype(np.float32)
        if not (np.isfinite(self.actions).all() and np.isfinite(self.proprio).all()):
            raise ValueError(f"{store.path}: non-finite actions or proprio")
        if np.abs(self.actions).max(initial=0.0) > 1.0:
            raise ValueError(f"{store.path}: actions outside [-1, 1]; the policy expects the "
                             "library's normalised actions")
        self.shift = int(random_shift)
        if self.shift:
            s = self.shift
            self.images = np.pad(self.images, ((0, 0), (s, s), (s, s), (0, 0)), mode="edge")
        self.size = store.image_size
        self.rng = np.random.default_rng(seed)

    @staticmethod
    def _read(store: EpisodeStore, key: str, rows: np.ndarray) -> np.ndarray:
        if len(rows) and np.all(np.diff(rows) == 1):
            return store.read(key, int(rows[0]), int(rows[-1]) + 1)
        return store.take(key, rows)

    def __len__(self) -> int:
        """M, the number of examples."""
        return len(self.obs_rows)

    def get_state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state

    def batch(self, index: np.ndarray) -> dict[str, np.ndarray]:
        """Examples `index` (B,) without augmentation."""
        obs = self.obs_rows[index]
        images = self.images[obs]
        if self.shift:
            s = self.shift
            images = images[:, :, s:s + self.size, s:s + self.size]
        return {"images": np.ascontiguousarray(images), "proprio": self.proprio[obs],
                "actions": self.actions[self.action_rows[index]]}

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        """A random batch (with the random shift, when enabled)."""
        index = self.rng.integers(0, len(self), batch_size)
        if not self.shift:
            return self.batch(index)
        obs = self.obs_rows[index]  # (B, T_o)
        off = self.rng.integers(0, 2 * self.shift + 1, (batch_size, 2))
        r = off[:, 0, None] + np.arange(self.size)[None]  # (B, S)
        c = off[:, 1, None] + np.arange(self.size)[None]
        images = self.images[obs[:, :, None, None], r[:, None, :, None], c[:, None, None, :]]
        return {"images": images, "proprio": self.proprio[obs],
                "actions": self.actions[self.action_rows[index]]}
