"""Device selection under torchrun (`worldmodels.distributed`, issue 17 point 6): each rank its
own GPU from LOCAL_RANK, set before the process group starts; a two-GPU run marked ``gpu``."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from latentshield.worldmodels import distributed
from latentshield.worldmodels.distributed import Ranks, rank_device

HERE = Path(__file__).resolve().parent


def test_ranks_from_the_torchrun_environment():
    assert Ranks.from_env({}) == Ranks(0, 0, 1)
    # node 1 of 2, 4 GPUs each: global rank 6 is local rank 2
    assert Ranks.from_env({"RANK": "6", "LOCAL_RANK": "2", "WORLD_SIZE": "8"}) == Ranks(6, 2, 8)
    assert Ranks.from_env({"RANK": "1", "WORLD_SIZE": "2"}) == Ranks(1, 1, 2)
    with pytest.raises(ValueError, match="inconsistent"):
        Ranks.from_env({"RANK": "2", "WORLD_SIZE": "2"})


def test_each_rank_takes_the_gpu_of_its_local_rank():
    two = Ranks(rank=3, local_rank=1, world=4)
    assert rank_device("cuda", two) == torch.device("cuda", 1)
    assert rank_device("cpu", two) == torch.device("cpu")
    assert rank_device("cuda", Ranks()) == torch.device("cuda")  # one process: as given
    assert rank_device("cuda:1", Ranks()) == torch.device("cuda", 1)
    with pytest.raises(ValueError, match="cuda:LOCAL_RANK"):
        rank_device("cuda:0", two)


def test_init_sets_the_device_before_the_process_group(monkeypatch):
    calls = []
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: False)
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: calls.append(("set_device", d)))
    monkeypatch.setattr(torch.distributed, "init_process_group",
                        lambda backend: calls.append(("init", backend)))
    distributed.init(torch.device("cuda", 1), Ranks(1, 1, 2))
    assert calls == [("set_device", torch.device("cuda", 1)), ("init", "nccl")]
    calls.clear()
    distributed.init(torch.device("cpu"), Ranks(1, 1, 2))
    assert calls == [("init", "gloo")]
    calls.clear()
    distributed.init(torch.device("cuda"), Ranks())
    assert calls == []


def test_wrap_binds_ddp_to_the_rank_gpu(monkeypatch):
    seen = {}

    def fake_ddp(model, device_ids=None):
        seen["ids"] = device_ids
        return model

    monkeypatch.setattr(torch.nn.parallel, "DistributedDataParallel", fake_ddp)
    distributed.wrap(torch.nn.Linear(1, 1), torch.device("cuda", 3))
    assert seen["ids"] == [3]
    distributed.wrap(torch.nn.Linear(1, 1), torch.device("cpu"))
    assert seen["ids"] is None


@pytest.mark.gpu
@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two CUDA devices")
def test_two_gpu_torchrun_trains(tmp_path):
    from latentshield.data import collect

    store = tmp_path / "store"
    collect("dubins-anysafe", "random", episodes=8, out=store, max_steps=20, seed=0,
            env_overrides={"image_size": 16})
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(port),
           str(HERE / "ddp_worker.py"), str(store), str(tmp_path / "ddp"), "3", "cuda"]
    env = {**os.environ, "PYTHONPATH": str(HERE)}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "ddp" / "model.safetensors").is_file()
