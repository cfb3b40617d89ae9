"""World-model evaluation on held-out episodes: reconstruction, open-loop prediction, probes.

Metrics (images compared in [0, 1], mean over pixels and channels):

* ``recon_mse`` — decoding the posterior features of held-out windows;
* ``open_loop_mse`` {"1", "8", "16"} — posterior over a context of ``context`` frames, then
  prior (imagined) steps under the true actions; the MSE of the frame predicted k steps ahead;
* ``probe_r2`` — a small MLP trained on frozen posterior features of training episodes to
  predict the privileged state, R² on held-out episodes, per target: the store's benchmark's
  `probe_targets` (Dubins: "x", "y", "cos", "sin"; PushT: the agent's and block's positions
  and the block's angle), or each state component ("state_0", …) of a store without a spec.

Works with any `WorldModel` that has ``decode``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from latentshield.data import EpisodeStore, WindowSampler
from latentshield.worldmodels.base import index_state


def _windows(store: EpisodeStore, episodes: np.ndarray, n: int, length: int, seed: int,
             keys: Sequence[str]) -> dict[str, np.ndarray]:
    sampler = WindowSampler(store, n, length, seed=seed, keys=keys, episodes=episodes)
    return sampler.sample()


def _obs(arrays: dict[str, np.ndarray], device: torch.device, sl=slice(None)):
    obs = {"image": torch.from_numpy(arrays["image"][:, sl]).to(device),
           "proprio": torch.from_numpy(arrays["proprio"][:, sl]).to(device)}
    act = torch.from_numpy(arrays["action"][:, sl]).to(device)
    first = torch.from_numpy(arrays["is_first"][:, sl]).to(device)
    return obs, act, first


@torch.no_grad()
def open_loop(model, arrays: dict[str, np.ndarray], context: int, horizon: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """(true, predicted) frames (B, horizon, S, S, 3) in [0, 1] after `context` observed frames.

    Row t of a window holds o_t and a_{t-1}; the k-th imagined step uses a_{context+k-2}, the
    action stored with the frame it predicts.
    """
    dev = model.device
    obs, act, first = _obs(arrays, dev, slice(0, context))
    post = model.observe(obs, act, first)
    state = index_state(post, (slice(None), -1))
    actions = torch.from_numpy(arrays["action"]).to(dev)
    preds = []
    for k in range(horizon):
        state = model.imagine(state, actions[:, context + k])
        preds.append(model.decode(model.features(state))["image"])
    pred = torch.stack(preds, 1).cpu().numpy()
    true = arrays["image"][:, context: context + horizon].astype(np.float32) / 255.0
    return true, pred


@torch.no_grad()
def posterior_features(model, arrays: dict[str, np.ndarray], batch: int = 64) -> torch.Tensor:
    """Posterior features (N, T, F) of windows, computed `batch` windows at a time."""
    out = []
    n = len(arrays["image"])
    for i in range(0, n, batch):
        part = {k: v[i: i + batch] for k, v in arrays.items()}
        obs, act, first = _obs(part, model.device)
        out.append(model.features(model.observe(obs, act, first)).cpu())
    return torch.cat(out)


def probe_targets(store: EpisodeStore, states: np.ndarray) -> dict[str, np.ndarray]:
    """The probe's targets by name, each (…,), from privileged states (…, D) of `store`: its
    benchmark's `probe_targets`, or the raw components of a store whose spec no registered
    benchmark reads (or that has none)."""
    from latentshield import benchmarks
    from latentshield.benchmarks.base import raw_probe_targets

    try:
        spec = benchmarks.spec_from_dict(store.spec)
    except (KeyError, NotImplementedError, TypeError, ValueError):
        return raw_probe_targets(states)
    return benchmarks.get(spec).probe_targets(spec, states)


def _stacked(targets: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack(list(targets.values()), -1).astype(np.float32).reshape(
        -1, len(targets))


def r2_score(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """Per-column coefficient of determination 1 − SSE/SST, (N, K) → (K,)."""
    sse = ((y_true - y_pred) ** 2).sum(0)
    sst = ((y_true - y_true.mean(0)) ** 2).sum(0)
    return 1.0 - sse / np.maximum(sst, 1e-12)


def fit_probe(x_train: torch.Tensor, y_train: torch.Tensor, *, hidden: int = 256,
              epochs: int = 60, lr: float = 1e-3, seed: int = 0) -> nn.Module:
    """A 2-layer SiLU MLP regressing standardised targets from frozen features (full batch)."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    ym, ys = y_train.mean(0), y_train.std(0) + 1e-6
    net = nn.Sequential(nn.Linear(x_train.shape[1], hidden), nn.SiLU(), nn.Linear(hidden, hidden),
                        nn.SiLU(), nn.Linear(hidden, y_train.shape[1]))
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    xn, yn = (x_train - mu) / sd, (y_train - ym) / ys
    n = len(xn)
    for _ in range(epochs):
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, 256):
            idx = perm[i: i + 256]
            loss = (net(xn[idx]) - yn[idx]).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    class Probe(nn.Module):
        def forward(self, x):  # noqa: D401 - tiny wrapper
            return net((x - mu) / sd) * ys + ym

    return Probe().eval()


def evaluate_world_model(model, store: EpisodeStore, *, train_episodes: np.ndarray,
                         heldout_episodes: np.ndarray, context: int = 5,
                         horizons: Sequence[int] = (1, 8, 16), n_windows: int = 64,
                         probe_windows: int = 256, probe_length: int = 16, seed: int = 0,
                         figure: str | Path | None = None) -> dict[str, Any]:
    """The metrics of the module docstring; also writes the open-loop figure if asked."""
    model.eval()
    keys = ("image", "proprio", "action", "is_first", "state")
    horizon = max(horizons)
    held = _windows(store, heldout_episodes, n_windows, context + horizon, seed, keys)
    true, pred = open_loop(model, held, context, horizon)
    open_loop_mse = {str(h): float(((true[:, h - 1] - pred[:, h - 1]) ** 2).mean())
                     for h in horizons}
    feats = posterior_features(model, held)
    with torch.no_grad():
        recon = model.decode(feats.to(model.device))["image"].cpu().numpy()
    recon_mse = float(((recon - held["image"].astype(np.float32) / 255.0) ** 2).mean())

    tr = _windows(store, train_episodes, probe_windows, probe_length, seed + 1, keys)
    te = _windows(store, heldout_episodes, max(probe_windows // 4, 8), probe_length, seed + 2,
                  keys)
    f_tr = posterior_features(model, tr).reshape(-1, model.feature_dim)
    f_te = posterior_features(model, te).reshape(-1, model.feature_dim)
    targets = probe_targets(store, tr["state"])
    names = list(targets)
    y_tr = torch.from_numpy(_stacked(targets))
    y_te = _stacked(probe_targets(store, te["state"]))
    probe = fit_probe(f_tr, y_tr, seed=seed)
    with torch.no_grad():
        r2 = r2_score(y_te, probe(f_te).numpy())
    metrics = {
        "recon_mse": recon_mse,
        "open_loop_mse": open_loop_mse,
        "probe_r2": {k: float(v) for k, v in zip(names, r2, strict=True)},
        "context": context,
        "n_windows": int(len(held["image"])),
        "probe_points": {"train": int(len(f_tr)), "heldout": int(len(f_te))},
    }
    if figure is not None:
        from latentshield.eval.plots import plot_open_loop

        plot_open_loop(held["image"][0] / 255.0, true[0], pred[0], context, figure)
    return metrics
