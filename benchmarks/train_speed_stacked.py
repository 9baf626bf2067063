"""Run-steps/s of d3rlpy's TD3+BC against the stacked trainer, K = 1, 3, 9, fp32 and bf16 (prints a table; not a test).

``python benchmarks/train_speed_stacked.py [--steps 200] [--threads 0] [--ks 1,3,9] [--compile]``

The paper's network (D2RL 4 x 256, batch norm, dropout 0.5, batch 256) on a
synthetic 78-D / 6-D dataset. A *run-step* is one gradient step of one run,
so a stacked group of K runs makes K run-steps per update. Rows:

* d3rlpy single run (``pipeline.train.d3rlpy_backend.make_algo`` + ``algo.update``), on
  ``--threads`` threads and on one thread (today's ``train.execution.torch_threads: 1``,
  the baseline of issue 11's target of >= 5x for a 9-run sweep);
* :func:`pipeline.train.stacked.init_trainer` groups of K runs, fp32 (d3rlpy's bits)
  and bf16 (where the CPU has AMX / AVX512-BF16);
* the largest group split over ``--workers`` processes of one thread each
  (``train.execution.workers``: what ``train@<group>`` does on a 2-core CPU), fp32 and bf16;
  for an odd K on 2 workers both the static split and the stage's hand-over of
  one run half way (``pipeline/train/stacked/parallel.py``);
* with ``--compile``, the largest bf16 group with ``compile: true`` (the
  ReLU / batch-norm / dropout blocks fused by ``torch.compile``; its compile
  time is printed separately).

Every configuration gets ``--warmup`` untimed updates, then ``--steps`` timed
ones. On a shared machine the load average and the CPU use column (CPU
seconds of this process per wall second) say how much of the cores was
someone else's; run-steps per CPU second is the rate the code itself makes.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
import torch
from train_speed import synthetic_dataset

from pipeline.core.workspace import Workspace
from pipeline.train.config import TD3PlusBCHyperparams
from pipeline.train.d3rlpy_backend import TransitionSampler, make_algo, observation_stats
from pipeline.train.runs import RunSpec
from pipeline.train.stacked import StackedConfig, bf16_supported, cpu_bf16_flags, init_trainer
from pipeline.train.stacked.options import resolve_threads

Rate = tuple[float, float]  # (calls per wall second, CPU seconds of this process per wall second)


def timed(update: Callable[[], object], steps: int, warmup: int) -> Rate:
    """Calls of ``update`` per second and CPU use over ``steps`` calls, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        update()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        update()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return steps / wall, cpu / wall


def d3rlpy_rate(
    cfg: TD3PlusBCHyperparams, sampler: TransitionSampler, mean: np.ndarray, std: np.ndarray, steps: int, warmup: int
) -> Rate:
    spec = RunSpec(run="bench", material="soft", ratio=8, alpha=2.5, seed=0)
    algo = make_algo(cfg, spec, Workspace(), mean, std)
    rng = np.random.default_rng(0)
    return timed(lambda: algo.update(sampler.sample(cfg.batch_size, rng)), steps, warmup)


def stacked_rate(
    cfg: TD3PlusBCHyperparams,
    sampler: TransitionSampler,
    mean: np.ndarray,
    std: np.ndarray,
    k: int,
    options: StackedConfig,
    steps: int,
    warmup: int,
) -> Rate:
    """Run-steps per second (K per update) and CPU use of a group of K runs."""
    specs = [RunSpec(run=f"bench{i}", material="soft", ratio=8, alpha=1.0 + 0.25 * i, seed=i) for i in range(k)]
    trainer = init_trainer(cfg, specs, Workspace(), np.stack([mean] * k), np.stack([std] * k), options)
    rngs = [np.random.default_rng(i) for i in range(k)]
    rate, cpu = timed(lambda: trainer.update([sampler.sample(cfg.batch_size, r) for r in rngs]), steps, warmup)
    return k * rate, cpu


def _part_rate(args: tuple[list[tuple[int, int, int]], str, int, int, object]) -> tuple[float, float, float]:
    """In a spawned process: one worker's share of a split group on one thread, as segments of
    (runs, first run's index, updates) trained one after another; (start, end, CPU s) of the timed updates."""
    segments, precision, warmup, transitions, barrier = args
    torch.set_num_threads(1)
    cfg = TD3PlusBCHyperparams()
    data = synthetic_dataset(transitions, episode_len=40)
    sampler = TransitionSampler(data, Workspace())
    mean, std = observation_stats(sampler.observations)
    trainers = []
    for k, offset, _ in segments:
        specs = [RunSpec(run=f"bench{offset + i}", material="soft", ratio=8, alpha=1.0, seed=offset + i) for i in range(k)]
        options = StackedConfig(precision=precision)
        trainer = init_trainer(cfg, specs, Workspace(), np.stack([mean] * k), np.stack([std] * k), options)
        rngs = [np.random.default_rng(offset + i) for i in range(k)]
        for _ in range(warmup):
            trainer.update([sampler.sample(cfg.batch_size, r) for r in rngs])
        trainers.append((trainer, rngs))
    barrier.wait()  # type: ignore[attr-defined]
    t0, c0 = time.time(), time.process_time()
    for (trainer, rngs), (_, _, steps) in zip(trainers, segments, strict=True):
        for _ in range(steps):
            trainer.update([sampler.sample(cfg.batch_size, r) for r in rngs])
    return t0, time.time(), time.process_time() - c0


def split_rate(k: int, workers: int, precision: str, steps: int, warmup: int, transitions: int, handover: bool) -> Rate:
    """Run-steps/s of a K-run group split over ``workers`` processes of one thread each
    (``train.execution.workers``, :mod:`pipeline.train.stacked.parallel`): all parts' updates over the wall time they span.

    ``handover``: two parts of m + 1 and m runs as the stage trains them, the larger part's last run
    handed to the other worker half way (m + 1 runs for steps / 2, then m; m runs, then the one for
    steps / 2). Without it, the static split (one core idles while the larger part finishes)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from pipeline.train.stacked.parallel import hands_over, partition

    ctx = multiprocessing.get_context("spawn")
    parts = partition(k, workers)
    if handover and hands_over(parts):
        half, (a, b) = steps // 2, parts
        plans = [
            [(len(a), a.start, half), (len(a) - 1, a.start, steps - half)],
            [(len(b), b.start, steps), (1, a.stop - 1, steps - half)],
        ]
    else:
        plans = [[(len(r), r.start, steps)] for r in parts]
    barrier = ctx.Manager().Barrier(len(plans))
    with ProcessPoolExecutor(len(plans), mp_context=ctx) as pool:
        spans = list(pool.map(_part_rate, [(plan, precision, warmup, transitions, barrier) for plan in plans]))
    wall = max(end for _, end, _ in spans) - min(start for start, _, _ in spans)
    return k * steps / wall, sum(cpu for _, _, cpu in spans) / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200, help="timed updates per configuration")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: every core this process may use)")
    parser.add_argument("--ks", default="1,3,9", help="group sizes")
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--compile", action="store_true", help="add a torch.compile row (K = max, bf16 or fp32)")
    parser.add_argument(
        "--workers", type=int, default=2, help="add rows for the largest K split over this many 1-thread processes (1: none)"
    )
    args = parser.parse_args()

    threads = resolve_threads(StackedConfig(torch_threads=args.threads))
    cfg = TD3PlusBCHyperparams()  # the paper's network and batch
    data = synthetic_dataset(args.transitions, episode_len=40)
    sampler = TransitionSampler(data, Workspace())
    mean, std = observation_stats(sampler.observations)
    precisions = ["fp32"] + (["bf16"] if bf16_supported("cpu") else [])
    ks = [int(k) for k in args.ks.split(",")]
    load0 = os.getloadavg()
    rows: list[tuple[str, int, str, int, Rate]] = []

    torch.set_num_threads(1)
    rows.append(("d3rlpy", 1, "fp32", 1, d3rlpy_rate(cfg, sampler, mean, std, args.steps, args.warmup)))
    base, base_cpu = rows[0][-1]
    torch.set_num_threads(threads)
    if threads != 1:
        rows.append(("d3rlpy", 1, "fp32", threads, d3rlpy_rate(cfg, sampler, mean, std, args.steps, args.warmup)))
    for precision in precisions:
        options = StackedConfig(precision=precision, torch_threads=threads)
        for k in ks:
            rows.append(
                ("stacked", k, precision, threads, stacked_rate(cfg, sampler, mean, std, k, options, args.steps, args.warmup))
            )
            print(f"  done: stacked K={k} {precision}", flush=True)
    if args.workers > 1:
        k = max(ks)
        odd = args.workers == 2 and k % 2 == 1 and k > 1  # the stage hands a run over (parallel.py)
        for precision in precisions:
            for handover in (False, True) if odd else (False,):
                name = f"stacked, {args.workers} workers x 1 thread" + (", hand-over" if handover else "")
                rate = split_rate(k, args.workers, precision, args.steps, args.warmup, args.transitions, handover)
                rows.append((name, k, precision, args.workers, rate))
                print(f"  done: {name}, K={k} {precision}", flush=True)
    compile_s = None
    if args.compile:
        options = StackedConfig(precision=precisions[-1], torch_threads=threads, compile=True)
        t0 = time.perf_counter()
        stacked_rate(cfg, sampler, mean, std, max(ks), options, 1, 2)  # compiles
        compile_s = time.perf_counter() - t0
        rate = stacked_rate(cfg, sampler, mean, std, max(ks), options, args.steps, args.warmup)
        rows.append(("stacked+compile", max(ks), precisions[-1], threads, rate))

    print(
        f"\nD2RL {cfg.n_layers}x{cfg.hidden_units}, batch norm, dropout {cfg.dropout}, batch {cfg.batch_size}; "
        f"{args.steps} timed updates each; torch {torch.__version__}; {os.cpu_count()} CPUs; "
        f"bf16 flags: {', '.join(cpu_bf16_flags()) or 'none'}; load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    # Per CPU second: what the code does, whatever share of the cores this process got meanwhile.
    print(
        "| trainer | runs K | precision | threads | run-steps/s | ms per update | vs d3rlpy 1 thread | CPU use | run-steps per CPU s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, k, precision, n_threads, (rate, cpu) in rows:
        print(
            f"| {name} | {k} | {precision} | {n_threads} | {rate:.1f} | {1000 * k / rate:.1f} | {rate / base:.2f}x "
            f"| {cpu:.2f} | {rate / cpu:.1f} ({rate / cpu / (base / base_cpu):.2f}x) |"
        )
    if compile_s is not None:
        print(f"torch.compile: {compile_s:.0f} s to compile (first updates)")


if __name__ == "__main__":
    main()
