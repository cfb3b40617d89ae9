"""`SplitCritic`: the same Q(f, a[, c]) with the critic's first layer split, for sampled filters.

A sampled filter scores N candidate actions at ONE latent state: `QScorer` hands the critic the
features (and constraint) as a stride-0 expanded view of one row. A critic whose network starts
with ``Linear(cat([f, c], a))`` then recomputes the same W_x·[f, c] N times. `SplitCritic`
computes the first layer as

    h₁ = W_x·[f, c] + b  (once, one row)   +   W_a·a_i  (per sample),

followed by the rest of the critic's network unchanged, which is the same function (to float32
rounding, about 1e-6) and saves the (F + C) × H multiply-adds per sample of the widest layer.
Rows whose features are not shared (a real batch, e.g. the model-based scorer's imagined states)
take the ordinary path, so the wrapper is a drop-in `Critic` everywhere.

``dtype=torch.bfloat16`` runs the layers after the first Linear and its normalisation (hidden
Linears, normalisations, activations, the scalar head) on bfloat16 copies; the split first
layer and its normalisation stay float32, and so does the output: faster than float32 on
CPUs with AMX, at an error of about 1e-2 in Q for |Q| ≤ 1, which moves decisions that lie that
close to a threshold. `ScreenedCBFFilter` (built by `fast_cbf_filter`) removes that by
re-scoring in float32 the few samples that can change the choice, so the filter's decision is
the float32 one. Call `SplitCritic.sync()` after the wrapped critic's weights change (the
float32 path reads them live).

It wraps critics shaped like `latentshield.reach.ddpg.Critic`: an ``nn.Sequential`` ``net``
whose first module is an ``nn.Linear`` fed ``cat([features, constraint?, actions], -1)``, and a
``constraint_dim`` attribute (0 when unconditioned).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

from latentshield.filters.admissibility import cbf_feasible, cbf_margin, nearest_feasible
from latentshield.filters.base import (
    ActionSampler,
    Actor,
    Critic,
    Decision,
    check_count,
    checked_q,
    expand_rows,
)
from latentshield.filters.sampled_cbf import SampledCBFFilter
from latentshield.worldmodels.base import LatentState, WorldModel

__all__ = ["ScreenedCBFFilter", "SplitCritic", "fast_cbf_filter"]


def _shared_rows(t: torch.Tensor | None) -> bool:
    """All rows of (B, D) are one row: a stride-0 expanded view, or B == 1 (None is shared)."""
    return t is None or t.shape[0] == 1 or t.stride(0) == 0


class SplitCritic(nn.Module):
    """A `Critic` view of `critic` that computes its first layer once per shared latent state.

    critic: has ``net`` (nn.Sequential starting with nn.Linear) and ``constraint_dim``;
    action_dim: A, the trailing input columns of the first layer; dtype: None (float32, exact
    up to rounding) or a reduced precision such as ``torch.bfloat16`` for the per-sample part;
    compile: `torch.compile` the reduced-precision part (fuses each normalisation, activation
    and cast into one pass; the first call per input shape compiles, which takes seconds and
    needs a C++ compiler on CPU).
    """

    def __init__(self, critic: nn.Module, action_dim: int, *,
                 dtype: torch.dtype | None = None, compile: bool = False) -> None:
        super().__init__()
        net = getattr(critic, "net", None)
        if not isinstance(net, nn.Sequential) or len(net) < 1 or not isinstance(net[0],
                                                                              nn.Linear):
            raise TypeError("SplitCritic needs a critic whose `net` is an nn.Sequential "
                            "starting with nn.Linear")
        if not isinstance(action_dim, int) or not 1 <= action_dim < net[0].in_features:
            raise ValueError(f"action_dim must be an integer in [1, {net[0].in_features}), "
                             f"got {action_dim!r}")
        if dtype is not None and (not isinstance(dtype, torch.dtype)
                                  or not dtype.is_floating_point):
            raise ValueError(f"dtype must be a floating torch.dtype or None, got {dtype!r}")
        self.critic = critic
        self.action_dim = action_dim
        self.constraint_dim = int(getattr(critic, "constraint_dim", 0))
        self.dtype = None if dtype == torch.float32 else dtype
        if compile and self.dtype is None:
            raise ValueError("compile=True needs a reduced-precision dtype (the float32 path "
                             "reads the critic's weights live)")
        self.compile = bool(compile)
        #: rows per pass through the network when the latent is shared
        self.chunk_rows = 2048
        self._low: nn.Module | None = None
        self.sync()

    # ------------------------------------------------------------------ weights
    def sync(self) -> None:
        """Refresh the reduced-precision copy from the wrapped critic's current weights."""
        self._low = None if self.dtype is None else _LowPrecision(self.critic.net, self.dtype)
        fn = self._low
        if fn is not None and self.compile:
            fn = torch.compile(fn, dynamic=False)
        # not registered as a submodule: the compiled wrapper would alias `_low`'s parameters
        object.__setattr__(self, "_low_fn", fn)

    # ------------------------------------------------------------------ the Critic protocol
    def q(self, features: torch.Tensor, actions: torch.Tensor,
          constraint: torch.Tensor | None = None) -> torch.Tensor:
        """features (B, F), actions (B, A), constraint (B, C) | (1, C) | None → Q (B,) float32.

        When every row of `features` (and of `constraint`) is the same row (a stride-0
        expanded view or B == 1), the feature part of the first layer is computed once.
        """
        net = self.critic.net
        first: nn.Linear = net[0]
        b = actions.shape[0]
        if actions.shape[-1] != self.action_dim:
            raise ValueError(f"actions must have {self.action_dim} columns, got "
                             f"{tuple(actions.shape)}")
        if self.constraint_dim == 0:
            if constraint is not None:
                raise ValueError("this critic takes no constraint")
        elif constraint is None:
            raise ValueError(f"this critic needs a constraint (B, {self.constraint_dim})")
        shared = _shared_rows(features) and _shared_rows(constraint)
        x = features[:1] if shared else features
        if constraint is not None:
            c = constraint[:1] if shared else constraint
            if c.shape[0] == 1 and x.shape[0] > 1:
                c = c.expand(x.shape[0], -1)
            x = torch.cat([x, c], -1)
        w_x = first.weight[:, :-self.action_dim]
        h_x = nn.functional.linear(x.float(), w_x, first.bias)  # (1 or B, H) float32
        # addmm: a skinny (B, A) @ (A, H) product through linear() is much slower on CPU.
        w_a = first.weight[:, -self.action_dim:].t().contiguous()
        actions = actions.float()
        # Row chunks keep each layer's activations in cache.
        step = self.chunk_rows if shared else b
        outs = []
        for lo in range(0, b, step):
            h = torch.addmm(h_x if shared else h_x[lo:lo + step], actions[lo:lo + step], w_a)
            if self._low is None:
                for layer in list(net)[1:]:
                    h = layer(h)
            else:
                h = self._low_fn(h)
            outs.append(h)
        out = outs[0] if len(outs) == 1 else torch.cat(outs)
        return out.reshape(b, -1)[:, 0].float()

    def forward(self, features: torch.Tensor, actions: torch.Tensor,
                constraint: torch.Tensor | None = None) -> torch.Tensor:
        """Same as `q`."""
        return self.q(features, actions, constraint)


class _LowPrecision(nn.Module):
    """The modules after the first Linear of a critic's ``net`` in a reduced precision.

    Modules before the first hidden Linear (the first layer's normalisation and activation) run
    in float32; the activation is then rounded to `dtype` and everything after it (hidden
    Linears, normalisations, activations and the scalar head: copies in `dtype`, ReLUs in
    place) runs in `dtype`. Output float32; the error is ~1e-2 in Q.
    """

    def __init__(self, net: nn.Sequential, dtype: torch.dtype) -> None:
        super().__init__()
        layers = [nn.ReLU(inplace=True) if isinstance(m, nn.ReLU) else m
                  for m in list(net)[1:]]
        linear = [i for i, m in enumerate(layers) if isinstance(m, nn.Linear)]
        if not linear:
            raise TypeError("SplitCritic needs a critic with more than one Linear layer")
        start = linear[0] if len(linear) > 1 else len(layers)
        self.head = copy.deepcopy(nn.Sequential(*layers[:start]))
        self.body = copy.deepcopy(nn.Sequential(*layers[start:])).to(dtype)
        self.dtype = dtype
        self.eval().requires_grad_(False)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        h = self.head(h)
        return self.body(h.to(self.dtype)).float() if len(self.body) else h


class ScreenedCBFFilter(SampledCBFFilter):
    """A model-free sampled CBF that scores in reduced precision and decides in float32.

    Each step scores every sample with `fast` (e.g. a bfloat16 `SplitCritic`), and V(z) =
    Q(z, π_safe) and Q(z, a_nom) with `critic` (float32). The executed action is the feasible
    sample nearest the nominal, so only samples nearer than the answer matter: walking the
    samples from the nearest, a fast CBF margin (score minus threshold) above `band` is taken
    as feasible, one below −band as infeasible, and the samples within `band` (or non-finite)
    before the first surely-feasible one are re-scored in float32, `confirm_chunk` at a time in
    order of distance, stopping at the first feasible one. When the fast critic errs by less
    than `band` (bfloat16: ~1e-2 · |Q|), the executed action is the float32 filter's.

    The surely-feasible sample that is executed is confirmed in float32 too; should it fail
    (the fast critic erred by more than `band`), the step is decided on float32 scores of all
    samples. `FilterInfo.n_feasible` counts on the fast scores, replaced by the float32 ones
    where re-scored. `last_refined` holds how many samples the last call re-scored. ``band=0``
    decides on the fast scores (only exact ties and the executed sample re-scored).
    """

    kind = "sampled_cbf"

    def __init__(self, world_model: WorldModel, critic: Critic, fast: Critic, actor: Actor, *,
                 eps: float, alpha: float, sampler: ActionSampler | None = None,
                 band: float = 0.02, confirm_chunk: int = 64, constraint: Any = None) -> None:
        if not isinstance(band, int | float) or not band >= 0:
            raise ValueError(f"band must be a non-negative number, got {band!r}")
        check_count("confirm_chunk", confirm_chunk)
        super().__init__(world_model, critic, actor, eps=eps, alpha=alpha, sampler=sampler,
                         constraint=constraint)
        self.fast = fast
        self.band = float(band)
        self.confirm_chunk = confirm_chunk
        self.last_refined = 0

    def _exact(self, features: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        k = actions.shape[0]
        return checked_q(self.critic, expand_rows(features, k), actions,
                         expand_rows(self._constraint, k))

    def _choose(self, state: LatentState, features: torch.Tensor, nominal: torch.Tensor,
                safe: torch.Tensor) -> Decision:
        samples = self._samples(self.sampler, nominal, safe)
        n = samples.shape[0]
        q_nom, v = self._exact(features, torch.stack([nominal, safe])).unbind()
        margin = cbf_margin(checked_q(self.fast, expand_rows(features, n), samples,
                                      expand_rows(self._constraint, n)), v, self.alpha, self.eps)
        # the samples from the nearest to the farthest; ties keep the lower index first
        order = torch.argsort((samples - nominal).square().sum(-1), stable=True)
        m = margin[order]
        finite = torch.isfinite(m)
        sure = finite & (m > self.band)
        first_sure = int(sure.to(torch.uint8).argmax()) if bool(sure.any()) else n
        unsure = (~finite | (m.abs() <= self.band))[:first_sure]
        candidates = order[:first_sure][unsure]
        pick: int | None = None
        value = v
        refined = 0
        for lo in range(0, int(candidates.numel()), self.confirm_chunk):
            index = candidates[lo:lo + self.confirm_chunk]
            q = self._exact(features, samples[index])
            refined += int(index.numel())
            feasible = cbf_feasible(q, v, self.alpha, self.eps)
            margin[index] = cbf_margin(q, v, self.alpha, self.eps)
            if bool(feasible.any()):
                k = int(feasible.to(torch.uint8).argmax())
                pick, value = int(index[k]), q[k]
                break
        if pick is None and first_sure < n:
            pick = int(order[first_sure])
            value = self._exact(features, samples[pick:pick + 1])[0]
            refined += 1
            if not bool(cbf_feasible(value[None], v, self.alpha, self.eps)[0]):
                # the fast critic erred by more than the band: decide on float32 scores
                q = self._exact(features, samples)
                refined += n
                feasible = cbf_feasible(q, v, self.alpha, self.eps)
                margin = cbf_margin(q, v, self.alpha, self.eps)
                pick = nearest_feasible(samples, feasible, nominal)
                value = v if pick is None else q[pick]
        self.last_refined = refined
        return self._decision(samples, safe, pick, value, q_nom, v,
                              (torch.isfinite(margin) & (margin >= 0)).sum())


def fast_cbf_filter(world_model: WorldModel, critic: Critic, actor: Actor, *, eps: float,
                    alpha: float, action_dim: int | None = None,
                    sampler: ActionSampler | None = None, precision: str = "bfloat16",
                    band: float = 0.02, constraint: Any = None,
                    compile: bool = False) -> SampledCBFFilter:
    """A model-free `SampledCBFFilter` scoring through `SplitCritic`.

    precision "float32": the split critic alone (the same decisions as the plain critic, to
    float32 rounding); "bfloat16": `ScreenedCBFFilter` with a bfloat16 split critic, the
    float32 split critic confirming the samples within `band` of the threshold that are nearer
    the nominal than the first surely-feasible one; compile: `torch.compile` the bfloat16
    split critic (`SplitCritic`).
    """
    a = int(action_dim if action_dim is not None else world_model.action_dim)
    exact = SplitCritic(critic, a)
    if precision == "float32":
        return SampledCBFFilter(world_model, exact, actor, eps=eps, alpha=alpha,
                                sampler=sampler, constraint=constraint)
    if precision == "bfloat16":
        fast = SplitCritic(critic, a, dtype=torch.bfloat16, compile=compile)
        return ScreenedCBFFilter(world_model, exact, fast, actor, eps=eps, alpha=alpha,
                                 sampler=sampler, band=band, constraint=constraint)
    raise ValueError(f"precision must be 'float32' or 'bfloat16', got {precision!r}")
