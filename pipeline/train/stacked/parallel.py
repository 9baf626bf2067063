"""A group's runs split over worker processes, one stacked trainer of one thread in each.

Why processes and not threads: a bf16 stacked update costs about the same
per run whatever the group size K (47-48 run-steps/s on one thread for
K = 1, 3 and 9, ``benchmarks/train_speed_stacked.py``), and its small
elementwise kernels (batch norm, dropout, casts, Adam) scale poorly over
intra-op threads. So ``train.execution.workers: 2`` on 2 cores trains two halves of
the group, each on one thread, about twice as fast as one process on both.

What a run learns does not depend on the split: a run trained alone or
inside a group of any size comes out bit-identical
(tests/test_stacked.py), and each run keeps its own seed, sampler and
generator. The model folders of ``workers: 1`` and ``workers: 2`` are
byte-identical (tests/test_train_group.py).

Contract: :func:`train_group_in_workers` takes the dataset folder (each
worker reads it; the dataset is not pickled through a pipe) and returns the
same :class:`~pipeline.train.d3rlpy_backend.TrainResult` list as
:func:`pipeline.train.stacked.train_group`, in the order of ``specs``; each
``algo`` is built here by ``make_algo`` (the same config and scalers as
:func:`pipeline.train.stacked.export_run` builds) and loads the modules the worker
saved (``save_model`` / ``load_model``), so ``model.d3`` comes out
byte-identical to the one-process stage's. Worker i checkpoints into ``checkpoints/part-<i>``:
a killed stage resumes every part from its own checkpoint (a changed split
changes the parts' fingerprints, and they start over, with a warning). A
worker dies with the stage (``PR_SET_PDEATHSIG``), so no orphan writes a
checkpoint that a resumed stage also writes. A failing or killed worker
raises :class:`TrainWorkerError` naming the runs of its part.

Odd groups on two workers (:func:`handover_step`). Parts of m + 1 and m runs
would leave one core idle for the last 1/(m + 1) of the stage. Instead the
larger part trains all m + 1 runs to half the steps, then hands its last run
to the other worker (:func:`pipeline.train.stacked.group.split_group`: that run's
rows of every stacked tensor, its generators and sampler state, as the
checkpoint of a one-run group) and goes on with m; the other worker trains
its m runs to the end, then the handed-over run from half way. Both workers
then carry m + 1/2 runs' steps (McNaughton's wrap-around schedule). The
handed-over run comes out bit-identical, since a run's numbers depend on no
other run and a resumed run equals an uninterrupted one. The head of part 0
checkpoints into ``part-0/head`` and the handed-over run into ``part-1/tail``.
"""

from __future__ import annotations

import ctypes
import math
import multiprocessing
import os
import signal
import tempfile
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.errors import DataError
from pipeline.core.files import WriteError
from pipeline.core.workspace import Workspace
from pipeline.train.config import TD3PlusBCHyperparams
from pipeline.train.d3rlpy_backend import TrainResult
from pipeline.train.runs import RunSpec
from pipeline.train.stacked.options import StackedConfig, available_cores

_PR_SET_PDEATHSIG = 1


class TrainWorkerError(DataError):
    """A training worker failed or died: names its runs (checkpoints are kept; rerun to resume)."""


def partition(n_runs: int, workers: int) -> list[range]:
    """``n_runs`` run indices in at most ``workers`` contiguous parts whose sizes differ by at most one."""
    n = max(1, min(workers, n_runs))
    sizes = [n_runs // n + (1 if i < n_runs % n else 0) for i in range(n)]
    starts = [sum(sizes[:i]) for i in range(n)]
    return [range(s, s + size) for s, size in zip(starts, sizes, strict=True)]


SplitInto = tuple[tuple[tuple[int, ...], str], ...]  # (indices into a job's specs, checkpoint folder) per part


@dataclass(frozen=True)
class PartJob:
    """One worker's share of a group (picklable: the worker reads the dataset itself)."""

    index: int
    dataset_dir: str
    specs: tuple[RunSpec, ...]
    cfg: TD3PlusBCHyperparams
    workspace: Workspace
    checkpoints: str
    options: StackedConfig
    export_dir: str  # where the worker saves each run's modules for the parent to load
    # With split_at > 0: train specs to that step only, then hand them on (split_group) as
    # (indices into specs, checkpoint folder) pairs; the job returns the step it resumed from.
    split_at: int = 0
    split_into: SplitInto = field(default=())

    def names(self) -> str:
        return ", ".join(s.run for s in self.specs)


def _die_with_parent() -> None:
    """SIGKILL this worker when the process that started it dies (Linux; elsewhere a no-op)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return


_PARENT_PROGRESS: str | None = None  # the stage's PIPELINE_PROGRESS, for the jobs of part 0


def _init_worker(parent: int, progress: str | None) -> None:
    global _PARENT_PROGRESS
    _die_with_parent()
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group; the parent stops the pool
    _PARENT_PROGRESS = progress


def _show_progress(job: PartJob) -> None:
    """One progress bar per stage: part 0's jobs draw theirs, the others' stay quiet (a worker may run both)."""
    value = _PARENT_PROGRESS if job.index == 0 else "0"
    if value is None:
        os.environ.pop("PIPELINE_PROGRESS", None)
    else:
        os.environ["PIPELINE_PROGRESS"] = value


Stats = tuple[np.ndarray, np.ndarray]  # the observation scaler's mean and std


def _train_part(job: PartJob) -> tuple[list[TrainResult], list[Stats]]:
    """In a worker: train this part's runs stacked, save each run's modules (networks, targets, Adam
    states), return the results without their algos, and the observation statistics each was built with."""
    from pipeline.dataset.relabel import read_dataset
    from pipeline.train.stacked.group import train_group

    _show_progress(job)
    dataset = read_dataset(Path(job.dataset_dir))
    results = train_group([dataset] * len(job.specs), job.specs, job.cfg, job.workspace, Path(job.checkpoints), job.options)
    out, stats = [], []
    for spec, result in zip(job.specs, results, strict=True):
        result.algo.save_model(str(Path(job.export_dir) / f"{spec.run}.pt"))
        scaler = result.algo.config.observation_scaler  # the statistics train_group built the run with
        stats.append((np.asarray(scaler.mean), np.asarray(scaler.std)))
        out.append(replace(result, algo=None))
    return out, stats


def _split_part(job: PartJob) -> int:
    """In a worker: train this part's runs to ``job.split_at`` and hand them on; the step it resumed from."""
    from pipeline.dataset.relabel import read_dataset
    from pipeline.train.stacked.group import split_group

    _show_progress(job)
    dataset = read_dataset(Path(job.dataset_dir))
    parts = [(runs, Path(folder)) for runs, folder in job.split_into]
    datasets = [dataset] * len(job.specs)
    return split_group(datasets, job.specs, job.cfg, job.workspace, Path(job.checkpoints), job.split_at, parts, job.options)


def _rebuild(job: PartJob, spec: RunSpec, result: TrainResult, stats: Stats) -> TrainResult:
    """The run's d3rlpy algo, built here as :func:`pipeline.train.stacked.export_run` builds it, with the worker's modules."""
    import torch

    from pipeline.train.d3rlpy_backend import make_algo

    with torch.random.fork_rng():  # make_algo initialises weights that are overwritten: leave the global RNG alone
        algo = make_algo(job.cfg, spec, job.workspace, *stats, job.options.device)
    algo.load_model(str(Path(job.export_dir) / f"{spec.run}.pt"))
    algo.set_grad_step(result.total_steps)
    return replace(result, algo=algo)


def part_folders(checkpoints: Path, n_parts: int) -> list[Path]:
    """Every checkpoint folder :func:`train_group_in_workers` may use for ``n_parts`` parts, nested ones first."""
    parts = [Path(checkpoints) / f"part-{i}" for i in range(n_parts)]
    return [parts[0] / "head", parts[-1] / "tail", *parts] if n_parts == 2 else parts


def hands_over(parts: Sequence[range]) -> bool:
    """Whether :func:`train_group_in_workers` hands a run over: two parts of m + 1 and m runs, m >= 1."""
    return len(parts) == 2 and len(parts[0]) == len(parts[1]) + 1 > 1


def handover_step(cfg: TD3PlusBCHyperparams) -> int | None:
    """Where an odd group's larger part hands its last run on: the multiple of the epoch and checkpoint
    intervals nearest half of ``n_steps``; ``None`` when none lies strictly inside (too few steps to split)."""
    unit = math.lcm(cfg.n_steps_per_epoch, cfg.checkpoint_every_steps)
    step = round(cfg.n_steps / 2 / unit) * unit
    return step if 0 < step < cfg.n_steps else None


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
    cfg: TD3PlusBCHyperparams,
    workspace: Workspace,
    checkpoints: Path,
    options: StackedConfig,
    workers: int,
) -> list[TrainResult]:
    """Train ``specs`` on ``dataset_dir`` as :func:`worker_layout` splits them, one spawned process per part
    (two parts of m + 1 and m runs with the hand-over of the module docstring); results in ``specs`` order."""
    layout = worker_layout(len(specs), workers, options.torch_threads)
    parts, threads = layout.parts, layout.threads
    ctx = multiprocessing.get_context("spawn")  # the stage has trained or imported torch threads: no fork
    by_run: dict[int, TrainResult] = {}
    with tempfile.TemporaryDirectory(prefix="train-export-") as export_dir:

        def job(index: int, runs: Sequence[int], folder: Path, split_at: int = 0, split_into: SplitInto = ()) -> PartJob:
            return PartJob(
                index=index,
                dataset_dir=str(dataset_dir),
                specs=tuple(specs[j] for j in runs),
                cfg=cfg,
                workspace=workspace,
                checkpoints=str(folder),
                options=replace(options, torch_threads=threads),
                export_dir=export_dir,
                split_at=split_at,
                split_into=split_into,
            )

        folders = part_folders(checkpoints, len(parts))[-len(parts) :]
        at = handover_step(cfg)
        handover = at is not None and hands_over(parts)
        # (job, the spec indices of its runs): the head job hands its runs on and has no results itself.
        later: list[tuple[PartJob, list[int]]] = []
        if handover and at is not None:
            keep, moved = list(parts[0])[:-1], parts[0][-1]
            tail = folders[1] / "tail"
            into = ((tuple(range(len(keep))), str(folders[0])), ((len(keep),), str(tail)))
            first = [(job(0, parts[0], folders[0] / "head", at, into), []), (job(1, parts[1], folders[1]), list(parts[1]))]
            later = [(job(0, keep, folders[0]), keep), (job(1, [moved], tail), [moved])]
        else:
            first = [(job(i, part, folders[i]), list(part)) for i, part in enumerate(parts)]
        progress = os.environ.get("PIPELINE_PROGRESS")
        with ProcessPoolExecutor(len(first), mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(), progress)) as pool:
            pending: dict[Future[Any], tuple[PartJob, list[int]]] = {
                pool.submit(_split_part if j.split_at else _train_part, j): (j, runs) for j, runs in first
            }
            head_start = 0
            order = {id(j): i for i, (j, _) in enumerate([*first, *later])}
            errors: list[tuple[int, TrainWorkerError]] = []  # every part runs to its end; the first part's is raised
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    part, runs = pending.pop(future)
                    try:
                        output = _result(part, future)
                    except TrainWorkerError as exc:
                        errors.append((order[id(part)], exc))
                        continue
                    if part.split_at:
                        head_start = int(output)
                        for j, later_runs in later:  # part 0's rest first: it takes the worker the head freed
                            pending[pool.submit(_train_part, j)] = (j, later_runs)
                        continue
                    part_results, part_stats = output
                    for k, spec, r, st in zip(runs, part.specs, part_results, part_stats, strict=True):
                        by_run[k] = _rebuild(part, spec, r, st)
            if errors:
                raise min(errors, key=lambda e: e[0])[1]
        if handover:
            moved_run = parts[0][-1]  # trained by two workers: report the head's resume point, not the hand-over
            by_run[moved_run] = replace(by_run[moved_run], resumed_from_step=head_start)
    return [by_run[k] for k in range(len(specs))]


def _result(job: PartJob, future: Future[Any]) -> Any:
    """A finished job's output, or :class:`TrainWorkerError` naming its runs."""
    try:
        return future.result()
    except WriteError:
        raise  # a checkpoint or output the worker could not write: one line naming it, not the runs' failure
    except BrokenProcessPool as exc:
        raise TrainWorkerError(
            f"train: the worker of runs {job.names()} died (killed or out of memory); "
            f"its checkpoints in {job.checkpoints} are kept: rerun to resume"
        ) from exc
    except Exception as exc:
        raise TrainWorkerError(f"train: the worker of runs {job.names()} failed: {type(exc).__name__}: {exc}") from exc
