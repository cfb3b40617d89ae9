"""ε from data: the filters' safety buffer set from the learned value's own scale.

ε in the least-restrictive test Q(z, a_nom) ≥ ε and in the CBF test Q(z, a) − ε ≥ α(V(z) − ε)
absorbs the value's errors near its zero level. A fixed ε means nothing on its own: a learned
margin ℓ ∈ [−1, 1] has no units, and on dubins-gap the GP margin is ≈ 0.15 in the 0.3 m gap, so
ε = 0.2 closes the gap the task must pass through, and every filter then turns the car away.

The data say how close to failure the task has to go. For each *safe, goal-reaching* episode e
of a set of task demonstrations (the nominal policy's training data), run the world model's
posterior along it and take the demonstration's *clearance* — the smallest score the filters
would give its own actions::

    c_e = min_t Q(z_t, a_t)          (a_t: the action taken at o_t, the store's a of o_{t+1})

A least-restrictive filter with ε ≤ c_e lets demonstration e through unchanged. The filters'
ε is then a low quantile of the clearances, times a factor::

    ε = max(floor, scale · quantile_q({c_e})),   q = 0.25, scale = 1, floor = 0 by default

so at least 1 − q of the safe demonstrations would pass the least-restrictive test untouched,
and the buffer has the value's own scale (`data_eps`). Unsafe demonstrations are not used: their
clearance is what the filter must refuse. A quantile at or below 0 means the value judges that
many *safe* demonstrations unsafe; ε then stays at the floor (0: no buffer, never an inverted
one) and the result says it was clipped.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["clearances", "data_eps", "eps_from_clearances"]


def eps_from_clearances(clearance: Sequence[float] | np.ndarray, *, quantile: float = 0.25,
                        scale: float = 1.0, floor: float | None = 0.0) -> float:
    """ε = max(floor, scale · quantile_q(clearance)) (linear interpolation between order
    statistics); `floor` None: no floor."""
    c = np.asarray(clearance, dtype=np.float64).reshape(-1)
    if c.size == 0:
        raise ValueError("no clearances: need at least one safe, goal-reaching demonstration")
    if not np.all(np.isfinite(c)):
        raise ValueError("clearances must be finite")
    if isinstance(quantile, bool) or not isinstance(quantile, int | float) \
            or not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile!r}")
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not scale > 0 \
            or not np.isfinite(scale):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    raw = float(scale * np.quantile(c, quantile))
    if floor is None:
        return raw
    if isinstance(floor, bool) or not isinstance(floor, int | float) or not np.isfinite(floor):
        raise ValueError(f"floor must be None or a finite number, got {floor!r}")
    return max(float(floor), raw)


@torch.no_grad()
def clearances(value_run: Any, store: Any, episodes: Sequence[int] | None = None, *,
               batch: int = 32) -> dict[str, Any]:
    """Per safe, goal-reaching episode of `store` (an `EpisodeStore` or its path; all episodes
    by default) the clearance c_e = min_t Q(z_t, a_t) under `value_run`.

    → {"clearance": (E,) array, "episodes": (E,) indices used, "n_episodes": episodes read,
    "n_unsafe": unsafe ones skipped, "n_no_goal": safe ones that did not reach the goal}.
    """
    from latentshield.data.store import store_context
    from latentshield.margins.encode import episode_features

    with store_context(store) as st:
        idx = np.arange(len(st)) if episodes is None else np.asarray(episodes, dtype=np.int64)
        if idx.size == 0:
            raise ValueError(f"{st.path}: no episodes")
        keep, n_unsafe, n_no_goal = [], 0, 0
        failure, ends = st.read("failure"), st.terminations()
        for i in idx.tolist():
            lo, n = int(st.starts[i]), int(st.lengths[i])
            if failure[lo:lo + n].any():
                n_unsafe += 1
            elif ends[i] != "goal_reached":
                n_no_goal += 1
            else:
                keep.append(i)
        if not keep:
            raise ValueError(f"{st.path}: none of its {idx.size} episodes is safe and reaches "
                             "the goal; ε cannot be set from it")
        fs = episode_features(value_run.world_model, st, keep, batch=batch)
        actions = [st.episode(i, ["action"])["action"] for i in keep]
    wm = value_run.world_model
    c = value_run.constraint
    critic_c = None
    if getattr(value_run.critic, "constraint_dim", 0):
        if c is None:
            raise ValueError("the value run is constraint-conditioned; it needs a constraint")
        critic_c = torch.as_tensor(c, dtype=torch.float32, device=wm.device).reshape(1, -1)
    out = []
    rows = fs.split_points()
    for k, act in enumerate(actions):
        # o_t comes with a_{t-1}: the action taken at o_t is the one stored with o_{t+1}
        f = fs.features[rows[k]:rows[k + 1] - 1].to(wm.device)
        a = torch.as_tensor(act[1:], dtype=torch.float32, device=wm.device)
        cc = None if critic_c is None else critic_c.expand(f.shape[0], -1)
        out.append(float(value_run.critic.q(f, a, cc).min()))
    return {"clearance": np.asarray(out), "episodes": np.asarray(keep),
            "n_episodes": int(idx.size), "n_unsafe": n_unsafe, "n_no_goal": n_no_goal}


def data_eps(value_run: Any, store: Any, *, quantile: float = 0.25, scale: float = 1.0,
             floor: float = 0.0, episodes: Sequence[int] | None = None) -> dict[str, Any]:
    """`clearances` of `store` under `value_run`, then `eps_from_clearances`.

    → {"eps", "raw" (before the floor), "clipped", "quantile", "scale", "floor",
    "clearance_quantiles" (5/25/50/75/95 %), "n_used", "n_unsafe", "n_no_goal"}.
    """
    c = clearances(value_run, store, episodes)
    raw = eps_from_clearances(c["clearance"], quantile=quantile, scale=scale, floor=None)
    eps = eps_from_clearances(c["clearance"], quantile=quantile, scale=scale, floor=floor)
    ps = (0.05, 0.25, 0.5, 0.75, 0.95)
    qs = np.quantile(c["clearance"], ps)
    return {"eps": eps, "raw": raw, "clipped": bool(raw < floor), "floor": float(floor),
            "quantile": float(quantile), "scale": float(scale),
            "clearance_quantiles": {f"p{int(p * 100)}": float(v)
                                    for p, v in zip(ps, qs, strict=True)},
            "n_used": int(c["clearance"].size), "n_unsafe": c["n_unsafe"],
            "n_no_goal": c["n_no_goal"]}
