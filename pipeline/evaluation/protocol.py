"""The test protocol's goals and sequences (paper §IV-A "Testing Procedure").

Goals
-----
Goals come only from the held-out ``split.test`` episodes of a tracked folder
(:func:`load_goal_pool`): each episode's goal (its final shape) becomes a
:class:`Goal`, classified by :func:`pipeline.shape.curvature_class` with
``straight_tol_m``: |mean signed bow| below it is *straight*, else *convex*
(+x) or *concave*. Nothing is tuned to them. A goal also carries the gripper
poses measured at the last frame of its source episode (``pose_left`` /
``pose_right``), which the pose-oracle reference policy commands.

Sequences
---------
* **Paper sequence** (deterministic): the goals are taken per class in
  episode-id order (the first 2 straight, first 3 convex, first 3 concave
  test episodes) and placed in the order of ``sequence_pattern``: the j-th
  occurrence of a class in the pattern gets that class's j-th goal. The paper
  does not publish its interleaving; the default pattern alternates the
  curvature so that the sequence asks for curvature inversions, which the
  paper's Fig. 5 highlights (``convex, concave, straight, convex, concave,
  straight, convex, concave``).
* **Random sequences** (beyond the paper, the order sensitivity its §IV-E
  mentions): ``n_random_sequences`` sequences in sets of ``orders_per_set``.
  Set ``s`` draws, with ``rng = default_rng([seed, s])``, the pattern's class
  counts from the pool without replacement; each of its sequences is a random
  permutation of that set. Sequences depend only on the pool and ``seed``,
  so every policy and the baseline face the same ones; robot mode runs the
  first ``n_random_sequences_robot`` of them.

Light on purpose (numpy and pyarrow): scoring, viz and the report import it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import ConfigError
from pipeline.episodes import (
    TRACKED_EPISODE_SCHEMA,
    SchemaError,
    column_array,
    episode_path,
    read_info,
    read_table,
)
from pipeline.evaluation.config import CLASSES, GOAL_SPLITS, PAPER, RANDOM, EvaluateConfig, EvaluationError
from pipeline.layout import SHAPE_DIM
from pipeline.shape import N_POINTS, curvature_class, signed_bow


@dataclass(frozen=True)
class Goal:
    """One test goal: the final shape of a held-out episode."""

    episode: int
    shape: np.ndarray  # (18, 2)
    curvature: str
    bow_m: float
    end_left: np.ndarray | None = None  # (x, y, yaw) measured at the episode's last frame
    end_right: np.ndarray | None = None


def check_shape(values: Any, what: str) -> np.ndarray:
    """A flat or (18, 2) shape as a finite (18, 2) array, or an error naming ``what``."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size != SHAPE_DIM:
        raise EvaluationError(f"{what}: shape has {arr.size} values, expected {SHAPE_DIM} ({N_POINTS}x2)")
    if not np.isfinite(arr).all():
        raise EvaluationError(f"{what}: shape has non-finite values (NaN/inf)")
    return arr.reshape(N_POINTS, 2)


def make_goal(
    episode: int,
    shape: np.ndarray,
    straight_tol_m: float,
    what: str,
    end_left: np.ndarray | None = None,
    end_right: np.ndarray | None = None,
) -> Goal:
    q = check_shape(shape, what)
    return Goal(episode, q, curvature_class(q, straight_tol_m), signed_bow(q), end_left, end_right)


def load_goal_pool(tracked_dir: Path, straight_tol_m: float, split: str = "test") -> list[Goal]:
    """The goals of a split's episodes of a tracked folder, by episode id.

    ``split`` is ``test`` for every reported number; ``train`` exists so that
    parameters (e.g. the baseline's) can be tuned without seeing test shapes.
    """
    tracked_dir = Path(tracked_dir)
    if split not in GOAL_SPLITS:
        raise ConfigError(f"--goal-split: must be one of {list(GOAL_SPLITS)}, got {split!r}")
    info_path = tracked_dir / "meta" / "info.json"
    try:
        info = read_info(tracked_dir)
    except SchemaError as exc:
        raise EvaluationError(str(exc)) from exc
    try:
        ids = sorted(int(k) for k in info["split"][split])
    except (KeyError, TypeError, ValueError) as exc:
        raise EvaluationError(f"{info_path}: no usable split.{split} list ({exc})") from exc
    if not ids:
        raise EvaluationError(f"{info_path}: split.{split} is empty; there are no {split} goals")
    goals = []
    for k in ids:
        path = episode_path(tracked_dir, k)
        if not path.exists():
            raise EvaluationError(f"{path}: {split} episode {k} listed in split.{split} is missing")
        try:
            table = read_table(path, TRACKED_EPISODE_SCHEMA)
        except SchemaError as exc:
            raise EvaluationError(f"goal of {split} episode {k}: {exc}") from exc
        if table.num_rows == 0:
            raise EvaluationError(f"{path}: {split} episode {k} has no frames, so no goal")
        goals.append(
            make_goal(
                k,
                column_array(table, "goal")[-1],
                straight_tol_m,
                f"{path} (goal of {split} episode {k})",
                column_array(table, "pose_left")[-1],
                column_array(table, "pose_right")[-1],
            )
        )
    return goals


def sequence_name(kind: str, index: int) -> str:
    """``paper`` or ``random_000`` (random sequence indices start at 1)."""
    return PAPER if kind == PAPER else f"{RANDOM}_{index - 1:03d}"


@dataclass(frozen=True)
class SequenceSpec:
    """One test sequence: goals in order, with where it came from."""

    kind: str  # "paper" | "random"
    index: int  # 0 for the paper sequence, 1.. for random ones (the log's episode id)
    goals: tuple[Goal, ...]
    set_index: int | None = None
    order_index: int | None = None

    @property
    def name(self) -> str:
        return sequence_name(self.kind, self.index)


def pool_by_class(pool: Sequence[Goal], cfg: EvaluateConfig) -> dict[str, list[Goal]]:
    """Goals per curvature class, by episode id; error if a class has too few."""
    by_class = {c: sorted((g for g in pool if g.curvature == c), key=lambda g: g.episode) for c in CLASSES}
    need = cfg.class_counts()
    short = [c for c in CLASSES if len(by_class[c]) < need[c]]
    if short:
        have = ", ".join(f"{c}: {len(by_class[c])}/{need[c]}" for c in CLASSES)
        raise EvaluationError(
            f"goal pool: too few {', '.join(short)} shapes for evaluate.sequence_pattern ({have} available/needed "
            f"with evaluate.straight_tol_m={cfg.straight_tol_m} m among {len(pool)} episodes)"
        )
    return by_class


def make_paper_sequence(pool: Sequence[Goal], cfg: EvaluateConfig) -> SequenceSpec:
    by_class = pool_by_class(pool, cfg)
    used = {c: 0 for c in CLASSES}
    goals = []
    for c in cfg.sequence_pattern:
        goals.append(by_class[c][used[c]])
        used[c] += 1
    return SequenceSpec(PAPER, 0, tuple(goals))


def make_random_sequences(pool: Sequence[Goal], cfg: EvaluateConfig, n_sequences: int) -> list[SequenceSpec]:
    by_class = pool_by_class(pool, cfg)
    need = cfg.class_counts()
    out: list[SequenceSpec] = []
    for s in range(n_sequences // cfg.orders_per_set):
        rng = np.random.default_rng([cfg.seed, s])
        chosen: list[Goal] = []
        for c in CLASSES:
            idx = rng.choice(len(by_class[c]), size=need[c], replace=False)
            chosen.extend(by_class[c][int(i)] for i in sorted(idx))
        for o in range(cfg.orders_per_set):
            perm = rng.permutation(len(chosen))
            out.append(SequenceSpec(RANDOM, len(out) + 1, tuple(chosen[int(i)] for i in perm), s, o))
    return out


def make_sequences(pool: Sequence[Goal], cfg: EvaluateConfig, mode: str) -> list[SequenceSpec]:
    """The paper sequence followed by the mode's random sequences."""
    return [make_paper_sequence(pool, cfg), *make_random_sequences(pool, cfg, cfg.n_random(mode))]


def goal_classes(pool: Sequence[Goal]) -> dict[str, int]:
    """How many goals of each curvature class the pool holds."""
    return {c: sum(g.curvature == c for g in pool) for c in CLASSES}
