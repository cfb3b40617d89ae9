"""Margin metrics along trajectories, as pure functions (latent-cbf-paper §9.5, Table 8).

* Classification: a state is predicted safe when ℓ ≥ 0 and a failure when ℓ < 0
  (F_z = {z : ℓ(z) < 0}), compared with the privileged failure labels. As in Table 8 the
  *positive* class is **safe**: tp = predicted safe and safe, fp = predicted safe but failed,
  tn = predicted failure and failed, fn = predicted failure but safe; ``f1`` is the F1 of the safe
  class (the papers' 0.981 / 0.991), ``f1_failure`` that of the failure class.
* Smoothness: per trajectory max_t |ℓ(z_{t+1}) − ℓ(z_t)|, then mean and std over trajectories
  (trajectories of one step have no difference and are left out).
* Magnitude: the mean of |ℓ| over every step.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def _np(x: Any, dtype=None) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def confusion(margins: Any, failure: Any) -> dict[str, int]:
    """margins (N,), failure (N,) bool → {"tp", "fp", "tn", "fn"} with safe as positive."""
    m, f = _np(margins, np.float64), _np(failure, bool)
    if m.shape != f.shape or m.ndim != 1:
        raise ValueError(f"margins {m.shape} and failure {f.shape} must be equal 1-D shapes")
    pred_safe, safe = m >= 0, ~f
    return {"tp": int((pred_safe & safe).sum()), "fp": int((pred_safe & ~safe).sum()),
            "tn": int((~pred_safe & ~safe).sum()), "fn": int((~pred_safe & safe).sum())}


def f1_from_confusion(c: dict[str, int], positive: str = "safe") -> float:
    """F1 of the safe (default) or the failure class; NaN when that class never occurs in
    either the labels or the predictions."""
    if positive == "safe":
        tp, fp, fn = c["tp"], c["fp"], c["fn"]
    elif positive == "failure":
        tp, fp, fn = c["tn"], c["fn"], c["fp"]
    else:
        raise ValueError(f"positive must be 'safe' or 'failure', got {positive!r}")
    denom = 2 * tp + fp + fn
    return 2 * tp / denom if denom else float("nan")


def max_step_changes(margins: Any, lengths: Any) -> np.ndarray:
    """Per trajectory max_t |ℓ_{t+1} − ℓ_t|: margins (N,) in trajectory order, lengths (E,)
    → (E′,) for the E′ trajectories with at least two steps."""
    m, lens = _np(margins, np.float64), _np(lengths, np.int64)
    if m.ndim != 1 or lens.ndim != 1 or int(lens.sum()) != m.shape[0] or (lens < 0).any():
        raise ValueError(f"lengths (sum {int(lens.sum())}) must split the {m.shape[0]} margins")
    segments = np.split(m, np.cumsum(lens)[:-1])
    return np.asarray([float(np.abs(np.diff(seg)).max()) for seg in segments if seg.size >= 2],
                      dtype=np.float64)


def trajectory_metrics(margins: Any, failure: Any, lengths: Any) -> dict[str, Any]:
    """All the module's metrics for margins (N,) along trajectories of `lengths` (E,)."""
    m = _np(margins, np.float64)
    c = confusion(m, failure)
    jumps = max_step_changes(m, lengths)
    n = max(m.size, 1)
    return {
        "f1": f1_from_confusion(c, "safe"),
        "f1_failure": f1_from_confusion(c, "failure"),
        "accuracy": (c["tp"] + c["tn"]) / n,
        "confusion": c,
        "confusion_fraction": {k: v / n for k, v in c.items()},
        "smoothness_mean": float(jumps.mean()) if jumps.size else float("nan"),
        "smoothness_std": float(jumps.std()) if jumps.size else float("nan"),
        "abs_margin_mean": float(np.abs(m).mean()) if m.size else float("nan"),
        "n_trajectories": int(_np(lengths).size),
        "n_steps": int(m.size),
        "failure_fraction": float(_np(failure, bool).mean()) if m.size else float("nan"),
    }
