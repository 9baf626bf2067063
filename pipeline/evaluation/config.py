"""The ``evaluate`` section of params.yaml and the evaluation's names and errors.

:class:`EvaluateConfig` holds the knobs of the paper's testing procedure
(§IV-A): goals per sequence and their curvature pattern, hold time, policy
rate, the random sequences beyond the paper and the straight tolerance that
classifies goals. :func:`check_against_logs` checks it against the ``logs``
and ``sim`` sections (the policy, camera and log clocks must share ticks).

Light on purpose (no MuJoCo, OpenCV, torch or MCAP): the report imports
:data:`MODES` from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pipeline.config import ConfigError, check, check_range, to_dict
from pipeline.stage import DataError

if TYPE_CHECKING:
    from pipeline.logs import LogConfig

CLASSES = ("straight", "convex", "concave")  # curvature classes (pipeline.shape.curvature_class)
PAPER = "paper"  # the deterministic sequence (its log is paper.mcap)
RANDOM = "random"  # the seeded random sequences (random_000.mcap, ...)
MODES = ("sim", "robot")  # sim: ground-truth state; robot: camera + online tracker (Fig. 2)
GOAL_SPLITS = ("test", "train")  # train goals exist for tuning only

DEFAULT_PATTERN = ("convex", "concave", "straight", "convex", "concave", "straight", "convex", "concave")


class EvaluationError(DataError):
    """An evaluation could not complete (policy, goal, log or simulation problem)."""


class PolicyError(EvaluationError):
    """The policy file is missing, unreadable or has the wrong input/output shape."""


@dataclass(frozen=True)
class EvaluateConfig:
    """The ``evaluate`` section of params.yaml (paper §IV-A testing procedure)."""

    hold_s: float = 5.0  # each goal is held this long (paper: 5 s, 40 s for 8 goals)
    n_shapes: int = 8  # goals per sequence; must equal len(sequence_pattern)
    sequence_pattern: tuple[str, ...] = DEFAULT_PATTERN  # curvature class of each position (paper: 2 straight, 3+3 curved)
    policy_rate_hz: float = 2.0  # policy queries per second (paper: 2 Hz)
    n_random_sequences: int = 20  # random balanced sequences in sim mode (beyond the paper)
    n_random_sequences_robot: int = 2  # the same in robot mode (renders + tracks: ~4x slower)
    orders_per_set: int = 2  # random sequences share a goal set in groups of this many orders
    seed: int = 0  # seed of the random sequences (same for every policy)
    straight_tol_m: float = 0.01  # |mean signed bow| below this is "straight"
    start_x_m: float = 0.5  # the DLO starts straight along this x line (paper: 0.5 m)
    sim_log_camera: bool = False  # also render and log camera frames in sim mode (slow)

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
        queries = self.hold_s * self.policy_rate_hz
        check(
            abs(queries - round(queries)) < 1e-6,
            f"{prefix}.hold_s",
            f"{self.hold_s} s is not a whole number of {self.policy_rate_hz} Hz policy steps",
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
        check_range(self.seed, f"{prefix}.seed", lo=0)
        check_range(self.straight_tol_m, f"{prefix}.straight_tol_m", lo=0.0, hi=0.2)
        check_range(self.start_x_m, f"{prefix}.start_x_m", lo=0.0, hi=2.0)

    @property
    def queries_per_goal(self) -> int:
        return int(round(self.hold_s * self.policy_rate_hz))

    def class_counts(self) -> dict[str, int]:
        return {c: self.sequence_pattern.count(c) for c in CLASSES}

    def n_random(self, mode: str) -> int:
        return self.n_random_sequences_robot if mode == "robot" else self.n_random_sequences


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


def resolved_config(cfg: EvaluateConfig, **more: Any) -> dict[str, Any]:
    """The ``config`` entry of a metrics file: the sections it was computed with."""
    return {"evaluate": to_dict(cfg), **{k: to_dict(v) for k, v in more.items()}}
