"""How a filter scores candidate actions: model-free Q(z, a) or model-based V(f_z(z, a)).

Both scorers return, with the scores, V(z) = Q(z, π_safe(z)) of the *current* state computed by
the same critic at the same precision, so that the CBF test compares like with like.

* `QScorer` (model-free, latent-cbf-paper eq. 10): scores = Q(z, a_i), all N samples and the
  safe action in ONE critic call with the features expanded to (N + 1, F).
* `ImaginedValueScorer` (model-based, latent-cbf-paper §6.2 / anysafe eq. 8): imagines
  z'_i = f_z(z, a_i) with the world model and scores V(z'_i) = Q(z'_i, π_safe(z'_i)), in chunks
  of `chunk_size` samples so that thousands of samples fit in memory.

`autocast` (e.g. ``torch.bfloat16``) runs the networks under `torch.autocast`; on CPUs with AMX
this is several times faster, at the price of ~3 significant digits in the scores, which moves
decisions that lie within about 1e-2 of a threshold. Off by default.
"""

from __future__ import annotations

import contextlib

import torch

from latentshield.filters.base import Actor, Critic, checked_action, checked_q, expand_rows
from latentshield.worldmodels.base import LatentState, WorldModel


def _autocast(device: torch.device, dtype: torch.dtype | None):
    return (contextlib.nullcontext() if dtype is None
            else torch.autocast(device_type=device.type, dtype=dtype))


def _check_dtype(autocast: torch.dtype | None) -> None:
    if autocast is not None and not isinstance(autocast, torch.dtype):
        raise ValueError(f"autocast must be a torch.dtype or None, got {autocast!r}")


class QScorer:
    """Model-free scores Q(z, a) from one batched critic call."""

    model_based = False

    def __init__(self, critic: Critic, *, autocast: torch.dtype | None = None) -> None:
        _check_dtype(autocast)
        self.critic = critic
        self.autocast = autocast

    def __call__(self, state: LatentState, features: torch.Tensor, actions: torch.Tensor,
                 safe: torch.Tensor, constraint: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """features (1, F), actions (N, A), safe (A,), constraint (1, C) | None →
        (Q(z, actions) (N,), Q(z, safe) ())."""
        rows = torch.cat([actions, safe[None]])
        n = rows.shape[0]
        with _autocast(features.device, self.autocast):
            q = checked_q(self.critic, expand_rows(features, n), rows, expand_rows(constraint, n))
        return q[:-1], q[-1]


class ImaginedValueScorer:
    """Model-based scores V(f_z(z, a)) = Q(z', π_safe(z')), imagined in chunks."""

    model_based = True

    def __init__(self, world_model: WorldModel, critic: Critic, actor: Actor, *,
                 chunk_size: int | None = 1024, autocast: torch.dtype | None = None) -> None:
        if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
            raise ValueError(f"chunk_size must be a positive integer or None, got {chunk_size!r}")
        _check_dtype(autocast)
        self.world_model = world_model
        self.critic = critic
        self.actor = actor
        self.chunk_size = chunk_size
        self.autocast = autocast

    def __call__(self, state: LatentState, features: torch.Tensor, actions: torch.Tensor,
                 safe: torch.Tensor, constraint: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """state (1,), features (1, F), actions (N, A), safe (A,), constraint (1, C) | None →
        (V(f_z(z, actions)) (N,), Q(z, safe) ())."""
        wm = self.world_model
        n = actions.shape[0]
        chunk = n if self.chunk_size is None else self.chunk_size
        scores = []
        with _autocast(features.device, self.autocast):
            for start in range(0, n, chunk):
                a = actions[start:start + chunk]
                b = a.shape[0]
                # expand (no copy): a backend writing into its input state in place would raise.
                nxt = wm.imagine({k: expand_rows(v, b) for k, v in state.items()}, a)
                f_next = wm.features(nxt)
                if f_next.shape != (b, features.shape[-1]):
                    raise RuntimeError(f"world_model.features returned shape "
                                       f"{tuple(f_next.shape)} for {b} imagined states")
                c = expand_rows(constraint, b)
                a_next, _ = checked_action(self.actor, f_next, c, actions.shape[-1])
                scores.append(checked_q(self.critic, f_next, a_next, c))
            v = checked_q(self.critic, features, safe[None], constraint)[0]
        empty = torch.zeros(0, device=features.device)
        return (torch.cat(scores) if scores else empty), v
