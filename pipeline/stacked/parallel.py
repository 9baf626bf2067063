"""A group's runs split over worker processes, one stacked trainer of one thread in each.

Why processes and not threads: a bf16 stacked update costs about the same
per run whatever the group size K (47-48 run-steps/s on one thread for
K = 1, 3 and 9, ``benchmarks/train_speed_stacked.py``), and its small
elementwise kernels (batch norm, dropout, casts, Adam) scale poorly over
intra-op threads. So ``train.workers: 2`` on 2 cores trains two halves of
the group, each on one thread, about twice as fast as one process on both.

What a run learns does not depend on the split: a run trained alone or
inside a group of any size comes out bit-identical
(tests/test_stacked.py), and each run keeps its own seed, sampler and
generator. The model folders of ``workers: 1`` and ``workers: 2`` are
byte-identical (tests/test_train_group.py).

Contract: :func:`train_group_in_workers` takes the dataset folder (each
worker reads it; the dataset is not pickled through a pipe) and returns the
same :class:`~pipeline.train.TrainResult` list as
:func:`pipeline.stacked.train_group`, in the order of ``specs``; each
``algo`` is built here by ``make_algo`` (the same config and scalers as
:func:`pipeline.stacked.export_run` builds) and loads the modules the worker
saved (``save_model`` / ``load_model``), so ``model.d3`` comes out
byte-identical to the one-process stage's. Worker i checkpoints into ``checkpoints/part-<i>``:
a killed stage resumes every part from its own checkpoint (a changed split
changes the parts' fingerprints, and they start over, with a warning). A
worker dies with the stage (``PR_SET_PDEATHSIG``), so no orphan writes a
checkpoint that a resumed stage also writes. A failing or killed worker
raises :class:`TrainWorkerError` naming the runs of its part.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import tempfile
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline.runs import RunSpec
from pipeline.stacked.options import StackedConfig, available_cores
from pipeline.stage import DataError
from pipeline.train import TrainConfig, TrainResult
from pipeline.workspace import Workspace

_PR_SET_PDEATHSIG = 1


class TrainWorkerError(DataError):
    """A training worker failed or died: names its runs (checkpoints are kept; rerun to resume)."""


def partition(n_runs: int, workers: int) -> list[range]:
    """``n_runs`` run indices in at most ``workers`` contiguous parts whose sizes differ by at most one."""
    n = max(1, min(workers, n_runs))
    sizes = [n_runs // n + (1 if i < n_runs % n else 0) for i in range(n)]
    starts = [sum(sizes[:i]) for i in range(n)]
    return [range(s, s + size) for s, size in zip(starts, sizes, strict=True)]


@dataclass(frozen=True)
class PartJob:
    """One worker's share of a group (picklable: the worker reads the dataset itself)."""

    index: int
    dataset_dir: str
    specs: tuple[RunSpec, ...]
    cfg: TrainConfig
    workspace: Workspace
    checkpoints: str
    options: StackedConfig
    export_dir: str  # where the worker saves each run's modules for the parent to load


def _die_with_parent() -> None:
    """SIGKILL this worker when the process that started it dies (Linux; elsewhere a no-op)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return


def _init_worker(parent: int) -> None:
    _die_with_parent()
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group; the parent stops the pool


Stats = tuple[np.ndarray, np.ndarray]  # the observation scaler's mean and std


def _train_part(job: PartJob) -> tuple[list[TrainResult], list[Stats]]:
    """In a worker: train this part's runs stacked, save each run's modules (networks, targets, Adam
    states), return the results without their algos, and the observation statistics each was built with."""
    from pipeline.augment import read_dataset
    from pipeline.stacked.group import train_group

    if job.index > 0:
        os.environ["PIPELINE_PROGRESS"] = "0"  # one progress bar per stage: the first part's
    dataset = read_dataset(Path(job.dataset_dir))
    results = train_group([dataset] * len(job.specs), job.specs, job.cfg, job.workspace, Path(job.checkpoints), job.options)
    out, stats = [], []
    for spec, result in zip(job.specs, results, strict=True):
        result.algo.save_model(str(Path(job.export_dir) / f"{spec.run}.pt"))
        scaler = result.algo.config.observation_scaler  # the statistics train_group built the run with
        stats.append((np.asarray(scaler.mean), np.asarray(scaler.std)))
        out.append(replace(result, algo=None))
    return out, stats


def _rebuild(job: PartJob, spec: RunSpec, result: TrainResult, stats: Stats) -> TrainResult:
    """The run's d3rlpy algo, built here as :func:`pipeline.stacked.export_run` builds it, with the worker's modules."""
    import torch

    from pipeline.train import make_algo

    with torch.random.fork_rng():  # make_algo initialises weights that are overwritten: leave the global RNG alone
        algo = make_algo(job.cfg, spec, job.workspace, *stats)
    algo.load_model(str(Path(job.export_dir) / f"{spec.run}.pt"))
    algo.set_grad_step(result.total_steps)
    return replace(result, algo=algo)


@dataclass(frozen=True)
class WorkerLayout:
    """How a phase's runs are spread: ``parts`` (run index ranges, one process each) of ``threads`` threads."""

    parts: list[range]
    threads: int


def worker_layout(n_runs: int, workers: int, torch_threads: int) -> WorkerLayout:
    """The one place the split is decided. ``torch_threads: n`` gives every one of up to ``workers`` processes
    n threads; ``0`` shares out the cores this process is given (:func:`available_cores`): no more processes
    than cores, and their threads between them."""
    if torch_threads:
        return WorkerLayout(partition(n_runs, workers), torch_threads)
    cores = available_cores()
    parts = partition(n_runs, min(workers, cores))
    return WorkerLayout(parts, max(1, cores // len(parts)))


def train_group_in_workers(
    dataset_dir: Path,
    specs: list[RunSpec],
    cfg: TrainConfig,
    workspace: Workspace,
    checkpoints: Path,
    options: StackedConfig,
    workers: int,
) -> list[TrainResult]:
    """Train ``specs`` on ``dataset_dir`` as :func:`worker_layout` splits them, one spawned process per part;
    results in ``specs`` order."""
    layout = worker_layout(len(specs), workers, options.torch_threads)
    parts, threads = layout.parts, layout.threads
    ctx = multiprocessing.get_context("spawn")  # the stage has trained or imported torch threads: no fork
    results: list[TrainResult] = []
    with tempfile.TemporaryDirectory(prefix="train-export-") as export_dir:
        jobs = [
            PartJob(
                index=i,
                dataset_dir=str(dataset_dir),
                specs=tuple(specs[j] for j in part),
                cfg=cfg,
                workspace=workspace,
                checkpoints=str(Path(checkpoints) / f"part-{i}"),
                options=replace(options, torch_threads=threads),
                export_dir=export_dir,
            )
            for i, part in enumerate(parts)
        ]
        with ProcessPoolExecutor(len(jobs), mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(_train_part, job) for job in jobs]
            for job, future in zip(jobs, futures, strict=True):
                names = ", ".join(s.run for s in job.specs)
                try:
                    part_results, part_stats = future.result()
                except BrokenProcessPool as exc:
                    raise TrainWorkerError(
                        f"train: the worker of runs {names} died (killed or out of memory); "
                        f"its checkpoints in {job.checkpoints} are kept: rerun to resume"
                    ) from exc
                except Exception as exc:
                    raise TrainWorkerError(f"train: the worker of runs {names} failed: {type(exc).__name__}: {exc}") from exc
                results += [_rebuild(job, spec, r, st) for spec, r, st in zip(job.specs, part_results, part_stats, strict=True)]
    return results
