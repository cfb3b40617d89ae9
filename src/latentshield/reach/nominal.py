"""Nominal policies inside imagination: action chunks from the reset observation.

latent-cbf-paper §9.3 mixes nominal-policy episodes into reachability learning: the nominal
policy sees the *real* observation an imagined episode starts from (the last frame of its reset
window) and its action chunk is executed open loop in imagination. A `ChunkNominal` maps that
window — numpy arrays (N, T, ...) with keys ``image``, ``proprio`` (and ``state`` when the
store has it) — to chunks (N, H, A) in [-1, 1].

`DiffusionNominal` wraps a trained diffusion policy (batched DDIM sampling on the window's last
``obs_horizon`` frames). `load_nominal(NAME)` resolves the command-line name: ``none`` or the
path of a diffusion-policy run / checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch


@runtime_checkable
class ChunkNominal(Protocol):
    """window (N, T, ...) arrays → action chunks (N, H, A) float32 in [-1, 1]."""

    name: str

    def __call__(self, window: Mapping[str, np.ndarray]) -> np.ndarray: ...


class DiffusionNominal:
    """Batched action chunks of a trained `DiffusionPolicy` from the reset windows."""

    def __init__(self, policy, *, seed: int = 0) -> None:
        self.policy = policy
        self.name = str(getattr(policy, "name", "diffusion"))
        self._generator = torch.Generator().manual_seed(int(seed))

    def __call__(self, window: Mapping[str, np.ndarray]) -> np.ndarray:
        cfg = self.policy.config
        images = np.asarray(window["image"])
        proprio = np.asarray(window["proprio"], dtype=np.float32)
        if images.ndim != 5 or images.shape[2:] != (cfg.image_size, cfg.image_size, 3):
            raise ValueError(f"the diffusion policy needs ({cfg.image_size}², 3) images, got "
                             f"window images of shape {images.shape}")
        k = cfg.obs_horizon
        if images.shape[1] < k:  # repeat the first frame, as the policy does at episode start
            pad = k - images.shape[1]
            images = np.concatenate([np.repeat(images[:, :1], pad, 1), images], 1)
            proprio = np.concatenate([np.repeat(proprio[:, :1], pad, 1), proprio], 1)
        dev = self.policy.device
        with torch.no_grad():
            chunk = self.policy.model.sample(
                torch.from_numpy(np.ascontiguousarray(images[:, -k:])).to(dev),
                torch.from_numpy(np.ascontiguousarray(proprio[:, -k:])).to(dev),
                generator=self._generator, inference_steps=self.policy.inference_steps,
                eta=self.policy.eta)
        return np.clip(chunk.float().cpu().numpy(), -1.0, 1.0).astype(np.float32)


def extend_chunk(chunk: np.ndarray, length: int) -> np.ndarray:
    """(N, H, A) → (N, length, A): cut, or hold the last action for the missing steps."""
    if chunk.ndim != 3 or chunk.shape[1] < 1:
        raise ValueError(f"action chunks must be (N, H ≥ 1, A), got {chunk.shape}")
    if chunk.shape[1] >= length:
        return chunk[:, :length]
    pad = np.repeat(chunk[:, -1:], length - chunk.shape[1], 1)
    return np.concatenate([chunk, pad], 1)


def load_nominal(name: str | None, *, device: str | torch.device = "cpu", seed: int = 0
                 ) -> ChunkNominal | None:
    """``none`` / None → None; a diffusion-policy run or checkpoint path → `DiffusionNominal`."""
    if name is None or str(name).lower() == "none":
        return None
    path = Path(name)
    if not path.exists():
        raise ValueError(f"unknown nominal policy {name!r}: give 'none' or the path of a "
                         "trained diffusion-policy run (latentshield train-policy)")
    from latentshield.policies.diffusion.policy import load_diffusion_policy

    return DiffusionNominal(load_diffusion_policy(path, device=device, seed=seed), seed=seed)


__all__ = ["ChunkNominal", "DiffusionNominal", "extend_chunk", "load_nominal"]
