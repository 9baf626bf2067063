"""Goal-conditioned offline dataset with goal relabelling (paper §III-C, §IV-A).

Contract
--------
Input: a tracked folder (``processed/<material>/tracked/``) of
``episode_XXXXXX.parquet`` files in :data:`TRACKED_EPISODE_SCHEMA` plus
``meta/info.json`` with ``split.train`` / ``split.test`` episode ids and
each episode's ``session`` (:mod:`pipeline.dataset.episodes`; none: all session 0).
Within a session consecutive ids are consecutive in time: episode k+1 starts
where k ended. A new session starts from the straight rope, not where the
previous episode ended, so no relabelling chain crosses a session boundary.
Only ``split.train`` episodes are read; ``split.test`` (and ``split.val``) ones never enter the
dataset, not even as goals of another episode.

Output (:func:`write_dataset`): ``dataset.npz`` with one row per transition

* ``observations`` float32 (T, 78): ``g || s = [q^d (36) || q^c (36), p_l (2),
  p_r (2), o_l, o_r]`` (eq. 3; goal first), poses measured;
* ``actions`` float32 (T, 6): desired poses ``[p_l^d, p_r^d, o_l^d, o_r^d]``;
* ``rewards`` float32 (T,): ``r_t = -RMSE(q^d, q^c_{t+1})`` (eq. 4);
* ``terminals`` float32 (T,): 1 on the last row of every episode;
* ``episode_ids`` / ``source_ids`` / ``frame_ids`` int64 (T,): the augmented
  episode, and the tracked episode and frame each row was taken from;

plus per-episode arrays (``episode_strategy``, ``episode_goal_source``,
``episode_goal_frame``, ``episode_length``), ``stats.json`` and the resolved
``config.json``.

Reward timing. d3rlpy stores ``(o_t, a_t, r_t)`` per row and takes
``o_{t+1}`` from the next row, so ``r_t`` is the reward *of reaching*
``s_{t+1}`` after ``a_t``: ``-RMSE(goal, shape_{t+1})``. The final frame of
an episode is therefore not a row of its own; it only scores the last
(terminal) row, whose reward is 0 when the goal is the episode's own final
shape. On a row whose successor row starts the next tracked episode (inter,
mixed), ``s_{t+1}`` is that episode's first frame, the same physical instant
as the previous episode's last one, so rewards always match the next row.

Goal relabelling, ``ratio`` r: the dataset holds r x N episodes for N
training episodes: the N originals plus (r-1) x N relabelled ones. Starting
episodes are drawn as shuffled passes over the eligible episodes, so every
episode seeds about r-1 relabels. Deterministic given ``seed``.

* ``intra``: goal = shape at an intermediate frame k of the same episode; the
  episode is cut at k.
* ``inter``: goal = final shape of a future episode m (at most
  ``max_future_episodes`` ahead, all in between in the train split and in
  the same session); the episodes in between are concatenated and keep their
  own commanded actions.
* ``mixed``: goal = an intermediate shape at frame k of a future episode; the
  chain is cut at k.

Actions of a cut episode (``relabel_actions``):

* ``recorded`` (default; the paper's method, as HER): goals and rewards are
  recomputed, the recorded commanded actions are kept.
* ``cut_pose``: every row of the cut episode gets the gripper pose measured at
  k as its action (the commanded pose is the target of the *whole* motion and
  does not produce the shape at k; the measured one does). This rewrites the
  manoeuvre of an inversion episode cut in its compress phase (its stretch
  rows get the compressed pose), which is why it is not the default.

Params: the ``augment`` section (:class:`AugmentConfig`); the per-dataset
``ratio`` comes from the stage's command line (dvc.yaml foreach).
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.config import MAX_RATIO, MAX_SEED, ConfigError, check, check_range, to_dict
from pipeline.core.files import atomic_write_bytes, atomic_write_json, staged_dir
from pipeline.core.mdp import ACTION_DIM, OBS_DIM, make_observations, state_rows
from pipeline.core.progress import progress_bar
from pipeline.core.shape import rmse
from pipeline.core.workspace import poses_to_action
from pipeline.dataset.episodes import (
    TRACKED_EPISODE_SCHEMA,
    SchemaError,
    column_array,
    episode_path,
    episode_sessions,
    list_episodes,
    read_info,
    read_table,
)
from pipeline.train.runs import STRATEGIES

DATASET_FILE = "dataset.npz"
STATS_FILE = "stats.json"
CONFIG_FILE = "config.json"
ORIGINAL = "original"
RELABEL_ACTIONS = ("recorded", "cut_pose")

# Arrays of dataset.npz: name -> (dtype, trailing shape); T rows or E episodes.
ROW_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "observations": ("float32", (OBS_DIM,)),
    "actions": ("float32", (ACTION_DIM,)),
    "rewards": ("float32", ()),
    "terminals": ("float32", ()),
    "episode_ids": ("int64", ()),
    "source_ids": ("int64", ()),
    "frame_ids": ("int64", ()),
}
EPISODE_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    "episode_strategy": ("str", ()),
    "episode_goal_source": ("int64", ()),
    "episode_goal_frame": ("int64", ()),
    "episode_length": ("int64", ()),
}


@dataclass(frozen=True)
class AugmentConfig:
    """The ``augment`` section of params.yaml."""

    strategy: str = "intra"  # goal relabelling: intra | inter | mixed (paper §III-C)
    seed: int = 0  # relabelling RNG seed
    min_cut_frames: int = 3  # fewest transitions in an intra/mixed cut (k >= this)
    max_future_episodes: int = 3  # inter/mixed: goal episode at most this many ahead
    relabel_actions: str = "recorded"  # recorded (paper, HER) | cut_pose: actions of a cut episode

    def validate(self, prefix: str = "augment") -> None:
        check(
            self.strategy in STRATEGIES,
            f"{prefix}.strategy",
            f"must be one of {list(STRATEGIES)}, got {self.strategy!r}",
        )
        check_range(self.seed, f"{prefix}.seed", lo=0, hi=MAX_SEED)
        check(
            self.relabel_actions in RELABEL_ACTIONS,
            f"{prefix}.relabel_actions",
            f"must be one of {list(RELABEL_ACTIONS)}, got {self.relabel_actions!r}",
        )
        check_range(self.min_cut_frames, f"{prefix}.min_cut_frames", lo=1, hi=100_000)
        check_range(self.max_future_episodes, f"{prefix}.max_future_episodes", lo=1, hi=100_000)


def check_ratio(ratio: float, key: str = "augment.ratio") -> float:
    """The augmentation ratio r >= 1 (1 = no augmentation)."""
    if isinstance(ratio, bool) or not isinstance(ratio, int | float):
        raise ConfigError(f"{key}: expected a number, got {ratio!r}")
    check_range(float(ratio), key, lo=1.0, hi=MAX_RATIO)
    return float(ratio)


# --------------------------------------------------------------------------- tracked input


@dataclass(frozen=True)
class TrackedEpisode:
    """The columns of one tracked episode that the MDP needs (frames x ...)."""

    index: int
    shape: np.ndarray  # (F, 36) tracked shape q^c
    pose_left: np.ndarray  # (F, 3) measured (x, y, yaw)
    pose_right: np.ndarray
    cmd_left: np.ndarray  # (F, 3) commanded (desired) pose
    cmd_right: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.shape.shape[0])

    def state(self, rows: slice) -> np.ndarray:
        """``s = [q^c, p_l, p_r, o_l, o_r]`` (42) of the frames in ``rows``."""
        return state_rows(self.shape[rows], self.pose_left[rows], self.pose_right[rows])

    def commanded(self, rows: slice) -> np.ndarray:
        return poses_to_action(self.cmd_left[rows], self.cmd_right[rows])

    def measured_action(self, frame: int) -> np.ndarray:
        """The measured gripper poses at ``frame``, in the action layout."""
        return poses_to_action(self.pose_left[frame], self.pose_right[frame])


@dataclass(frozen=True)
class TrackedSet:
    """The training episodes of a tracked folder, its split and each episode's session."""

    folder: Path
    episodes: Mapping[int, TrackedEpisode]
    train_ids: tuple[int, ...]
    test_ids: tuple[int, ...]
    fps: float
    sessions: Mapping[int, int] = field(default_factory=dict)  # episode -> session; absent: 0

    def session_of(self, episode: int) -> int:
        return self.sessions.get(episode, 0)


def read_tracked_episode(path: Path, expected_index: int | None = None) -> TrackedEpisode:
    """One schema-checked tracked episode; errors name ``path``."""
    table = read_table(path, TRACKED_EPISODE_SCHEMA)
    if table.num_rows == 0:
        raise SchemaError(f"{path}: episode has no frames")
    index = np.asarray(table.column("episode_index").to_numpy())
    if expected_index is not None and not np.all(index == expected_index):
        raise SchemaError(f"{path}: episode_index column is {sorted(set(index.tolist()))}, expected {expected_index}")
    frames = np.asarray(table.column("frame_index").to_numpy())
    if np.any(np.diff(frames) <= 0):
        raise SchemaError(f"{path}: frame_index is not strictly increasing")
    columns = {name: column_array(table, name) for name in ("shape", "pose_left", "pose_right", "cmd_left", "cmd_right")}
    for name, values in columns.items():
        # Refused here, naming the episode: written on, NaN observations would reach train, which refuses the dataset.
        if bad := np.flatnonzero(~np.isfinite(values).all(axis=1)).tolist():
            shown = ", ".join(str(int(frames[i])) for i in bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
            raise SchemaError(f"{path}: episode {int(index[0])}: {name} is not finite (NaN or inf) at frame(s) {shown}")
    return TrackedEpisode(index=int(index[0]), **columns)


def read_tracked(folder: Path) -> TrackedSet:
    """Read the ``split.train`` episodes of a tracked folder (test ones are not opened)."""
    folder = Path(folder)
    files = list_episodes(folder)
    if not files:
        raise SchemaError(f"{folder}: no episode_*.parquet files (empty tracked folder)")
    info = read_info(folder)
    info_path = folder / "meta" / "info.json"
    split = info.get("split")
    if not isinstance(split, Mapping) or "train" not in split:
        raise SchemaError(f"{info_path}: missing split.train")
    train_ids = tuple(sorted(int(i) for i in split["train"]))
    test_ids = tuple(sorted(int(i) for i in split.get("test", [])))
    val_ids = tuple(sorted(int(i) for i in split.get("val", [])))
    for name, held_out in (("test", test_ids), ("val", val_ids)):
        if overlap := sorted(set(train_ids) & set(held_out)):
            raise SchemaError(f"{info_path}: episodes {overlap} are in both split.train and split.{name}")
    if not train_ids:
        raise SchemaError(f"{info_path}: split.train is empty")
    episodes = {}
    for i in train_ids:
        path = episode_path(folder, i)
        if not path.exists():
            raise SchemaError(f"{path}: listed in split.train but missing")
        episodes[i] = read_tracked_episode(path, expected_index=i)
    return TrackedSet(
        folder=folder,
        episodes=episodes,
        train_ids=train_ids,
        test_ids=test_ids,
        fps=float(info.get("fps", 10)),
        sessions=episode_sessions(info),
    )


# --------------------------------------------------------------------------- relabelling


@dataclass(frozen=True)
class Segment:
    """``n_rows`` rows of tracked episode ``source`` from its frame 0.

    ``action_frame`` set: every row's action is the measured pose at that frame.
    """

    source: int
    n_rows: int
    action_frame: int | None = None


@dataclass(frozen=True)
class EpisodePlan:
    """One augmented episode: consecutive segments, goal = shape at (goal_source, goal_frame)."""

    strategy: str
    segments: tuple[Segment, ...]
    goal_source: int
    goal_frame: int


def original_plan(ep: TrackedEpisode) -> EpisodePlan:
    """The episode as recorded: goal = its final shape, commanded actions."""
    last = ep.n_frames - 1
    return EpisodePlan(ORIGINAL, (Segment(ep.index, last),), ep.index, last)


def plan_intra(ep: TrackedEpisode, k: int, cut_pose: bool = False) -> EpisodePlan:
    """Cut ``ep`` at frame ``k``; goal = shape_k; actions recorded, or (``cut_pose``) the pose measured at k."""
    return EpisodePlan("intra", (Segment(ep.index, k, action_frame=k if cut_pose else None),), ep.index, k)


def plan_inter(chain: Sequence[TrackedEpisode]) -> EpisodePlan:
    """Concatenate ``chain``; goal = final shape of its last episode; own actions."""
    segments = tuple(Segment(ep.index, ep.n_frames - 1) for ep in chain)
    return EpisodePlan("inter", segments, chain[-1].index, chain[-1].n_frames - 1)


def plan_mixed(chain: Sequence[TrackedEpisode], k: int, cut_pose: bool = False) -> EpisodePlan:
    """Concatenate ``chain`` cut at frame ``k`` of its last episode (its actions as in :func:`plan_intra`)."""
    head = tuple(Segment(ep.index, ep.n_frames - 1) for ep in chain[:-1])
    cut = Segment(chain[-1].index, k, action_frame=k if cut_pose else None)
    return EpisodePlan("mixed", (*head, cut), chain[-1].index, k)


def _cut_frames(ep: TrackedEpisode, cfg: AugmentConfig) -> range:
    """Intermediate frames k a cut may end at: >= min_cut_frames rows, before the final frame."""
    return range(cfg.min_cut_frames, ep.n_frames - 1)


def _future_chains(tracked: TrackedSet, start: int, cfg: AugmentConfig) -> list[list[TrackedEpisode]]:
    """Chains start..m, m in (start, start + max_future], all consecutive training episodes of one session."""
    chains, chain = [], [tracked.episodes[start]]
    session = tracked.session_of(start)
    for m in range(start + 1, start + cfg.max_future_episodes + 1):
        if m not in tracked.episodes or tracked.episodes[m].n_frames < 2 or tracked.session_of(m) != session:
            break  # a test episode, a gap, an empty episode or a new session breaks continuity
        chain = [*chain, tracked.episodes[m]]
        chains.append(chain)
    return chains


Sampler = Callable[[TrackedSet, int, AugmentConfig, np.random.Generator], EpisodePlan | None]


def sample_intra(tracked: TrackedSet, start: int, cfg: AugmentConfig, rng: np.random.Generator) -> EpisodePlan | None:
    ep = tracked.episodes[start]
    ks = _cut_frames(ep, cfg)
    return plan_intra(ep, int(rng.choice(ks)), cfg.relabel_actions == "cut_pose") if len(ks) else None


def sample_inter(tracked: TrackedSet, start: int, cfg: AugmentConfig, rng: np.random.Generator) -> EpisodePlan | None:
    chains = _future_chains(tracked, start, cfg)
    return plan_inter(chains[int(rng.integers(len(chains)))]) if chains else None


def sample_mixed(tracked: TrackedSet, start: int, cfg: AugmentConfig, rng: np.random.Generator) -> EpisodePlan | None:
    chains = [c for c in _future_chains(tracked, start, cfg) if len(_cut_frames(c[-1], cfg))]
    if not chains:
        return None
    chain = chains[int(rng.integers(len(chains)))]
    return plan_mixed(chain, int(rng.choice(_cut_frames(chain[-1], cfg))), cfg.relabel_actions == "cut_pose")


SAMPLERS: dict[str, Sampler] = {"intra": sample_intra, "inter": sample_inter, "mixed": sample_mixed}


def plan_dataset(tracked: TrackedSet, ratio: float, cfg: AugmentConfig) -> list[EpisodePlan]:
    """The N originals plus round((ratio - 1) x N) relabelled episodes."""
    ratio = check_ratio(ratio)
    rng = np.random.default_rng(cfg.seed)
    usable = [i for i in tracked.train_ids if tracked.episodes[i].n_frames >= 2]
    plans = [original_plan(tracked.episodes[i]) for i in usable]
    n_new = round((ratio - 1.0) * len(plans))
    if n_new == 0:
        return plans
    sampler = SAMPLERS[cfg.strategy]
    # Eligibility does not depend on the RNG: probe each start once.
    eligible = [i for i in usable if sampler(tracked, i, cfg, np.random.default_rng(0)) is not None]
    if not eligible:
        raise ConfigError(
            f"augment.strategy: no training episode of {tracked.folder} can be relabelled with "
            f"{cfg.strategy!r} (min_cut_frames={cfg.min_cut_frames}, max_future_episodes={cfg.max_future_episodes})"
        )
    starts: list[int] = []
    while len(starts) < n_new:
        starts.extend(int(i) for i in rng.permutation(eligible))
    for start in starts[:n_new]:
        plan = sampler(tracked, start, cfg, rng)
        assert plan is not None
        plans.append(plan)
    return plans


# --------------------------------------------------------------------------- transitions


@dataclass(frozen=True)
class GoalDataset:
    """Transition arrays (see module docstring) plus per-episode metadata."""

    rows: Mapping[str, np.ndarray]
    episodes: Mapping[str, np.ndarray]

    @property
    def n_transitions(self) -> int:
        return int(self.rows["rewards"].shape[0])

    @property
    def n_episodes(self) -> int:
        return int(self.episodes["episode_length"].shape[0])


def episode_rows(tracked: TrackedSet, plan: EpisodePlan) -> dict[str, np.ndarray]:
    """The transitions of one planned episode (float64; cast on assembly)."""
    goal = tracked.episodes[plan.goal_source].shape[plan.goal_frame]
    states, actions, next_shapes, sources, frames = [], [], [], [], []
    for i, seg in enumerate(plan.segments):
        ep = tracked.episodes[seg.source]
        rows = slice(0, seg.n_rows)
        states.append(ep.state(rows))
        if seg.action_frame is None:
            actions.append(ep.commanded(rows))
        else:
            actions.append(np.repeat(ep.measured_action(seg.action_frame)[None], seg.n_rows, axis=0))
        # s_{t+1} of the segment's last row: the next segment's first frame
        # (same instant, see module docstring) or this episode's next frame.
        follow = (
            tracked.episodes[plan.segments[i + 1].source].shape[:1]
            if i + 1 < len(plan.segments)
            else ep.shape[seg.n_rows : seg.n_rows + 1]
        )
        next_shapes.append(np.concatenate([ep.shape[1 : seg.n_rows], follow], axis=0))
        sources.append(np.full(seg.n_rows, seg.source, dtype=np.int64))
        frames.append(np.arange(seg.n_rows, dtype=np.int64))
    state = np.concatenate(states)
    n = state.shape[0]
    terminals = np.zeros(n)
    terminals[-1] = 1.0
    return {
        "observations": make_observations(np.repeat(goal[None], n, axis=0), state),
        "actions": np.concatenate(actions),
        "rewards": -rmse(goal, np.concatenate(next_shapes)),
        "terminals": terminals,
        "source_ids": np.concatenate(sources),
        "frame_ids": np.concatenate(frames),
    }


def make_goal_dataset(tracked: TrackedSet, plans: Sequence[EpisodePlan]) -> GoalDataset:
    """Assemble planned episodes into the float32 transition arrays."""
    with progress_bar(len(plans), "augment", "ep") as bar:
        parts = []
        for p in plans:
            parts.append(episode_rows(tracked, p))
            bar.update(1)
    lengths = np.array([p["rewards"].shape[0] for p in parts], dtype=np.int64)
    rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    rows["episode_ids"] = np.repeat(np.arange(len(parts), dtype=np.int64), lengths)
    rows = {k: rows[k].astype(ROW_ARRAYS[k][0]) for k in ROW_ARRAYS}
    episodes = {
        "episode_strategy": np.array([p.strategy for p in plans]),
        "episode_goal_source": np.array([p.goal_source for p in plans], dtype=np.int64),
        "episode_goal_frame": np.array([p.goal_frame for p in plans], dtype=np.int64),
        "episode_length": lengths,
    }
    return GoalDataset(rows=rows, episodes=episodes)


def augment_tracked(tracked: TrackedSet, ratio: float, cfg: AugmentConfig) -> GoalDataset:
    """Plan and assemble the goal-conditioned dataset of one material."""
    return make_goal_dataset(tracked, plan_dataset(tracked, ratio, cfg))


def dataset_stats(dataset: GoalDataset, tracked: TrackedSet) -> dict[str, Any]:
    rewards = dataset.rows["rewards"]
    strategies, counts = np.unique(dataset.episodes["episode_strategy"], return_counts=True)
    sources = sorted({int(i) for i in dataset.rows["source_ids"]} | {int(i) for i in dataset.episodes["episode_goal_source"]})
    return {
        "n_episodes": dataset.n_episodes,
        "n_transitions": dataset.n_transitions,
        "n_original_episodes": int(np.sum(dataset.episodes["episode_strategy"] == ORIGINAL)),
        "episodes_per_strategy": {str(s): int(c) for s, c in zip(strategies, counts, strict=True)},
        "reward_mean": float(rewards.mean()),
        "reward_min": float(rewards.min()),
        "reward_max": float(rewards.max()) + 0.0,  # no "-0.0" in the JSON
        "mean_episode_length": float(dataset.episodes["episode_length"].mean()),
        "source_episodes": sources,
        "excluded_test_episodes": list(tracked.test_ids),
        "fps": tracked.fps,
    }


# --------------------------------------------------------------------------- files


def write_dataset(out: Path, dataset: GoalDataset, stats: Mapping[str, Any], config: Mapping[str, Any]) -> None:
    """Write ``dataset.npz`` (atomically), ``stats.json`` and ``config.json`` into ``out``."""
    buf = io.BytesIO()
    arrays: dict[str, Any] = {**dataset.rows, **dataset.episodes}
    np.savez_compressed(buf, **arrays)
    # Built aside and swapped in whole: a failed or killed rerun leaves the old dataset.
    with staged_dir(Path(out)) as tmp:
        atomic_write_bytes(tmp / DATASET_FILE, buf.getvalue())
        atomic_write_json(tmp / STATS_FILE, dict(stats))
        atomic_write_json(tmp / CONFIG_FILE, dict(config))


def read_dataset(folder: Path) -> GoalDataset:
    """Load and check a ``dataset.npz``; every error names the file."""
    path = Path(folder) / DATASET_FILE
    if not path.exists():
        raise SchemaError(f"{path}: missing dataset file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as exc:
        raise SchemaError(f"{path}: not a readable .npz ({exc})") from exc
    rows = _checked(path, data, ROW_ARRAYS)
    episodes = _checked(path, data, EPISODE_ARRAYS)
    n = rows["rewards"].shape[0]
    if n == 0:
        raise SchemaError(f"{path}: dataset has no transitions")
    for name, arr in rows.items():
        if arr.shape[0] != n:
            raise SchemaError(f"{path}: {name} has {arr.shape[0]} rows, rewards has {n}")
    if rows["terminals"][-1] != 1.0:
        raise SchemaError(f"{path}: the last transition is not terminal")
    if int(episodes["episode_length"].sum()) != n or int(rows["terminals"].sum()) != episodes["episode_length"].shape[0]:
        raise SchemaError(f"{path}: episode lengths/terminals do not add up to {n} transitions")
    for name in ("observations", "actions", "rewards"):
        if not np.all(np.isfinite(rows[name])):
            raise SchemaError(f"{path}: {name} has non-finite values")
    return GoalDataset(rows=rows, episodes=episodes)


def _checked(
    path: Path, data: Mapping[str, np.ndarray], spec: Mapping[str, tuple[str, tuple[int, ...]]]
) -> dict[str, np.ndarray]:
    out = {}
    for name, (dtype, tail) in spec.items():
        if name not in data:
            raise SchemaError(f"{path}: missing array {name!r}")
        arr = data[name]
        kind_ok = arr.dtype.kind == "U" if dtype == "str" else arr.dtype == np.dtype(dtype)
        if not kind_ok or arr.ndim != 1 + len(tail) or tuple(arr.shape[1:]) != tail:
            raise SchemaError(
                f"{path}: array {name!r} is {arr.dtype}{list(arr.shape)}, expected {dtype}[N{''.join(f', {d}' for d in tail)}]"
            )
        out[name] = arr
    return out


@dataclass(frozen=True)
class AugmentResult:
    dataset: GoalDataset
    stats: dict[str, Any]
    config: dict[str, Any]


def run_augment(tracked_folder: Path, out: Path, material: str, ratio: float, cfg: AugmentConfig) -> AugmentResult:
    """Read, augment and write one material's dataset; returns what was written."""
    ratio = check_ratio(ratio)
    tracked = read_tracked(tracked_folder)
    dataset = augment_tracked(tracked, ratio, cfg)
    stats = dataset_stats(dataset, tracked)
    config = {
        "augment": to_dict(cfg),
        "material": material,
        "ratio": int(ratio) if math.isclose(ratio, round(ratio)) else ratio,
        "tracked": str(tracked_folder),
        "n_train_episodes": len(tracked.train_ids),
    }
    write_dataset(out, dataset, stats, config)
    return AugmentResult(dataset=dataset, stats=stats, config=config)
