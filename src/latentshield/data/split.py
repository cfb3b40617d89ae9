"""The split of a store's episodes into training and held-out ones."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DataSplit:
    """Train / held-out episodes of a store: the last `holdout` episodes are held out."""

    n_episodes: int
    holdout: int

    @classmethod
    def of(cls, n_episodes: int, fraction: float) -> DataSplit:
        holdout = max(1, math.ceil(fraction * n_episodes))
        if holdout >= n_episodes:
            raise ValueError(f"a store of {n_episodes} episodes is too small to hold out "
                             f"{holdout} for evaluation")
        return cls(n_episodes, holdout)

    @property
    def train(self) -> np.ndarray:
        return np.arange(self.n_episodes - self.holdout)

    @property
    def heldout(self) -> np.ndarray:
        return np.arange(self.n_episodes - self.holdout, self.n_episodes)
