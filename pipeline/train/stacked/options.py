"""Execution options of the stacked trainer: device, precision, threads, ``torch.compile``.

These choose *how* a group of runs is computed, not *what* is learnt
(:class:`pipeline.train.config.TD3PlusBCHyperparams` and :class:`pipeline.train.runs.RunSpec` hold
that). Precision is the exception that changes numbers: bf16 autocast runs
the matrix products in bfloat16 (fp32 weights, optimiser, batch norm and
losses), so the resolved precision is part of a group's checkpoint
fingerprint.

bf16 pays only where the hardware multiplies bf16 natively: on CPU the AMX
tiles or AVX512-BF16 (``amx_bf16`` / ``avx512_bf16`` in ``/proc/cpuinfo``;
one (9, 256, 334) x (334, 256) product: 3.1 ms fp32, 0.55 ms bf16 on the
2-core AMX machine), on CUDA a GPU that reports bf16 support.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import torch

from pipeline.core.config import ConfigError, check

PRECISIONS = ("auto", "fp32", "bf16")
_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@dataclass(frozen=True)
class StackedConfig:
    """How a stacked group is computed (the ``train.stacked`` options)."""

    precision: str = "auto"  # auto: bf16 where the CPU/GPU multiplies bf16 natively, else fp32
    device: str = "cpu"  # cpu | cuda | cuda:N
    torch_threads: int = 1  # n threads; 0: one per core this process may use (slow when another process shares them)
    compile: bool = False  # torch.compile the loss computations (see benchmarks/train_speed_stacked.py)

    def validate(self, prefix: str = "train.stacked") -> None:
        check(self.precision in PRECISIONS, f"{prefix}.precision", f"must be one of {list(PRECISIONS)}, got {self.precision!r}")
        check(
            re.fullmatch(r"cpu|cuda(:\d+)?", self.device) is not None,
            f"{prefix}.device",
            f"must be cpu, cuda or cuda:N, got {self.device!r}",
        )
        check(self.torch_threads >= 0, f"{prefix}.torch_threads", f"must be >= 0, got {self.torch_threads}")


def cpu_bf16_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> tuple[str, ...]:
    """The bf16 matrix flags this CPU advertises (``amx_bf16``, ``avx512_bf16``); empty if none or unknown."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return ()
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.partition(":")[2].split())
    return tuple(f for f in _BF16_FLAGS if f in flags)


def bf16_supported(device: str) -> bool:
    """Whether ``device`` multiplies bf16 natively (not through fp32 emulation)."""
    if device.startswith("cuda"):
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return bool(cpu_bf16_flags())


def resolve_precision(options: StackedConfig, prefix: str = "train.stacked") -> str:
    """``fp32`` or ``bf16``: ``auto`` picks bf16 where supported; an explicit bf16 without support is an error."""
    supported = bf16_supported(options.device)
    if options.precision == "auto":
        return "bf16" if supported else "fp32"
    if options.precision == "bf16" and not supported:
        what = "GPU" if options.device.startswith("cuda") else "CPU (no amx_bf16/avx512_bf16 flag)"
        raise ConfigError(f"{prefix}.precision: bf16 requested but this {what} has no native bf16 matrix unit")
    return options.precision


def resolve_device(options: StackedConfig, prefix: str = "train.stacked") -> torch.device:
    if options.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"{prefix}.device: {options.device} requested but torch sees no CUDA device")
    return torch.device(options.device)


def resolve_threads(options: StackedConfig) -> int:
    """Torch intra-op threads: ``torch_threads``, or the cores this process is given.

    Given cores: ``OMP_NUM_THREADS`` where set (a cluster task's CPUs: Ray sets
    it, and so does :mod:`pipeline.cluster.task`, to the experiment's
    ``num_cpus``), else every core this process may run on. Two processes
    that each take every core run several times slower than one (the
    threads' barriers wait on each other), and the thread count changes the
    reduction order: the same run on 1 and 2 threads is not bit-identical.
    """
    if options.torch_threads:
        return options.torch_threads
    return available_cores()


def available_cores() -> int:
    """``OMP_NUM_THREADS`` if it is a positive integer, else the cores of this process's affinity mask."""
    given = os.environ.get("OMP_NUM_THREADS", "").strip()
    if given.isdigit() and int(given) > 0:
        return int(given)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
