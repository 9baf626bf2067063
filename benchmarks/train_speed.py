"""Gradient steps/s of the paper's TD3+BC network on this machine (prints figures; not a test).

``python benchmarks/train_speed.py [--steps 100] [--threads 1] [--hidden-units 256]``

Builds a synthetic 78-D / 6-D dataset of ``--transitions`` rows, the paper's
D2RL actor/critic (4 x 256, batch norm, dropout 0.5, batch 256) through
:func:`pipeline.train.d3rlpy_backend.make_algo`, and times ``algo.update`` on batches from
the vectorised sampler, and, for comparison, from d3rlpy's own
``ReplayBuffer.sample_transition_batch``. Prints steps/s and the projected
wall time of the configured and the paper's (1e6) step budgets.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from d3rlpy.dataset import MDPDataset

from pipeline.core.mdp import ACTION_DIM, OBS_DIM
from pipeline.core.workspace import Workspace
from pipeline.dataset.relabel import GoalDataset
from pipeline.train.config import TD3PlusBCHyperparams
from pipeline.train.d3rlpy_backend import TransitionSampler, make_algo, observation_stats
from pipeline.train.runs import RunSpec

PAPER_STEPS = 1_000_000


def synthetic_dataset(n: int, episode_len: int, seed: int = 0) -> GoalDataset:
    rng = np.random.default_rng(seed)
    lo, hi = Workspace().action_bounds()
    terminals = np.zeros(n, np.float32)
    terminals[episode_len - 1 :: episode_len] = 1.0
    terminals[-1] = 1.0
    rows = {
        "observations": rng.normal(0.3, 0.1, size=(n, OBS_DIM)).astype(np.float32),
        "actions": rng.uniform(lo, hi, size=(n, ACTION_DIM)).astype(np.float32),
        "rewards": -rng.uniform(0.0, 0.1, size=n).astype(np.float32),
        "terminals": terminals,
    }
    return GoalDataset(rows=rows, episodes={})


def time_steps(update: object, sample: object, steps: int, warmup: int) -> float:
    for _ in range(warmup):
        update(sample())  # type: ignore[operator]
    t0 = time.perf_counter()
    for _ in range(steps):
        update(sample())  # type: ignore[operator]
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=100, help="timed gradient steps")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (0: torch default)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--hidden-units", type=int, default=256)
    parser.add_argument("--n-layers", type=int, default=4)
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--budget", type=int, default=TD3PlusBCHyperparams().n_steps, help="configured n_steps to project")
    parser.add_argument("--skip-d3rlpy-sampler", action="store_true")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = TD3PlusBCHyperparams(batch_size=args.batch_size, hidden_units=args.hidden_units, n_layers=args.n_layers)
    spec = RunSpec(run="bench", material="soft", ratio=8, alpha=2.5, seed=0)
    data = synthetic_dataset(args.transitions, episode_len=40)
    algo = make_algo(cfg, spec, Workspace(), *observation_stats(data.rows["observations"]), args.device)
    sampler = TransitionSampler(data, Workspace())
    rng = np.random.default_rng(0)

    rate = time_steps(algo.update, lambda: sampler.sample(cfg.batch_size, rng), args.steps, args.warmup)
    print(
        f"network: D2RL {cfg.n_layers}x{cfg.hidden_units}, batch norm, dropout {cfg.dropout}; "
        f"batch {cfg.batch_size}; device {args.device}; torch threads {torch.get_num_threads()}"
    )
    print(f"vectorised sampler : {rate:7.1f} gradient steps/s ({1000 / rate:.1f} ms/step)")
    print(f"  {args.budget} steps (configured): {args.budget / rate / 60:.1f} min")
    print(f"  {PAPER_STEPS:.0e} steps (paper)     : {PAPER_STEPS / rate / 3600:.1f} h")
    if not args.skip_d3rlpy_sampler:
        rows = data.rows
        mdp = MDPDataset(rows["observations"], rows["actions"], rows["rewards"][:, None], rows["terminals"])
        slow = time_steps(algo.update, lambda: mdp.sample_transition_batch(cfg.batch_size), max(args.steps // 2, 1), args.warmup)
        t0 = time.perf_counter()
        for _ in range(50):
            mdp.sample_transition_batch(cfg.batch_size)
        d3_ms = (time.perf_counter() - t0) / 50 * 1000
        t0 = time.perf_counter()
        for _ in range(50):
            sampler.sample(cfg.batch_size, rng)
        ours_ms = (time.perf_counter() - t0) / 50 * 1000
        print(f"d3rlpy ReplayBuffer: {slow:7.1f} gradient steps/s (sampling {d3_ms:.1f} ms vs {ours_ms:.2f} ms/batch)")


if __name__ == "__main__":
    main()
