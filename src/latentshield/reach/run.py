"""Value run folders (the output of ``latentshield train-value``) and `load_value_run`.

Layout of a run folder RUN::

    RUN/config.json          format "latentshield.value", version, library version, the
                             `ValueConfig`, feature/action/constraint sizes, the world-model and
                             margin runs it was trained with (``world_model``, ``margin``: path
                             and `provenance.run_digest`), the margin's kind and δ, the nominal
                             policy (``nominal``; ``nominal_run``: path and digest of a
                             diffusion-policy run, or null), whether it is
                             constraint-conditioned, the fixed constraint (position and
                             embedding) if any, and the benchmark spec
    RUN/model.safetensors    the final actor and critic (``actor.*``, ``critic.*``)
    RUN/checkpoints/step_*/  training checkpoints (networks, targets, optimizers, replay, RNGs)
    RUN/log.jsonl            training scalars ``value/...``
    RUN/metrics.json         the evaluation against ground truth (`reach.evaluate`)

`load_value_run(RUN)` returns a `ValueRun` holding everything a filter needs — the world model,
the margin, the critic and the safety actor — loading no pickle. It refuses upstream runs whose
digest is not the recorded one (`check_value_upstreams`).
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from latentshield import __version__
from latentshield.checkpoint import (
    CheckpointError,
    list_checkpoints,
    load_module,
    read_record,
    save_module,
)
from latentshield.margins.run import load_margin
from latentshield.reach.config import ValueConfig
from latentshield.reach.ddpg import Actor, Critic

RUN_FORMAT = "latentshield.value"
RUN_VERSION = 1


@dataclass
class ValueRun:
    """A trained value run: world model, margin, critic Q and safety actor π_safe, in eval mode.

    ``conditioned`` is True for a run whose critic and actor take a constraint embedding at run
    time (anysafe eq. 7; pass one per call). ``constraint`` is what filters hand the critic and
    actor by default: always None (a conditioned run needs the caller's constraint, the others
    take none). ``margin_constraint`` is the fixed constraint embedding (1, F) the margin of a
    fixed-constraint similarity run was trained with (anysafe's centre constraint), or None.
    """

    path: Path
    record: dict[str, Any]
    config: ValueConfig
    world_model: Any
    margin: Any
    critic: Critic
    actor: Actor
    margin_constraint: torch.Tensor | None = None
    constraint: torch.Tensor | None = None

    @property
    def conditioned(self) -> bool:
        return bool(self.record["conditioned"])

    @property
    def spec(self) -> dict[str, Any] | None:
        return self.record.get("spec")

    @property
    def delta(self) -> float:
        return float(self.record.get("margin_delta", 0.0))

    def value(self, features: torch.Tensor, constraint: torch.Tensor | None = None
              ) -> torch.Tensor:
        """V(z) = min{Q(z, π(z)), ℓ(z)}: features (B, F), constraint (B, C) | (1, C) → (B,)."""
        if self.conditioned and constraint is None:
            raise ValueError("this value run is constraint-conditioned: pass a constraint")
        if not self.conditioned and constraint is not None:
            raise ValueError("this value run takes no constraint")
        c = constraint if self.conditioned else self.margin_constraint
        if c is not None and c.shape[0] == 1 and features.shape[0] > 1:
            c = c.expand(features.shape[0], -1)
        crit_c = c if self.conditioned else None
        q = self.critic.q(features, self.actor.action(features, crit_c), crit_c)
        return torch.minimum(q, self.margin(features, c))


def networks(feature_dim: int, action_dim: int, constraint_dim: int,
             hidden: tuple[int, ...]) -> nn.ModuleDict:
    return nn.ModuleDict({"actor": Actor(feature_dim, action_dim, constraint_dim, hidden),
                          "critic": Critic(feature_dim, action_dim, constraint_dim, hidden)})


def save_value_run(out: str | Path, nets: nn.ModuleDict, record: dict[str, Any]) -> Path:
    """Write ``config.json`` (`record` plus format tags) and ``model.safetensors``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_module(nets, out / "model.safetensors")
    full = {"format": RUN_FORMAT, "version": RUN_VERSION, "library_version": __version__,
            **record}
    tmp = out / "config.json.tmp"
    tmp.write_text(json.dumps(full, indent=2))
    tmp.replace(out / "config.json")
    return out


def read_value_config(run: str | Path) -> dict[str, Any]:
    """The checked ``config.json`` of a value run."""
    return read_record(Path(run) / "config.json", fmt=RUN_FORMAT, max_version=RUN_VERSION,
                       what="value run")


def check_value_upstreams(run: str | Path, record: dict[str, Any], *,
                          world_model: bool = True, margin: bool = True) -> None:
    """Refuse a value run whose world-model, margin or nominal-policy run is not the one it was
    trained with (`provenance.check_upstream`, naming both runs).

    (`load_value_run` also checks the margin against the value's world model, through
    `margins.run.load_margin`.) A run written before digests were recorded warns
    (`provenance.ProvenanceWarning`), as does a nominal-policy run that is gone (it is not
    needed to filter).
    """
    from latentshield.provenance import ProvenanceWarning, check_upstream, recorded_digest

    downstream = f"value run {run}"
    entries = {"world-model": record["world_model"], "margin": record["margin"]}
    for (what, entry), wanted in zip(entries.items(), (world_model, margin), strict=True):
        if wanted:
            check_upstream(recorded_digest(entry), entry["run"], what=what, downstream=downstream)
    nominal = record.get("nominal_run")
    if nominal is None:
        name = record.get("nominal", "none")
        if "nominal_run" not in record and name != "none":
            check_upstream(None, name, what="nominal-policy", downstream=downstream)
        return
    if not Path(nominal["run"]).exists():
        warnings.warn(f"{downstream}: its nominal-policy run {nominal['run']} is gone, so it "
                      "cannot be checked", ProvenanceWarning, stacklevel=2)
        return
    check_upstream(recorded_digest(nominal), nominal["run"], what="nominal-policy",
                   downstream=downstream)


def check_resume_upstreams(out: str | Path, record: dict[str, Any]) -> None:
    """Refuse to resume the value run `out` with other upstream runs than it started with.

    `record` is the new run's record (its ``world_model``, ``margin`` and ``nominal_run``
    entries, with digests); the ``config.json`` already in `out` holds the old one.
    """
    from latentshield.provenance import UpstreamMismatchError, recorded_digest

    if not (Path(out) / "config.json").is_file():
        return
    old = read_value_config(out)
    for key, what in (("world_model", "world-model"), ("margin", "margin"),
                      ("nominal_run", "nominal-policy")):
        before, now = old.get(key), record.get(key)
        if key not in old and key == "nominal_run":
            continue  # written before nominal runs were recorded
        was, new = recorded_digest(before), recorded_digest(now)
        if before is not None and was is None:
            continue  # written before digests were recorded: nothing to compare
        if was != new:
            old_run = (before or {}).get("run", "none")
            new_run = (now or {}).get("run", "none")
            raise UpstreamMismatchError(
                f"cannot resume value run {out}: it was started with the {what} run {old_run} "
                f"(digest {str(was)[:12]}…), not {new_run} (digest {str(new)[:12]}…); start a "
                "new run or resume with the original one")


def load_value_run(run: str | Path, device: str | torch.device = "cpu", *,
                   world_model: Any = None, margin: Any = None) -> ValueRun:
    """Load a value run; its world model and margin come from the runs it names unless given.

    Upstream runs it loads are checked against the recorded digests (`check_value_upstreams`;
    a given `world_model` / `margin` object is the caller's responsibility).
    """
    from latentshield.worldmodels.registry import load_world_model

    run = Path(run)
    record = read_value_config(run)
    check_value_upstreams(run, record, world_model=world_model is None,
                          margin=margin is None)
    try:
        config = ValueConfig.from_dict(record["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{run}/config.json: bad value config: {err}") from None
    nets = networks(int(record["feature_dim"]), int(record["action_dim"]),
                    int(record["constraint_dim"]), config.hidden)
    weights, module = run / "model.safetensors", nets
    if not weights.is_file():
        ckpts = list_checkpoints(run / "checkpoints")  # complete ones, by step (no .tmp)
        if not ckpts:
            raise CheckpointError(f"{run}: no model.safetensors and no checkpoint")
        weights, module = ckpts[-1] / "model.safetensors", _OnlineView(nets)
    load_module(module, weights, device)
    nets.to(device).eval()
    if world_model is None:
        world_model = load_world_model(record["world_model"]["run"], device)
    if margin is None:
        margin = load_margin(record["margin"]["run"], device,
                             delta=float(record.get("margin_delta", 0.0)),
                             world_model_run=record["world_model"]["run"])
    fixed = record.get("fixed_constraint")
    margin_constraint = None if fixed is None else torch.tensor(
        fixed["embedding"], dtype=torch.float32, device=device).reshape(1, -1)
    return ValueRun(run, record, config, world_model, margin, nets["critic"], nets["actor"],
                    margin_constraint)


class _OnlineView(nn.Module):
    """The online actor/critic of a DDPG checkpoint (whose state_dict also holds targets)."""

    def __init__(self, nets: nn.ModuleDict) -> None:
        super().__init__()
        self.actor = nets["actor"]
        self.critic = nets["critic"]

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        keep = {k: v for k, v in state_dict.items() if k.split(".")[0] in ("actor", "critic")}
        return super().load_state_dict(keep, strict=strict, assign=assign)


__all__ = ["RUN_FORMAT", "ValueRun", "load_value_run", "networks", "read_value_config",
           "save_value_run"]
