"""Evaluation sequences over worker processes (``evaluate.workers``).

A protocol's sequences are independent: each starts from the rig's start or a
recorded snapshot (:meth:`pipeline.rig.robot.SimRig.reset` restores the physics, the solver's
warm start, the arm controllers and the rig clock), a policy is a function of
its observation, the online tracker is reset at every start, and the depth
noise of a simulated camera is seeded per sequence (``[evaluate.seed,
sequence index]``). So a sequence's log is the same whichever process runs
it and whatever ran before it there, and ``workers`` changes wall time only
(tested: byte-identical logs and metrics for 1 and 2 workers).

A :class:`RolloutJob` is what a worker needs to build its own rollout
(:class:`Rollout`: a simulated rig of the source's material, the policy from
the source, the shape source, the log context). Jobs are pickled to the
workers, which are forked from a ``forkserver`` that has imported MuJoCo and
torch but never created a GL context or an OpenMP pool: the parent may have
rendered or trained before, and forking that state is not safe. Sequences
go out longest first, one at a time, so the two cores stay busy until the end.

A robot or rig passed in by the caller (a real robot, a test double) cannot
be copied into another process: those evaluations run in-process.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.files import staged_dir
from pipeline.core.progress import progress_bar
from pipeline.evaluation.config import EvaluateConfig, EvaluationError
from pipeline.evaluation.policies import Policy, PolicySource
from pipeline.evaluation.protocol import Goal, SequenceSpec
from pipeline.evaluation.rollout import (
    EvalRobot,
    GroundTruthSource,
    NoisyDepthRobot,
    OnlineTracker,
    RolloutContext,
    ShapeSource,
    TrackedSource,
    run_sequence,
)
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig

# What the forkserver imports once, so that a worker starts fast. Third-party only: the
# forkserver of Python 3.11 imports with its own sys.path (the working directory first), so
# a preloaded ``pipeline`` could be another checkout's; the workers import the project's
# modules after they took the parent's sys.path.
_PRELOAD = ["numpy", "mujoco", "torch", "cv2"]


@dataclass(frozen=True)
class RolloutJob:
    """Everything a worker needs to build its rollout; picklable."""

    source: PolicySource
    mode: str
    sim: SimConfig
    rig: RigConfig
    logs: LogConfig
    evaluate: EvaluateConfig
    pool: tuple[Goal, ...]
    tracker: OnlineTracker | None = None  # robot mode; reset at every sequence start


class Rollout:
    """A robot, a policy and a shape source that run sequences into logs."""

    def __init__(
        self, robot: EvalRobot, policy: Policy, shapes: ShapeSource, ctx: RolloutContext, close: Callable[[], None] | None = None
    ) -> None:
        self.robot, self.policy, self.shapes, self.ctx = robot, policy, shapes, ctx
        self._close = close

    @classmethod
    def build(cls, job: RolloutJob, rig: SimRig | None = None, robot: EvalRobot | None = None) -> Rollout:
        """The job's rollout on ``robot`` if given, else on ``rig`` (a new :class:`SimRig` when neither is).

        A simulated rig also provides the ground truth: sim mode feeds it to
        the policy, robot mode only logs it next to what the tracker made of
        the camera frames."""
        cfg, sim_cfg = job.evaluate, job.sim
        owns_rig = rig is None and robot is None
        sim_rig = SimRig(sim_cfg, job.rig, job.source.material) if owns_rig else rig
        close = sim_rig.sim.close if owns_rig and sim_rig is not None else None
        try:
            the_robot: EvalRobot = robot if robot is not None else sim_rig  # type: ignore[assignment]
            if job.mode == "sim":
                if sim_rig is None:
                    raise EvaluationError("sim mode needs the simulated rig (its ground-truth state)")
                shapes: ShapeSource = GroundTruthSource(sim_rig.sim.shape)
            else:
                if job.tracker is None:
                    raise EvaluationError("robot mode needs an online tracker")
                shapes = TrackedSource(job.tracker)
                if robot is None and sim_cfg.camera.depth_noise_m > 0:
                    the_robot = NoisyDepthRobot(the_robot, sim_cfg.camera.depth_noise_m, cfg.seed)
            ctx = RolloutContext(
                cfg=cfg,
                log_cfg=job.logs,
                layer=job.rig.command_layer(),
                policy_name=job.source.name,
                material=job.source.material,
                mode=job.mode,
                camera=sim_cfg.camera,
                ground_truth=sim_rig.sim.centreline if sim_rig is not None else None,
                pose_z_m=sim_cfg.diameter_m / 2,
            )
            policy = job.source.make(list(job.pool))
        except BaseException:
            if close is not None:
                close()
            raise
        return cls(the_robot, policy, shapes, ctx, close)

    def run(self, spec: SequenceSpec, log_path: Path) -> Path:
        if isinstance(self.robot, NoisyDepthRobot):
            self.robot.reseed([self.ctx.cfg.seed, spec.index] + ([spec.rollout_seed] if spec.rollout_seed else []))
        return run_sequence(self.robot, self.policy, spec, self.shapes, self.ctx, log_path)

    def close(self) -> None:
        if self._close is not None:
            self._close()
            self._close = None


def sequence_cost(spec: SequenceSpec) -> float:
    """Simulated seconds of a sequence: what its wall time scales with."""
    return len(spec.goals) * spec.hold_s


def run_rollouts(
    make: Callable[[], Rollout] | RolloutJob,
    sequences: Sequence[SequenceSpec],
    log_dir: Path,
    workers: int = 1,
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """Roll out every sequence into ``log_dir`` (``paper.mcap``, ``random_000.mcap``, ...).

    ``make`` is a job (which may go to ``workers`` processes) or a factory of
    an in-process rollout. The logs are recorded into a staging folder that
    replaces ``log_dir`` only when every sequence finished: a failed or killed
    evaluation leaves the previous logs (and the metrics scored from them) as
    they were. The first failure stops the others and is raised here.
    """
    log_dir = Path(log_dir)
    n_procs = min(workers, len(sequences)) if isinstance(make, RolloutJob) else 1
    with staged_dir(log_dir) as tmp, progress_bar(len(sequences), f"evaluate {log_dir.name}", "seq") as bar:

        def done(spec: SequenceSpec, wall_s: float) -> None:
            bar.update(1)
            if progress is not None:
                progress(f"{spec.name}: {wall_s:.1f} s")

        if n_procs <= 1:
            rollout = Rollout.build(make) if isinstance(make, RolloutJob) else make()
            try:
                for spec in sequences:
                    t0 = time.perf_counter()
                    rollout.run(spec, tmp / f"{spec.name}.mcap")
                    done(spec, time.perf_counter() - t0)
            finally:
                rollout.close()
        else:
            assert isinstance(make, RolloutJob)
            _run_in_workers(make, sequences, tmp, n_procs, done)
    return [log_dir / f"{spec.name}.mcap" for spec in sequences]


def _run_in_workers(
    job: RolloutJob, sequences: Sequence[SequenceSpec], tmp: Path, n_procs: int, done: Callable[[SequenceSpec, float], None]
) -> None:
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    order = sorted(sequences, key=sequence_cost, reverse=True)
    with ProcessPoolExecutor(n_procs, mp_context=ctx, initializer=_init_worker, initargs=(job,)) as pool:
        pending = {pool.submit(_run_one, spec, str(tmp / f"{spec.name}.mcap")): spec for spec in order}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_EXCEPTION)
            for fut in finished:
                spec = pending.pop(fut)
                try:
                    wall_s = fut.result()
                except BaseException as exc:
                    pool.shutdown(wait=True, cancel_futures=True)
                    if isinstance(exc, BrokenProcessPool):
                        raise EvaluationError(
                            f"{job.source.name}: an evaluation worker died (killed, out of memory, or failed to start: see its "
                            f"error above) during the "
                            f"{spec.name} sequence; no metrics written"
                        ) from exc
                    raise
                done(spec, wall_s)


# The worker process's rollout, built once by the pool's initializer; a failure
# there is kept and raised by the first sequence, so that it reaches the parent.
_WORKER: Rollout | None = None
_INIT_ERROR: BaseException | None = None


def _init_worker(job: RolloutJob) -> None:
    global _WORKER, _INIT_ERROR
    import torch

    torch.set_num_threads(1)  # one core per worker: the workers are the parallelism
    try:
        _WORKER = Rollout.build(job)
    except BaseException as exc:
        _INIT_ERROR = exc


def _run_one(spec: SequenceSpec, log_path: str) -> float:
    if _WORKER is None:
        raise _INIT_ERROR if _INIT_ERROR is not None else EvaluationError("evaluation worker has no rollout")
    t0 = time.perf_counter()
    _WORKER.run(spec, Path(log_path))
    return time.perf_counter() - t0
