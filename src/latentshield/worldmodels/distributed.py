"""Data-parallel training under ``torchrun``: which rank, which device, the process group, DDP.

``torchrun --nproc_per_node N`` starts N processes and sets ``WORLD_SIZE`` (N × nodes), ``RANK``
(global) and ``LOCAL_RANK`` (on this node) in each. `Ranks.from_env` reads them (a plain run is
rank 0 of 1). With more than one process, a CUDA device named without an index (``cuda``) becomes
``cuda:LOCAL_RANK`` in each process (`rank_device`): every rank drives its own GPU, which NCCL
requires; an explicit index is refused, since all ranks would share it. `init` then calls
``torch.cuda.set_device`` and starts the process group (nccl on CUDA, gloo on CPU), and `wrap`
builds ``DistributedDataParallel`` with ``device_ids=[index]`` on CUDA.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Ranks:
    """rank (global), local_rank (on this node) and world (the number of processes)."""

    rank: int = 0
    local_rank: int = 0
    world: int = 1

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> Ranks:
        """The ranks torchrun set in `env` (default ``os.environ``); LOCAL_RANK defaults to RANK."""
        env = os.environ if env is None else env
        rank = int(env.get("RANK", "0"))
        out = cls(rank=rank, local_rank=int(env.get("LOCAL_RANK", str(rank))),
                  world=int(env.get("WORLD_SIZE", "1")))
        if out.world < 1 or not 0 <= out.rank < out.world or out.local_rank < 0:
            raise ValueError(f"inconsistent torchrun ranks: RANK={out.rank}, "
                             f"LOCAL_RANK={out.local_rank}, WORLD_SIZE={out.world}")
        return out


def rank_device(device: torch.device | str, ranks: Ranks) -> torch.device:
    """The device this rank trains on: ``cuda`` → ``cuda:LOCAL_RANK`` when world > 1; a CPU or
    a single-process device unchanged; an indexed CUDA device with world > 1 a ValueError."""
    device = torch.device(device)
    if ranks.world == 1 or device.type != "cuda":
        return device
    if device.index is not None:
        raise ValueError(f"under torchrun every rank takes its own GPU (cuda:LOCAL_RANK); pass "
                         f"the device as 'cuda', not {str(device)!r}")
    return torch.device("cuda", ranks.local_rank)


def init(device: torch.device, ranks: Ranks) -> None:
    """Start the process group (once) for `ranks.world` > 1; on CUDA first select the device."""
    if ranks.world == 1 or torch.distributed.is_initialized():
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.distributed.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")


def wrap(model: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """`model` in DistributedDataParallel, bound to its GPU on CUDA."""
    ids = [device.index] if device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
