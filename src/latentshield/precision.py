"""Whether a device runs bfloat16 natively, for the defaults that choose a precision.

bfloat16 autocast halves a CPU world model's step on an Intel CPU with AMX (or AVX512-BF16), but
a CPU without bfloat16 instructions emulates it, far slower than float32 (docs/pipeline.md).
`native_bfloat16` answers from the CPU's flags (Linux ``/proc/cpuinfo``: ``amx_bf16`` or
``avx512_bf16``; elsewhere oneDNN's own check) and, on CUDA, from `torch.cuda.is_bf16_supported`.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch

__all__ = ["BF16_CPU_FLAGS", "cpu_flags", "native_bfloat16"]

#: CPU flags (``/proc/cpuinfo``) of native bfloat16 arithmetic
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> frozenset[str] | None:
    """The first processor's flags in `cpuinfo`, or None where the file cannot be read."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


@functools.cache
def _cpu_native() -> bool:
    flags = cpu_flags()
    if flags is not None:
        return any(f in flags for f in BF16_CPU_FLAGS)
    try:  # not Linux: oneDNN's check (true with AVX512 too, where it is emulated but fast)
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def native_bfloat16(device: str | torch.device = "cpu") -> bool:
    """Whether `device` computes in bfloat16 natively (so that autocast to it is a speed-up)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        return _cpu_native()
    return False
