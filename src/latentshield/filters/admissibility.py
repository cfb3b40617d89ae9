"""The sampled discrete-time CBF test and the nearest-feasible choice, as pure functions.

latent-cbf-paper eq. (10)–(11): a sample a_i is admissible when

    Q(z, a_i) − ε ≥ α · (V(z) − ε),      V(z) = Q(z, π_safe(z)),

and the filter executes the admissible sample nearest (Euclidean) to the nominal action, or
π_safe when none is admissible.

The test is written in this *additive* form on purpose. The ratio form ``Q(z, a) / V(z) ≥ α``
found in some research code flips its meaning when V(z) < 0: it then accepts actions *worse*
than the safety policy and rejects better ones. In the additive form, when V(z) < ε the
right-hand side α(V − ε) is negative and the test still reads "the deficit below ε shrinks to at
most α times the current deficit", so only actions better than a fixed fraction of the way from
V(z) to ε pass (and, for α < 1, π_safe itself fails, leaving the empty-set fallback to eq. 11).
"""

from __future__ import annotations

import math
from typing import Any

import torch


def cbf_margin(q: torch.Tensor, v: torch.Tensor | float, alpha: float,
               eps: float) -> torch.Tensor:
    """How far each sample clears the CBF test: ``(q − ε) − α (v − ε)``.

    q: (N,) scores of the samples; v: () the value V(z) of the current state; alpha in [0, 1];
    eps finite. Returns (N,); a sample is feasible when its margin is finite and ≥ 0. A NaN v
    gives every sample a margin of −inf (or NaN), a non-finite q a non-finite margin.
    """
    q = torch.as_tensor(q)
    if q.ndim != 1:
        raise ValueError(f"q must have shape (N,), got {tuple(q.shape)}")
    v = torch.as_tensor(v, dtype=q.dtype, device=q.device)
    if v.ndim != 0:
        raise ValueError(f"v must be a scalar (shape ()), got {tuple(v.shape)}")
    check_alpha_eps(alpha, eps)
    rhs = torch.zeros((), dtype=q.dtype, device=q.device) if alpha == 0 else alpha * (v - eps)
    rhs = torch.where(torch.isnan(v), torch.full_like(rhs, math.inf), rhs)
    return (q - eps) - rhs


def cbf_feasible(q: torch.Tensor, v: torch.Tensor | float, alpha: float,
                 eps: float) -> torch.Tensor:
    """Which samples satisfy ``q − ε ≥ α (v − ε)``.

    q: (N,) scores of the samples; v: () the value V(z) of the current state; alpha in [0, 1];
    eps finite. Returns (N,) bool. A non-finite q, or a NaN v, is never feasible.
    """
    margin = cbf_margin(q, v, alpha, eps)
    return torch.isfinite(torch.as_tensor(q)) & (margin >= 0)


def cbf_threshold(v: float, alpha: float, eps: float) -> float:
    """The score a sample needs to pass the CBF test: ε + α (V(z) − ε)."""
    return eps + (alpha * (v - eps) if alpha else 0.0)


def nearest_feasible(samples: torch.Tensor, feasible: torch.Tensor,
                     nominal: torch.Tensor) -> int | None:
    """Index of the feasible sample nearest (Euclidean) to the nominal, or None if none is.

    samples (N, A), feasible (N,) bool, nominal (A,). Ties go to the lowest index.
    """
    if samples.ndim != 2:
        raise ValueError(f"samples must have shape (N, A), got {tuple(samples.shape)}")
    n, a = samples.shape
    if feasible.shape != (n,) or feasible.dtype != torch.bool:
        raise ValueError(f"feasible must be a bool tensor of shape ({n},), got "
                         f"{feasible.dtype} {tuple(feasible.shape)}")
    if nominal.shape != (a,):
        raise ValueError(f"nominal must have shape ({a},), got {tuple(nominal.shape)}")
    if n == 0:
        return None
    dist = (samples - nominal).square().sum(-1)
    dist = torch.where(feasible, dist, torch.full_like(dist, math.inf))
    index = torch.argmin(dist)
    index_value, ok = torch.stack([index, feasible[index].long()]).tolist()
    return int(index_value) if ok else None


def is_finite_real(value: Any) -> bool:
    """Whether `value` is a finite int or float (a bool is not)."""
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)


def check_alpha(alpha: Any) -> float:
    """The CBF rate α, checked here and nowhere else: a real number in [0, 1]. → float.

    α = 1 admits only actions at least as good as π_safe's (Q ≥ V); α = 0 is the plain
    threshold Q ≥ ε; in between, the decay rate of eq. (10)."""
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be a number in [0, 1], got {alpha!r}")
    return float(alpha)


def check_eps(eps: Any, *, monitor: bool = False) -> float:
    """The filter margin ε, checked here and nowhere else: a finite real number. → float.

    monitor: also accept −inf, the least-restrictive filter's "never intervene" (a monitor)."""
    if not (is_finite_real(eps) or (monitor and isinstance(eps, float) and eps == -math.inf)):
        raise ValueError(f"eps must be a finite number{' or -inf' if monitor else ''}, "
                         f"got {eps!r}")
    return float(eps)


def check_alpha_eps(alpha: Any, eps: Any) -> None:
    """`check_alpha` and `check_eps` (`ValueError` unless 0 ≤ α ≤ 1 and ε is finite)."""
    check_alpha(alpha)
    check_eps(eps)
