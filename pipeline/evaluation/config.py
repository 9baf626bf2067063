"""The ``evaluate`` section of params.yaml and the evaluation's names and errors.

:class:`EvaluateConfig` holds the knobs of the paper's testing procedure
(§IV-A): goals per sequence and their curvature pattern, hold times, policy
rate, the named protocols a test-goal (``protocols``) and a selection-goal
(train or val goals: ``selection_protocols``) evaluation runs, the random and single-goal
sequences beyond the paper, the straight tolerance that classifies goals and
the reachability threshold. :func:`check_against_logs` checks it against the
``logs`` and ``sim`` sections (the policy, camera and log clocks must share
ticks).

Light on purpose (no MuJoCo, OpenCV, torch or MCAP): the report imports
:data:`MODES` from here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from pipeline.core.config import MAX_SEED, ConfigError, check, check_range, to_dict
from pipeline.core.errors import DataError

if TYPE_CHECKING:
    from pipeline.rawlog.contract import LogConfig

CLASSES = ("straight", "convex", "concave")  # the balanced classes of the sequences (pipeline.core.shape.shape_class)
S_SHAPE = "s_shape"  # neither straight, convex nor concave: left out of the balanced sequences
GOAL_CLASSES = (*CLASSES, S_SHAPE)
PAPER = "paper"  # the first held-out goals in collection order (its log is paper.mcap): Table I
INVERSION = "inversion"  # the same class counts in sequence_pattern's alternating order (inversion.mcap)
RANDOM = "random"  # the seeded random balanced sequences (random_000.mcap, ...)
SINGLE = "single"  # every goal alone from the rig's start, held single_hold_s (single_000.mcap, ...)
FROM_SOURCE = "from_source"  # each goal alone from its source episode's recorded start state (sim only; from_source_000.mcap)
PROTOCOLS = (PAPER, INVERSION, RANDOM, SINGLE, FROM_SOURCE)
CHAINED = (PAPER, INVERSION, RANDOM)  # protocols whose goals follow one another without a reset
SHORTFALLS = ("error", "s_shape_stand_in")  # what a balanced class short of goals does (EvaluateConfig.class_shortfall)
MODES = ("sim", "robot")  # sim: ground-truth state; robot: camera + online tracker (Fig. 2)
GOAL_SPLITS = ("test", "train", "val")  # train and val goals exist for tuning only
SELECTION_SPLITS = ("train", "val")  # the goal splits a hyperparameter may be chosen on: never test

DEFAULT_PATTERN = ("convex", "concave", "straight", "convex", "concave", "straight", "convex", "concave")


class EvaluationError(DataError):
    """An evaluation could not complete (policy, goal, log or simulation problem)."""


class PolicyError(EvaluationError):
    """The policy file is missing, unreadable or has the wrong input/output shape."""


@dataclass(frozen=True)
class EvaluateConfig:
    """The ``evaluate`` section of params.yaml (paper §IV-A testing procedure)."""

    hold_s: float = 5.0  # each goal of a sequence is held this long (paper: 5 s, 40 s for 8 goals)
    n_shapes: int = 8  # goals per sequence; must equal len(sequence_pattern)
    sequence_pattern: tuple[str, ...] = DEFAULT_PATTERN  # class of each inversion position; its counts make every sequence
    policy_rate_hz: float = 2.0  # policy queries per second (paper: 2 Hz)
    n_random_sequences: int = 2  # random balanced sequences in sim mode (beyond the paper)
    n_random_sequences_robot: int = 0  # the same in robot mode (renders + tracks online: ~4x slower)
    orders_per_set: int = 2  # random sequences share a goal set in groups of this many orders
    seed: int = 0  # seed of the random sequences (same for every policy)
    straight_tol_m: float = 0.01  # "straight": every point within straight_sag_m + this of the chord (shape_class)
    straight_sag_m: float = 0.03  # the sag the stretch limit leaves (0.545 m grippers, 0.55 m rope): straight is relative to it
    s_shape_ratio: float = 0.25  # both excursions >= straight_tol_m and the smaller >= this share of the larger: "s_shape"
    class_shortfall: str = "error"  # a class short of goals: "error", or the S-shapes nearest to it stand in
    sim_log_camera: bool = False  # also render and log camera frames in sim mode (slow)
    protocols: tuple[str, ...] = PROTOCOLS  # what a test-goal evaluation runs (paper always)
    selection_protocols: tuple[str, ...] = (PAPER, INVERSION)  # what a selection-goal (tuning) evaluation runs and averages
    single_hold_s: float = 15.0  # hold of the single protocol: long enough for the timing law to arrive
    n_single_goals: int = 6  # single protocol in sim mode: the first N goals in collection order (0: every goal)
    n_single_goals_robot: int = 2  # the same in robot mode (0: none)
    n_from_source_goals: int = 8  # from_source protocol (sim only): the first N goals in collection order (0: every goal)
    from_source_margin_s: float = 0.0  # a from_source goal is held its source episode's duration + this (rounded up to a query)
    rollout_seeds: int = 3  # every sequence of every policy runs this many times: seed 0 as is, seed r > 0 perturbed
    rollout_seeds_robot: int = 1  # the same in robot mode (renders and tracks online)
    selection_rollout_seeds: int = 1  # the same on selection goals (tuning k/gain, choosing alpha): every candidate alike
    sweep_protocols: tuple[str, ...] = (PAPER, INVERSION)  # a trained run outside Table I (the Fig. 5 sweeps) runs these ...
    sweep_rollout_seeds: int = 1  # ... under this many rollout seeds (its figures use rollout seed 0 of paper)
    perturb_qvel: float = 0.05  # rollout seed r > 0: N(0, this) added to every rope velocity DOF at the start (m/s, rad/s)
    reachable_tol_m: float = 0.03  # a goal the end-pose replay ends farther from than this is flagged unreachable
    workers: int = 2  # processes the sequences are spread over (pipeline.evaluation.parallel); changes wall time only

    def validate(self, prefix: str) -> None:
        check_range(self.hold_s, f"{prefix}.hold_s", lo=0.1, hi=600.0)
        check_range(self.n_shapes, f"{prefix}.n_shapes", lo=1, hi=100)
        check(
            len(self.sequence_pattern) == self.n_shapes,
            f"{prefix}.sequence_pattern",
            f"has {len(self.sequence_pattern)} entries but n_shapes is {self.n_shapes}",
        )
        for i, c in enumerate(self.sequence_pattern):
            check(c in CLASSES, f"{prefix}.sequence_pattern[{i}]", f"must be one of {list(CLASSES)}, got {c!r}")
        check_range(self.policy_rate_hz, f"{prefix}.policy_rate_hz", lo=0.1, hi=50.0)
        check_range(self.single_hold_s, f"{prefix}.single_hold_s", lo=0.1, hi=600.0)
        for name in ("hold_s", "single_hold_s"):
            value = getattr(self, name)
            queries = value * self.policy_rate_hz
            check(
                abs(queries - round(queries)) < 1e-6,
                f"{prefix}.{name}",
                f"{value} s is not a whole number of {self.policy_rate_hz} Hz policy steps",
            )
        check_range(self.orders_per_set, f"{prefix}.orders_per_set", lo=1, hi=100)
        for name in ("n_random_sequences", "n_random_sequences_robot"):
            value = getattr(self, name)
            check_range(value, f"{prefix}.{name}", lo=0, hi=10_000)
            check(
                value % self.orders_per_set == 0,
                f"{prefix}.{name}",
                f"{value} is not a multiple of orders_per_set={self.orders_per_set}",
            )
        check_range(self.seed, f"{prefix}.seed", lo=0, hi=MAX_SEED)
        check_range(self.straight_tol_m, f"{prefix}.straight_tol_m", lo=0.0, hi=0.2)
        check_range(self.straight_sag_m, f"{prefix}.straight_sag_m", lo=0.0, hi=0.5)
        check_range(self.s_shape_ratio, f"{prefix}.s_shape_ratio", lo=0.0, hi=1.0)
        check(
            self.class_shortfall in SHORTFALLS,
            f"{prefix}.class_shortfall",
            f"must be one of {list(SHORTFALLS)}, got {self.class_shortfall!r}",
        )
        for name in ("protocols", "selection_protocols", "sweep_protocols"):
            _check_protocols(getattr(self, name), f"{prefix}.{name}")
        for name in ("n_single_goals", "n_single_goals_robot", "n_from_source_goals"):
            check_range(getattr(self, name), f"{prefix}.{name}", lo=0, hi=100_000)
        check_range(self.from_source_margin_s, f"{prefix}.from_source_margin_s", lo=0.0, hi=600.0)
        for name in ("rollout_seeds", "rollout_seeds_robot", "selection_rollout_seeds", "sweep_rollout_seeds"):
            check_range(getattr(self, name), f"{prefix}.{name}", lo=1, hi=1000)
        check_range(self.perturb_qvel, f"{prefix}.perturb_qvel", lo=0.0, hi=10.0)
        check_range(self.reachable_tol_m, f"{prefix}.reachable_tol_m", lo=1e-4, hi=1.0)
        check_range(self.workers, f"{prefix}.workers", lo=1, hi=256)

    def queries(self, hold_s: float) -> int:
        """Policy queries in a hold of ``hold_s``."""
        return int(round(hold_s * self.policy_rate_hz))

    def class_counts(self) -> dict[str, int]:
        return {c: self.sequence_pattern.count(c) for c in CLASSES}

    def n_random(self, mode: str) -> int:
        return self.n_random_sequences_robot if mode == "robot" else self.n_random_sequences

    def n_single(self, mode: str, n_pool: int) -> int:
        """Goals the single protocol runs in ``mode`` out of a pool of ``n_pool``."""
        n = self.n_single_goals_robot if mode == "robot" else (self.n_single_goals or n_pool)
        return min(n, n_pool)

    def n_from_source(self, mode: str, n_pool: int) -> int:
        """Goals the from_source protocol runs: none in robot mode (a real rig cannot restore a state)."""
        return 0 if mode == "robot" else min(self.n_from_source_goals or n_pool, n_pool)

    def n_rollout_seeds(self, mode: str, goal_split: str) -> int:
        """Rollout seeds of an evaluation: on selection goals ``selection_rollout_seeds``, in robot mode
        ``rollout_seeds_robot``, else ``rollout_seeds``."""
        if goal_split != "test":
            return self.selection_rollout_seeds
        return self.rollout_seeds_robot if mode == "robot" else self.rollout_seeds

    def for_sweep(self) -> EvaluateConfig:
        """The evaluation of a trained run outside Table I: ``sweep_protocols`` under ``sweep_rollout_seeds``."""
        return replace(self, protocols=self.sweep_protocols, rollout_seeds=self.sweep_rollout_seeds)

    def protocols_for(self, goal_split: str) -> tuple[str, ...]:
        """A test-goal evaluation runs ``protocols``; a selection-goal (tuning) one ``selection_protocols``."""
        return self.protocols if goal_split == "test" else self.selection_protocols


def _check_protocols(names: tuple[str, ...], key: str) -> None:
    for i, name in enumerate(names):
        check(name in PROTOCOLS, f"{key}[{i}]", f"must be one of {list(PROTOCOLS)}, got {name!r}")
    check(len(set(names)) == len(names), key, f"lists a protocol twice: {list(names)}")
    check(PAPER in names, key, f"must include {PAPER!r} (the metrics' headline numbers are its)")


def check_against_logs(cfg: EvaluateConfig, log_cfg: LogConfig, timestep_s: float) -> None:
    """Cross-section checks: the policy, camera and log clocks must share ticks."""
    ratio = log_cfg.rate_hz / cfg.policy_rate_hz
    check(abs(ratio - round(ratio)) < 1e-6, "evaluate.policy_rate_hz", f"must divide logs.rate_hz={log_cfg.rate_hz}")
    cam = log_cfg.rate_hz / log_cfg.camera_rate_hz
    check(abs(cam - round(cam)) < 1e-6, "logs.camera_rate_hz", f"must divide logs.rate_hz={log_cfg.rate_hz}")
    steps = 1.0 / (log_cfg.rate_hz * timestep_s)
    check(abs(steps - round(steps)) < 1e-6, "logs.rate_hz", f"not a whole number of {timestep_s} s physics steps")


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ConfigError(f"--mode: must be one of {list(MODES)}, got {mode!r}")
    return mode


# Settings that change how fast an evaluation runs, never what it computes: a
# metrics file (a DVC output) and the train stage's cache keys leave them out.
EXECUTION_KEYS = ("workers",)


def resolved_config(cfg: EvaluateConfig, **more: Any) -> dict[str, Any]:
    """The ``config`` entry of a metrics file: the sections it was computed with."""
    evaluate = {k: v for k, v in to_dict(cfg).items() if k not in EXECUTION_KEYS}
    return {"evaluate": evaluate, **{k: to_dict(v) for k, v in more.items()}}
