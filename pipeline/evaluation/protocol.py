"""The test protocols' goals and sequences (paper §IV-A "Testing Procedure", §IV-E).

Goals
-----
Goals come only from one split of a tracked folder (:func:`load_goal_pool`):
``split.test`` for every reported number; for tuning, ``split.val`` where the
folder has one (``ingest.n_val_episodes``), else ``split.train``
(:func:`selection_split`). Each
episode's goal (its final shape) becomes a :class:`Goal`, classified by
:func:`pipeline.core.shape.shape_class` with ``straight_tol_m``: *straight* when
every point is within the tolerance of the chord, *s_shape* when the shape
leaves the chord by the tolerance on both sides, else *convex* (+x) or
*concave*. S-shapes are in the pool (the single protocol runs them) but in no
balanced sequence. A goal also carries the gripper poses measured at the last
frame of its source episode (``end_left`` / ``end_right``), which the
end-pose replay reference policy commands, the source's commanded poses at 10 Hz
(``commands``, which the replay reference sends) and its duration. Episode ids are the collection order
(ingest numbers episodes as they were recorded).

A balanced class with fewer goals than the pattern needs is an error (the
default), or, with ``class_shortfall: s_shape_stand_in``, the S-shapes
nearest to that class stand in for it (:func:`class_distance`; for
*straight*, the smallest largest excursion from the chord), each marked
``stands_for`` in the logs and metrics. The default collection has a share
of stretch episodes (``collect.p_stretch``) that end straight in the sense of
:func:`pipeline.core.shape.shape_class` with ``straight_sag_m``, so its pools
need no stand-ins.

Protocols (names in :data:`~pipeline.evaluation.config.PROTOCOLS`)
------------------------------------------------------------------
* ``paper`` (:func:`make_paper_sequence`, Table I): the first goals in
  collection order that make the class counts of ``sequence_pattern`` (2
  straight, 3 convex, 3 concave), kept in collection order, as the paper's
  "first 8 of the 10 test shapes"; ``hold_s`` each, no reset.
* ``inversion`` (:func:`make_inversion_sequence`): the same first goals of
  each class placed in the order of ``sequence_pattern`` (the j-th occurrence
  of a class gets that class's j-th goal). The default pattern alternates the
  curvature, so the sequence asks for the curvature inversions of the
  paper's Fig. 5.
* ``random`` (:func:`make_random_sequences`, the order sensitivity of §IV-E):
  ``n_random_sequences`` sequences in sets of ``orders_per_set``. Set ``s``
  draws, with ``rng = default_rng([seed, s])``, the pattern's class counts
  from the pool without replacement; each of its sequences is a random
  permutation of that set. Robot mode runs the first
  ``n_random_sequences_robot`` of the same sequences.
* ``single`` (:func:`make_single_sequences`): every goal of the pool (S-shapes
  too) alone from the rig's start, in collection order, held
  ``single_hold_s`` (15 s: at the motion law's 0.02 m/s a 5 s hold ends short
  of a far goal). It separates reachability from sequencing; robot mode runs
  the first ``n_single_goals_robot``.
* ``from_source`` (:func:`make_from_source_sequences`, sim only): the first
  ``n_from_source_goals`` goals in collection order, each alone from its
  source episode's recorded start state (the rig snapshot collection saved at
  the end of the episode before it, ``episode_XXXXXX.state.npz`` in the raw
  folder, or the rig's start for a session's first episode), held the source
  episode's duration + ``from_source_margin_s``. Every goal is reachable by
  construction: replaying the source's recorded commands from that state
  reproduces it (the ``replay`` reference).

Every sequence starts at the rig's start (:meth:`pipeline.rig.robot.SimRig.reset_start`:
straight, the grippers at the stretch limit, settled: a state collection
visits) unless it names a recorded start. Every sequence runs
``rollout_seeds`` times (:func:`with_rollout_seeds`): seed 0 as is, seed r > 0
with a small perturbation of the start (``perturb_qvel``), so that every
policy, deterministic or not, carries the simulator's sensitivity.

Sequences depend only on the pool and the config, so every policy, the
baseline and the reference policies face the same ones.

Light on purpose (numpy and pyarrow): scoring, viz and the report import it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.config import ConfigError
from pipeline.core.mdp import SHAPE_DIM
from pipeline.core.shape import N_POINTS, S_SHAPE_RATIO, chord_excursions, shape_class, signed_bow
from pipeline.dataset.episodes import TRACKED_EPISODE_SCHEMA, SchemaError, column_array, episode_path, read_info, read_table
from pipeline.evaluation.config import (
    CLASSES,
    FROM_SOURCE,
    GOAL_CLASSES,
    GOAL_SPLITS,
    INVERSION,
    PAPER,
    PROTOCOLS,
    RANDOM,
    SINGLE,
    EvaluateConfig,
    EvaluationError,
)


@dataclass(frozen=True)
class Goal:
    """One test goal: the final shape of a held-out episode."""

    episode: int
    shape: np.ndarray  # (18, 2)
    curvature: str  # one of GOAL_CLASSES (pipeline.core.shape.shape_class)
    bow_m: float
    end_left: np.ndarray | None = None  # (x, y, yaw) measured at the episode's last frame
    end_right: np.ndarray | None = None
    stands_for: str | None = None  # the balanced class an S-shape stands in for (class_shortfall)
    commands: np.ndarray | None = field(
        default=None, compare=False
    )  # (T, 7): [t_s, xl, yl, xr, yr, yaw_l, yaw_r] per 10 Hz frame
    duration_s: float | None = None  # the source episode's length: its last frame's time (its goal) from its first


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
    s_shape_ratio: float = S_SHAPE_RATIO,
    sag_m: float = 0.0,
) -> Goal:
    q = check_shape(shape, what)
    return Goal(episode, q, shape_class(q, straight_tol_m, s_shape_ratio, sag_m), signed_bow(q), end_left, end_right)


def load_goal_pool(
    tracked_dir: Path,
    straight_tol_m: float,
    split: str = "test",
    s_shape_ratio: float = S_SHAPE_RATIO,
    sag_m: float = 0.0,
) -> list[Goal]:
    """The goals of a split's episodes of a tracked folder, by episode id.

    ``split`` is ``test`` for every reported number; ``train`` and ``val`` exist so that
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
        goal = make_goal(
            k,
            column_array(table, "goal")[-1],
            straight_tol_m,
            f"{path} (goal of {split} episode {k})",
            column_array(table, "pose_left")[-1],
            column_array(table, "pose_right")[-1],
            s_shape_ratio,
            sag_m,
        )
        times = np.asarray(table.column("timestamp").to_numpy(), dtype=np.float64)
        cmd_l, cmd_r = column_array(table, "cmd_left"), column_array(table, "cmd_right")
        commands = np.column_stack([times, cmd_l[:, :2], cmd_r[:, :2], cmd_l[:, 2], cmd_r[:, 2]])
        goals.append(replace(goal, commands=commands, duration_s=float(times[-1] - times[0])))
    return goals


def selection_split(tracked_dir: Path) -> str:
    """The goal split hyperparameters are chosen on: ``val`` where the tracked folder lists validation
    episodes (``ingest.n_val_episodes`` > 0), else ``train``. Never ``test``."""
    info_path = Path(tracked_dir) / "meta" / "info.json"
    try:
        split = read_info(Path(tracked_dir))["split"]
    except SchemaError as exc:
        raise EvaluationError(str(exc)) from exc
    except (KeyError, TypeError) as exc:
        raise EvaluationError(f"{info_path}: no split ({exc})") from exc
    if not isinstance(split, dict):
        raise EvaluationError(f"{info_path}: split is not an object")
    return "val" if split.get("val") else "train"


def sequence_name(kind: str, index: int, rollout_seed: int = 0) -> str:
    """``paper``, ``inversion``, or ``random_000`` / ``single_000`` / ``from_source_000`` (their indices
    start at 1); rollout seed r > 0 adds ``_r<r>``."""
    base = kind if kind in (PAPER, INVERSION) else f"{kind}_{index - 1:03d}"
    return f"{base}_r{rollout_seed}" if rollout_seed else base


@dataclass(frozen=True)
class SequenceSpec:
    """One test sequence: goals in order, their hold, and the protocol it belongs to."""

    kind: str  # the protocol: one of PROTOCOLS
    index: int  # 0 for paper and inversion, 1.. within random, single and from_source (the log's episode id)
    goals: tuple[Goal, ...]
    set_index: int | None = None
    order_index: int | None = None
    hold_s: float = 5.0  # each goal is held this long
    start_state: Path | None = None  # a recorded rig snapshot to start from (from_source); None: the rig's start
    rollout_seed: int = 0  # 0: as is; r > 0: the start perturbed (pipeline.evaluation.rollout.perturbation_seed)

    @property
    def name(self) -> str:
        return sequence_name(self.kind, self.index, self.rollout_seed)


def class_distance(goal: Goal, cls: str) -> float:
    """How far a goal is from a balanced class (lower is nearer): the largest excursion from the
    chord for ``straight``, the excursion to the wrong side minus the right one for a bow."""
    above, below = chord_excursions(goal.shape)
    return {"straight": max(above, below), "convex": below - above, "concave": above - below}[cls]


def pool_by_class(pool: Sequence[Goal], cfg: EvaluateConfig) -> dict[str, list[Goal]]:
    """Goals per balanced class, in collection order; a class short of goals is an error, or
    (``class_shortfall: s_shape_stand_in``) gets the S-shapes nearest to it, marked ``stands_for``."""
    by_class = {c: sorted((g for g in pool if g.curvature == c), key=lambda g: g.episode) for c in CLASSES}
    need = cfg.class_counts()
    if cfg.class_shortfall == "s_shape_stand_in":
        spare = sorted((g for g in pool if g.curvature not in CLASSES), key=lambda g: g.episode)
        for c in CLASSES:
            n = need[c] - len(by_class[c])
            if n > 0:
                nearest = sorted(spare, key=lambda g: (class_distance(g, c), g.episode))[:n]
                by_class[c] += [replace(g, stands_for=c) for g in nearest]
                taken = {g.episode for g in nearest}
                spare = [g for g in spare if g.episode not in taken]
    short = [c for c in CLASSES if len(by_class[c]) < need[c]]
    if short:
        have = ", ".join(f"{c}: {len(by_class[c])}/{need[c]}" for c in CLASSES)
        n_s = sum(g.curvature not in CLASSES for g in pool)
        raise EvaluationError(
            f"goal pool: too few {', '.join(short)} shapes for evaluate.sequence_pattern ({have} available/needed "
            f"with evaluate.straight_tol_m={cfg.straight_tol_m} m among {len(pool)} episodes, {n_s} of them S-shapes, "
            f"evaluate.class_shortfall={cfg.class_shortfall})"
        )
    return by_class


def _first_per_class(pool: Sequence[Goal], cfg: EvaluateConfig) -> dict[str, list[Goal]]:
    need = cfg.class_counts()
    return {c: goals[: need[c]] for c, goals in pool_by_class(pool, cfg).items()}


def make_paper_sequence(pool: Sequence[Goal], cfg: EvaluateConfig) -> SequenceSpec:
    """The first goals in collection order that make the pattern's class counts, in that order."""
    chosen = [g for goals in _first_per_class(pool, cfg).values() for g in goals]
    return SequenceSpec(PAPER, 0, tuple(sorted(chosen, key=lambda g: g.episode)), hold_s=cfg.hold_s)


def make_inversion_sequence(pool: Sequence[Goal], cfg: EvaluateConfig) -> SequenceSpec:
    """The same goals as the paper sequence, placed in ``sequence_pattern``'s order."""
    first = _first_per_class(pool, cfg)
    used = {c: 0 for c in CLASSES}
    goals = []
    for c in cfg.sequence_pattern:
        goals.append(first[c][used[c]])
        used[c] += 1
    return SequenceSpec(INVERSION, 0, tuple(goals), hold_s=cfg.hold_s)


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
            out.append(SequenceSpec(RANDOM, len(out) + 1, tuple(chosen[int(i)] for i in perm), s, o, cfg.hold_s))
    return out


def make_single_sequences(pool: Sequence[Goal], cfg: EvaluateConfig, n_goals: int) -> list[SequenceSpec]:
    """The first ``n_goals`` goals in collection order, each alone, held ``single_hold_s``."""
    ordered = sorted(pool, key=lambda g: g.episode)[:n_goals]
    return [SequenceSpec(SINGLE, i + 1, (g,), hold_s=cfg.single_hold_s) for i, g in enumerate(ordered)]


def source_start(raw_dir: Path, episode: int) -> Path | None:
    """The recorded start of ``episode``: the snapshot saved at the end of the episode before it in the same
    session (``<raw_dir>/episode_XXXXXX.state.npz``), or ``None`` (the rig's start) for a session's first episode."""
    raw_dir = Path(raw_dir)
    manifest = raw_dir / "collect.json"
    try:
        sessions = json.loads(manifest.read_text())["sessions"]
        firsts = {int(s["first_episode"]) for s in sessions}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EvaluationError(f"{manifest}: no usable sessions list for the from_source protocol ({exc})") from exc
    if episode in firsts:
        return None
    path = raw_dir / f"episode_{episode - 1:06d}.state.npz"
    if not path.is_file():
        raise EvaluationError(f"{path}: the recorded start of episode {episode} (from_source protocol) is missing")
    return path


def from_source_hold_s(goal: Goal, cfg: EvaluateConfig) -> float:
    """The source episode's duration + ``from_source_margin_s``, up to a whole policy query."""
    if goal.duration_s is None:
        raise EvaluationError(f"goal of episode {goal.episode}: no source duration for the from_source protocol")
    return math.ceil((goal.duration_s + cfg.from_source_margin_s) * cfg.policy_rate_hz - 1e-9) / cfg.policy_rate_hz


def make_from_source_sequences(
    pool: Sequence[Goal], cfg: EvaluateConfig, n_goals: int, raw_dir: Path | None
) -> list[SequenceSpec]:
    """The first ``n_goals`` goals in collection order, each alone from its source episode's recorded start."""
    ordered = sorted(pool, key=lambda g: g.episode)[:n_goals]
    if not ordered:
        return []
    if raw_dir is None:
        raise ConfigError("the from_source protocol needs the raw folder of the goals' collection (--raw)")
    return [
        SequenceSpec(FROM_SOURCE, i + 1, (g,), hold_s=from_source_hold_s(g, cfg), start_state=source_start(raw_dir, g.episode))
        for i, g in enumerate(ordered)
    ]


def with_rollout_seeds(specs: Sequence[SequenceSpec], n_seeds: int) -> list[SequenceSpec]:
    """Each sequence once per rollout seed 0..n_seeds-1 (seed-major: every seed-0 run first)."""
    return [replace(spec, rollout_seed=r) for r in range(n_seeds) for spec in specs]


def make_sequences(
    pool: Sequence[Goal],
    cfg: EvaluateConfig,
    mode: str,
    protocols: Sequence[str] | None = None,
    raw_dir: Path | None = None,
    rollout_seeds: int | None = None,
) -> list[SequenceSpec]:
    """The sequences of ``protocols`` (default: ``cfg.protocols``), in :data:`PROTOCOLS` order, each
    under ``rollout_seeds`` rollout seeds (default: ``cfg.n_rollout_seeds(mode, "test")``)."""
    wanted = cfg.protocols if protocols is None else tuple(protocols)
    unknown = [p for p in wanted if p not in PROTOCOLS]
    if unknown:
        raise ConfigError(f"unknown protocol(s) {unknown} (known: {', '.join(PROTOCOLS)})")
    makers = {
        PAPER: lambda: [make_paper_sequence(pool, cfg)],
        INVERSION: lambda: [make_inversion_sequence(pool, cfg)],
        RANDOM: lambda: make_random_sequences(pool, cfg, cfg.n_random(mode)),
        SINGLE: lambda: make_single_sequences(pool, cfg, cfg.n_single(mode, len(pool))),
        FROM_SOURCE: lambda: make_from_source_sequences(pool, cfg, cfg.n_from_source(mode, len(pool)), raw_dir),
    }
    specs = [spec for p in PROTOCOLS if p in wanted for spec in makers[p]()]
    return with_rollout_seeds(specs, cfg.n_rollout_seeds(mode, "test") if rollout_seeds is None else rollout_seeds)


def stand_ins(sequences: Sequence[SequenceSpec]) -> list[dict[str, Any]]:
    """Every S-shape that stands in for a balanced class, once: ``{episode, stands_for}``."""
    seen = {(g.episode, g.stands_for) for s in sequences for g in s.goals if g.stands_for}
    return [{"episode": k, "stands_for": c} for k, c in sorted(seen)]


def goal_classes(pool: Sequence[Goal]) -> dict[str, int]:
    """How many goals of each class (S-shapes included) the pool holds."""
    return {c: sum(g.curvature == c for g in pool) for c in GOAL_CLASSES}
