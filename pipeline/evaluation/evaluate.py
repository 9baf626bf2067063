"""One evaluation, end to end: any policy source on the protocol, scored from its logs.

:func:`evaluate_policy` is the one path every evaluation takes (a training
run's actor, the baseline, the reference policies): it builds the
protocol's sequences from the goal pool (:mod:`~pipeline.evaluation.protocol`),
rolls them out into MCAP logs (:mod:`~pipeline.evaluation.rollout`), scores
those logs (:mod:`~pipeline.evaluation.scoring`) and writes the metrics JSON
(atomically, and only when every sequence completed). :func:`rescore_logs`
scores logs recorded elsewhere into the same outputs.

Side effects stay with the caller: a Rerun writer (``write_rrd``), the online
tracker and the robot are passed in; nothing here opens an MLflow run or
parses arguments (``pipeline/edges/evaluation_stage.py`` does). :class:`EvaluationConfigs`
holds the params sections an evaluation reads, loaded once from a
:class:`~pipeline.core.config.Params`.

A test-goal evaluation runs ``evaluate.protocols`` (paper, inversion, random,
single); a selection-goal one (``goal_split="train"`` or ``"val"``, for tuning only) runs
``evaluate.selection_protocols``.

Metrics file: the scores of :func:`~pipeline.evaluation.metrics.build_metrics`
(the paper protocol's headline numbers, ``random``, ``protocols``,
``selection_rmse_m``), then ``sim_time_s``, the goal split and pool (``goal_split``, ``goal_episodes``,
``n_goals``, ``goal_classes``, ``stand_ins``), the resolved ``config``, what the policy
source records about itself (a run's ``run``, ``model`` and ``train``; the
baseline's ``baseline``; a reference policy's ``reference``, and the pose
oracle's ``reachability``), ``logs`` and ``rrd``. No wall time: the file is
a function of its inputs (``wall_s`` and ``rollout_wall_s`` are in the
returned dict, for MLflow).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.core.config import Params, check_material
from pipeline.evaluation.config import EvaluateConfig, EvaluationError, check_against_logs, check_mode, resolved_config
from pipeline.evaluation.metrics import EvaluationResult, score_logs, write_outputs
from pipeline.evaluation.parallel import Rollout, RolloutJob, run_rollouts
from pipeline.evaluation.policies import PolicySource
from pipeline.evaluation.protocol import goal_classes, load_goal_pool, make_sequences, stand_ins
from pipeline.evaluation.rollout import EvalRobot, OnlineTracker
from pipeline.evaluation.scoring import RrdWriter, find_sequence_logs
from pipeline.rawlog.contract import LogConfig
from pipeline.rig.robot import RigConfig, SimRig
from pipeline.rig.sim import SimConfig

logger = logging.getLogger("pipeline.evaluation")


@dataclass(frozen=True)
class EvaluationPaths:
    tracked: Path | None  # tracked folder (goal pool); unused when scoring existing logs
    out_json: Path  # reports/eval/<mode>/<run>.json
    rrd: Path | None  # reports/rerun/<mode>/<run>.rrd
    log_dir: Path  # processed/eval_logs/<mode>/<run>/ (written), or the logs to score
    raw: Path | None = None  # the goals' raw collection folder (recorded start states: the from_source protocol)


@dataclass(frozen=True)
class EvaluationConfigs:
    """The params sections every evaluation reads."""

    sim: SimConfig
    rig: RigConfig
    logs: LogConfig
    evaluate: EvaluateConfig

    @classmethod
    def from_params(cls, params: Params) -> EvaluationConfigs:
        """Validated before any work, with the cross-section clock checks."""
        sim_cfg = params.section(SimConfig, "sim")
        log_cfg = params.section(LogConfig, "logs")
        cfg = params.section(EvaluateConfig, "evaluate")
        check_against_logs(cfg, log_cfg, sim_cfg.timestep_s)
        return cls(sim_cfg, params.section(RigConfig, "rig"), log_cfg, cfg)

    def check_material(self, material: str, key: str) -> str:
        """A material the sim has a preset for (``sim.materials``: the evaluation simulates it)."""
        return check_material(material, tuple(self.sim.materials), key)


def evaluate_policy(
    source: PolicySource,
    mode: str,
    paths: EvaluationPaths,
    cfgs: EvaluationConfigs,
    tracker: OnlineTracker | None = None,
    rig: SimRig | None = None,
    robot: EvalRobot | None = None,
    write_rrd: RrdWriter | None = None,
    goal_split: str = "test",
) -> dict[str, Any]:
    """Roll out the protocols' sequences, score them from their logs, write the outputs.

    The robot is ``robot`` if given, else the simulated ``rig`` (a new
    :class:`~pipeline.rig.robot.SimRig` of the source's material in each of
    ``evaluate.workers`` processes when neither is given;
    :mod:`~pipeline.evaluation.parallel`). A simulated rig also provides the
    ground truth: sim mode feeds it to the policy, robot mode only logs it
    next to what ``tracker`` made of the camera frames. No metric file is
    written unless every sequence completed.
    """
    check_mode(mode)
    cfg, sim_cfg = cfgs.evaluate, cfgs.sim
    check_against_logs(cfg, cfgs.logs, sim_cfg.timestep_s)
    if paths.tracked is None:
        raise EvaluationError("evaluation needs a tracked folder (--tracked) for its test goals")
    pool = load_goal_pool(paths.tracked, cfg.straight_tol_m, goal_split, cfg.s_shape_ratio, cfg.straight_sag_m)
    protocols = [p for p in cfg.protocols_for(goal_split) if source.protocols is None or p in source.protocols]
    if not protocols:
        raise EvaluationError(
            f"{source.name}: runs only {list(source.protocols or ())}, none of which this evaluation has "
            f"({list(cfg.protocols_for(goal_split))})"
        )
    sequences = make_sequences(pool, cfg, mode, protocols, paths.raw, cfg.n_rollout_seeds(mode, goal_split))
    job = RolloutJob(source, mode, sim_cfg, cfgs.rig, cfgs.logs, cfg, tuple(pool), tracker)
    t0 = time.perf_counter()
    if rig is None and robot is None:
        files = run_rollouts(job, sequences, paths.log_dir, cfg.workers, progress=logger.info)
    else:  # the caller's robot or rig cannot go to another process
        files = run_rollouts(lambda: Rollout.build(job, rig, robot), sequences, paths.log_dir, progress=logger.info)
    rollout_s = time.perf_counter() - t0
    result = score_logs(files, cfg, cfgs.logs, mode, source.name, source.material, with_images=mode == "robot")
    timings = {"wall_s": time.perf_counter() - t0, "rollout_wall_s": rollout_s}
    info = {
        "sim_time_s": sum(len(s.goals) * s.hold_s for s in sequences),
        "rollout_seeds": cfg.n_rollout_seeds(mode, goal_split),
        "goal_split": goal_split,
        "goal_episodes": [g.episode for g in pool],
        "n_goals": len(pool),
        "goal_classes": goal_classes(pool),
        "stand_ins": stand_ins(sequences),
        "config": resolved_config(cfg),
        **source_info(source, result, cfg),
    }
    return write_outputs(result, paths.out_json, paths.rrd, write_rrd, info, timings)


def source_info(source: PolicySource, result: EvaluationResult, cfg: EvaluateConfig) -> dict[str, Any]:
    """What the source records about itself, and what it adds from its own scores."""
    extra = source.results_info(result.metrics, cfg) if source.results_info is not None else {}
    return {**source.info, **extra}


def rescore_logs(
    paths: EvaluationPaths,
    log_cfg: LogConfig,
    cfg: EvaluateConfig,
    mode: str | None = None,
    source: PolicySource | None = None,
    write_rrd: RrdWriter | None = None,
) -> dict[str, Any]:
    """Score evaluation logs recorded elsewhere (``--score-logs``) into the same outputs.

    Without a ``source`` (or ``mode``), the policy, material and mode are the
    ones the logs' start events name."""
    t0 = time.perf_counter()
    name, material = (source.name, source.material) if source is not None else (None, None)
    result = score_logs(find_sequence_logs(paths.log_dir), cfg, log_cfg, mode, name, material, with_images=True)
    info = {
        "scored_from": str(paths.log_dir),
        "config": resolved_config(cfg),
        **(source_info(source, result, cfg) if source is not None else {}),
    }
    return write_outputs(result, paths.out_json, paths.rrd, write_rrd, info, {"wall_s": time.perf_counter() - t0})
