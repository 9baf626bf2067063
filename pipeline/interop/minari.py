"""Minari export of the goal-relabelled datasets and of the held-out test episodes.

Minari is the Farama standard for offline-RL datasets (D4RL's successor).
This module writes the project's transitions as genuine Minari datasets,
through Minari's own ``create_dataset_from_buffers``, and reads them back.

Contract
--------
Inputs

* an augmented dataset (:mod:`pipeline.dataset.relabel`: ``dataset.npz`` and
  ``config.json`` in ``processed/datasets/<material>-<ratio>``) together with
  the tracked folder it was built from (``processed/<material>/tracked``),
  :func:`export_augmented`;
* or the tracked folder alone, :func:`export_held_out`: its ``split.test``
  episodes as recorded, each with its own final shape as the goal (the
  paper's test goals, §IV-A), built by :mod:`pipeline.dataset.relabel`'s relabelling
  code for originals (:func:`~pipeline.dataset.relabel.original_plan`,
  :func:`~pipeline.dataset.relabel.make_goal_dataset`), so they are exactly the MDP
  of the training data.

Output: ``<root>/<dataset id>/data`` (Minari's ``hdf5`` format, its default),
where ``root`` plays the part of ``MINARI_DATASETS_PATH`` (the project keeps
it under ``processed/minari``, never ``~/.minari``). Ids (namespace
:data:`NAMESPACE`):

* ``dlo/<material>-<ratio>x-<strategy>-v<version>``, e.g. ``dlo/soft-8x-intra-v0``
  (a ratio of 1.5 reads ``1p5x``);
* ``dlo/<material>-test-v<version>``, e.g. ``dlo/soft-test-v0``.

An export replaces an earlier one of the same id, swapped in whole
(:func:`pipeline.core.files.staged_dir`): a failed export leaves the old one.

Episodes: one Minari episode per dataset episode, same order, id = the
dataset's ``episode_ids``. With T rows:

* ``observations``: the GoalEnv dict of :class:`pipeline.interop.env.DloShapeEnv`'s
  observation space, T + 1 entries. Entry t < T is row t's ``g || s``
  (:mod:`pipeline.core.mdp`) split into ``observation`` = s (42),
  ``achieved_goal`` = q^c (36) and ``desired_goal`` = g (36). Entry T is the
  state the last row leads to, frame ``frame_ids[-1] + 1`` of its tracked
  source episode (``dataset.npz`` holds no row for it, see
  :mod:`pipeline.dataset.relabel`'s reward timing), with the same goal. Every row's
  state and goal is checked against the tracked folder first, so a dataset
  exported with the wrong tracked folder fails with a :class:`SchemaError`.
* ``actions`` (T, 6) and ``rewards`` (T,) float32 as stored: ``r_t =
  -RMSE(g, q^c_{t+1})``, i.e. ``env.compute_reward(achieved_goal[t + 1],
  desired_goal[t + 1], {})`` up to float32 rounding.
* ``terminations`` = the dataset's ``terminals`` (True on the last step
  only), ``truncations`` all False. Why: every episode of the project's MDP
  ends on the transition that reaches its goal, since the goal is the shape
  the last row leads to (an original's final shape, an intra cut's frame k,
  an inter/mixed chain's end); its reward is 0, the largest there is. That is
  a terminal state, and training treats it as one (:mod:`pipeline.train.d3rlpy_backend`:
  terminal rows do not bootstrap), so a Minari reader that masks
  bootstrapping with ``terminations`` trains on the project's MDP. The
  simulated env never terminates (no rollout hits RMSE 0 exactly) and
  truncates after ``max_steps``; recorded episodes are cut by their goal, not
  by a clock, so no step of them is a truncation.
* time: a step is one recorded frame at ``fps`` (10 Hz); a step of the
  recovered env is one policy query at ``policy_rate_hz`` (2 Hz), as in the
  project's evaluation (actions are pose targets, so the trained policy
  drives the env at that rate).
* episode metadata (``dataset.storage.get_episode_metadata``): ``strategy``,
  ``goal_source``, ``goal_frame`` and the per-step ``source_ids`` /
  ``frame_ids`` (the tracked episode and frame each step comes from).

Dataset metadata (``dataset.storage.metadata``), besides Minari's own keys:
``material``, ``ratio``, ``strategy`` (``original`` for the test set),
``split`` (``train`` or ``test``), ``fps`` (of the recorded transitions),
``policy_rate_hz`` (of one env step, which evaluation also uses), ``augment``
(the relabelling config), ``source`` / ``source_digest`` /
``source_digest_from`` (the exported dataset or tracked folder; the digest is
the ``dvc.lock`` md5 when the lock lists the path unchanged, else a content
md5, :func:`pipeline.core.digests.input_digest`), ``tracked`` /
``tracked_digest``, ``git_commit`` / ``git_dirty``, and the layouts and the
reward formula as text.

Environment: ``env_spec`` is :data:`pipeline.interop.registration.ENV_ID` with
``material``, so ``dataset.recover_environment()`` makes the project's
simulated env; ``recover_environment(eval_env=True)`` makes the same env with
the tracked folder's held-out test goals as its goal pool.

Round trip: :func:`read_goal_dataset` rebuilds a :class:`GoalDataset` whose
arrays equal the exported one's exactly (dtype and bits), so
:func:`pipeline.train.d3rlpy_backend.train_policy` trains on the Minari copy as on the
project's own file: same fingerprint, same mini-batches, same losses.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from importlib import metadata as package_metadata
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer
from minari.namespace import NAMESPACE_METADATA_FILENAME

from pipeline.core.config import ConfigError, check
from pipeline.core.digests import input_digest, tree_digest
from pipeline.core.files import atomic_write_json, staged_dir
from pipeline.core.mdp import ACTION_LAYOUT, GOAL_SLICE, OBSERVATION_LAYOUT, SHAPE_DIM, make_observations
from pipeline.core.provenance import git_commit
from pipeline.dataset.episodes import SchemaError, episode_path
from pipeline.dataset.relabel import (
    CONFIG_FILE,
    EPISODE_ARRAYS,
    ORIGINAL,
    ROW_ARRAYS,
    GoalDataset,
    TrackedSet,
    check_ratio,
    make_goal_dataset,
    original_plan,
    read_dataset,
    read_tracked,
    read_tracked_episode,
)
from pipeline.interop.registration import ENV_ID
from pipeline.train.runs import check_name

NAMESPACE = "dlo"
DATA_FORMAT = "hdf5"  # Minari's default; h5py already comes with d3rlpy
TRAIN_SPLIT = "train"
TEST_SPLIT = "test"
PACKAGE = "dlo-offline-gcrl"  # Minari's author field and the env's pip requirement
STATE_SLICE = slice(GOAL_SLICE.stop, None)  # s: what follows the goal in g || s (pipeline.core.mdp)
STATE_LAYOUT = "[shape (36) | p_l (2) | p_r (2) | o_l | o_r]"
REWARD = "r_t = -RMSE(desired_goal, achieved_goal[t+1]) over the 18 points (paper eq. 4)"
MINARI_ROOT_ENV = "MINARI_DATASETS_PATH"


@dataclass(frozen=True)
class ExportResult:
    """One written Minari dataset."""

    dataset_id: str
    path: Path  # <root>/<dataset_id>
    n_episodes: int
    n_steps: int


def ratio_label(ratio: float) -> str:
    """``8`` -> ``8x``, ``1.5`` -> ``1p5x`` (Minari names allow no dots)."""
    ratio = check_ratio(ratio)
    text = str(int(ratio)) if ratio.is_integer() else repr(ratio).replace(".", "p")
    return f"{text}x"


def augmented_id(material: str, ratio: float, strategy: str, version: int = 0) -> str:
    """``dlo/<material>-<ratio>x-<strategy>-v<version>``, e.g. ``dlo/soft-8x-intra-v0``."""
    check(version >= 0, "--version", f"must be >= 0, got {version}")
    return f"{NAMESPACE}/{check_name(material, 'material')}-{ratio_label(ratio)}-{strategy}-v{version}"


def held_out_id(material: str, version: int = 0) -> str:
    """``dlo/<material>-test-v<version>``, e.g. ``dlo/soft-test-v0``."""
    check(version >= 0, "--version", f"must be >= 0, got {version}")
    return f"{NAMESPACE}/{check_name(material, 'material')}-{TEST_SPLIT}-v{version}"


def read_held_out(tracked: TrackedSet) -> TrackedSet:
    """``tracked`` with its folder's ``split.test`` episodes in place of the training ones."""
    episodes = {}
    for i in tracked.test_ids:
        path = episode_path(tracked.folder, i)
        if not path.exists():
            raise SchemaError(f"{path}: listed in split.test but missing")
        episodes[i] = read_tracked_episode(path, expected_index=i)
    return replace(tracked, episodes=episodes)


def held_out_dataset(test: TrackedSet) -> GoalDataset:
    """The episodes of ``test`` as recorded, goal = own final shape, by id (one of < 2 frames has no transition)."""
    plans = [original_plan(ep) for _, ep in sorted(test.episodes.items()) if ep.n_frames >= 2]
    if not plans:
        raise SchemaError(f"{test.folder}: split.test has no episode with a transition")
    return make_goal_dataset(test, plans)


def held_out_goals(test: TrackedSet) -> np.ndarray | None:
    """The final shapes (N, 36) of ``test``'s episodes by id, the eval env's goal pool; None if there are none."""
    if not test.episodes:
        return None
    return np.stack([ep.shape[-1] for _, ep in sorted(test.episodes.items())])


def episode_bounds(dataset: GoalDataset) -> list[tuple[int, int]]:
    """``[lo, hi)`` row range of each episode; rows must be grouped by episode in order."""
    lengths = dataset.episodes["episode_length"]
    ends = np.cumsum(lengths)
    expected = np.repeat(np.arange(len(lengths)), lengths)
    if not np.array_equal(dataset.rows["episode_ids"], expected):
        raise SchemaError("episode_ids: rows are not grouped by episode 0, 1, ... in order")
    return [(int(end - n), int(end)) for end, n in zip(ends, lengths, strict=True)]


def _recorded_states(dataset: GoalDataset, tracked: TrackedSet, what: str) -> tuple[np.ndarray, np.ndarray]:
    """float32 states of every row's (source, frame) and of the frame after it, from the tracked folder."""
    ids = np.array(sorted(tracked.episodes), dtype=np.int64)
    table = np.concatenate([tracked.episodes[int(i)].state(slice(None)) for i in ids]).astype(np.float32)
    n_frames = np.array([tracked.episodes[int(i)].n_frames for i in ids])
    starts = np.cumsum(n_frames) - n_frames
    sources, frames = dataset.rows["source_ids"], dataset.rows["frame_ids"]
    pos = np.clip(np.searchsorted(ids, sources), 0, len(ids) - 1)
    # A row must have a successor frame in its own source episode.
    bad = (ids[pos] != sources) | (frames < 0) | (frames + 1 >= n_frames[pos])
    if bad.any():
        row = int(np.argmax(bad))
        raise SchemaError(
            f"{what}: row {row} is frame {frames[row]} of tracked episode {sources[row]}, which {tracked.folder} does not hold"
        )
    index = starts[pos] + frames
    return table[index], table[index + 1]


def _is_frame(tracked: TrackedSet, source: int, frame: int, shapes: np.ndarray) -> bool:
    """Every row of ``shapes`` (float32) is the shape at ``frame`` of tracked episode ``source``."""
    ep = tracked.episodes.get(source)
    return ep is not None and 0 <= frame < ep.n_frames and bool(np.all(shapes == ep.shape[frame].astype(np.float32)))


def episode_buffers(dataset: GoalDataset, tracked: TrackedSet, what: str) -> list[EpisodeBuffer]:
    """One Minari EpisodeBuffer per dataset episode (module docstring); ``what`` names the dataset in errors.

    ``tracked`` must hold every episode the rows and goals come from; a row
    whose state or goal differs from its tracked frame is a SchemaError.
    """
    rows = dataset.rows
    obs = rows["observations"]
    states, next_states = _recorded_states(dataset, tracked, what)
    mismatch = np.any(obs[:, STATE_SLICE] != states, axis=1)
    if mismatch.any():
        row = int(np.argmax(mismatch))
        raise SchemaError(
            f"{what}: row {row} (episode {rows['episode_ids'][row]}) differs from its frame in {tracked.folder}; "
            "export a dataset together with the tracked folder it was built from"
        )
    buffers = []
    for e, (lo, hi) in enumerate(episode_bounds(dataset)):
        goal_src, goal_frame = (int(dataset.episodes[k][e]) for k in ("episode_goal_source", "episode_goal_frame"))
        goal = obs[lo, GOAL_SLICE]
        if not _is_frame(tracked, goal_src, goal_frame, obs[lo:hi, GOAL_SLICE]):
            raise SchemaError(f"{what}: episode {e}'s goal is not frame {goal_frame} of tracked episode {goal_src}")
        state = np.concatenate([obs[lo:hi, STATE_SLICE], next_states[hi - 1 : hi]])
        buffers.append(
            EpisodeBuffer(
                id=e,
                observations={
                    "observation": state,
                    "achieved_goal": state[:, :SHAPE_DIM],
                    "desired_goal": np.repeat(goal[None], hi - lo + 1, axis=0),
                },
                actions=rows["actions"][lo:hi],
                rewards=rows["rewards"][lo:hi],
                terminations=rows["terminals"][lo:hi] > 0,
                truncations=np.zeros(hi - lo, dtype=bool),
                infos={},  # an empty group: Minari's EpisodeData expects a dict
            )
        )
    return buffers


def episode_metadata(dataset: GoalDataset) -> list[dict[str, Any]]:
    """Per-episode Minari metadata: the relabelling, and the tracked episode and frame of each step."""
    return [
        {
            "strategy": str(dataset.episodes["episode_strategy"][e]),
            "goal_source": int(dataset.episodes["episode_goal_source"][e]),
            "goal_frame": int(dataset.episodes["episode_goal_frame"][e]),
            "source_ids": dataset.rows["source_ids"][lo:hi],
            "frame_ids": dataset.rows["frame_ids"][lo:hi],
        }
        for e, (lo, hi) in enumerate(episode_bounds(dataset))
    ]


def provenance(source: Path, tracked: Path, pure: bool = False) -> dict[str, Any]:
    """Digests of the exported source and of its tracked folder, and the git commit of the code.

    ``pure`` (the ``export_minari`` DVC stage): content digests only and no
    git commit, so the export is a function of its inputs and a rerun of
    another commit writes the same bytes (docs/dataflow.md, "What a DVC
    output may contain"); the stage's MLflow run carries the commit.
    """
    if pure:
        return {
            "source": str(source),
            "source_digest": tree_digest(source, "md5"),
            "source_digest_from": "content",
            "tracked": str(tracked),
            "tracked_digest": tree_digest(tracked, "md5"),
            "tracked_digest_from": "content",
        }
    source_digest, source_from = input_digest(source)
    tracked_digest, tracked_from = input_digest(tracked)
    sha, dirty = git_commit()
    return {
        "source": str(source),
        "source_digest": source_digest,
        "source_digest_from": source_from,
        "tracked": str(tracked),
        "tracked_digest": tracked_digest,
        "tracked_digest_from": tracked_from,
        "git_commit": sha,
        "git_dirty": dirty,
    }


def layouts(fps: float) -> dict[str, Any]:
    """The transitions' rate, the layouts and the reward formula, as dataset metadata."""
    return {
        "fps": fps,
        "observation_layout": f"observation = s = {STATE_LAYOUT}; achieved_goal = shape (36); desired_goal = goal (36); "
        f"the project's rows are g || s = {OBSERVATION_LAYOUT}",
        "action_layout": ACTION_LAYOUT,
        "reward": REWARD,
    }


@contextmanager
def datasets_root(root: Path) -> Iterator[Path]:
    """``MINARI_DATASETS_PATH`` = ``root`` inside the block, restored after.

    Minari takes its datasets folder from that variable on every call and has
    no argument for it. The variable is process-wide: not for use from threads.
    """
    old = os.environ.get(MINARI_ROOT_ENV)
    os.environ[MINARI_ROOT_ENV] = str(Path(root).resolve())
    try:
        yield Path(root)
    finally:
        if old is None:
            os.environ.pop(MINARI_ROOT_ENV, None)
        else:
            os.environ[MINARI_ROOT_ENV] = old


def _requirements() -> list[str]:
    try:
        return [f"{PACKAGE}=={package_metadata.version(PACKAGE)}"]
    except package_metadata.PackageNotFoundError:
        return []


def write_minari(
    root: Path,
    dataset_id: str,
    buffers: Sequence[EpisodeBuffer],
    episode_meta: Sequence[Mapping[str, Any]],
    metadata: Mapping[str, Any],
    eval_goals: np.ndarray | None,
    algorithm_name: str,
    description: str,
) -> ExportResult:
    """Create Minari dataset ``dataset_id`` under ``root``, replacing an earlier one whole.

    ``metadata`` must hold ``material`` (the env's); ``eval_goals`` (N, 36),
    when given, are the goal pool of the evaluation env.
    """
    root = Path(root)
    target = root / dataset_id
    env = gym.make(ENV_ID, material=metadata["material"])
    assert env.spec is not None
    eval_spec = env.spec if eval_goals is None else replace(env.spec, kwargs={**env.spec.kwargs, "goals": eval_goals.tolist()})
    try:
        with staged_dir(target) as tmp, warnings.catch_warnings():
            # Provenance is the git commit in the metadata; there is no
            # permalink or contact address to give Minari.
            warnings.filterwarnings("ignore", message=r"`(code_permalink|author_email)` is set to None")
            # Minari refuses to write over an id: build in a scratch root
            # inside the staging folder and keep its data/ folder.
            with datasets_root(tmp / "_root"):
                dataset = minari.create_dataset_from_buffers(
                    dataset_id=dataset_id,
                    buffer=list(buffers),
                    env=env,
                    eval_env=eval_spec,
                    algorithm_name=algorithm_name,
                    author=PACKAGE,
                    description=description,
                    data_format=DATA_FORMAT,
                    requirements=_requirements(),
                )
                dataset.storage.update_episode_metadata([dict(m) for m in episode_meta], range(len(episode_meta)))
                dataset.storage.update_metadata({**metadata, "policy_rate_hz": env.unwrapped.policy_rate_hz})  # type: ignore[attr-defined]
                n_episodes, n_steps = int(dataset.total_episodes), int(dataset.total_steps)
            os.replace(tmp / "_root" / dataset_id / "data", tmp / "data")
            shutil.rmtree(tmp / "_root")
        namespace_file = root / NAMESPACE / NAMESPACE_METADATA_FILENAME
        if not namespace_file.exists():
            atomic_write_json(namespace_file, {"description": "dlo-offline-gcrl: offline goal-conditioned RL of rope shapes"})
    finally:
        env.close()
    return ExportResult(dataset_id=dataset_id, path=target, n_episodes=n_episodes, n_steps=n_steps)


def check_dataset_material(folder: Path, material: str) -> None:
    """A ConfigError unless the augmented dataset in ``folder`` is of ``material`` (a CLI's ``--material``)."""
    found, _, _ = _read_config(folder)
    if found != material:
        raise ConfigError(f"--dataset {folder}: its material is {found!r}, not --material {material!r}")


def _read_config(folder: Path) -> tuple[str, float, dict[str, Any]]:
    """``(material, ratio, augment section)`` of an augmented dataset's config.json."""
    path = Path(folder) / CONFIG_FILE
    try:
        config = json.loads(path.read_text())
        return str(config["material"]), config["ratio"], dict(config["augment"])
    except FileNotFoundError as exc:
        raise SchemaError(f"{path}: missing (not an augmented dataset folder)") from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise SchemaError(f"{path}: no usable material/ratio/augment ({exc})") from exc


@dataclass(frozen=True)
class DatasetCard:
    """What an exported dataset is: its metadata keys and Minari's descriptive fields."""

    material: str
    ratio: float
    strategy: str  # augment.strategy, or "original" for recorded episodes only
    split: str  # TRAIN_SPLIT or TEST_SPLIT
    augment: Mapping[str, Any] | None  # the relabelling config
    algorithm_name: str
    description: str

    def metadata(self) -> dict[str, Any]:
        ratio = int(self.ratio) if float(self.ratio).is_integer() else self.ratio
        augment = None if self.augment is None else dict(self.augment)
        return {"material": self.material, "ratio": ratio, "strategy": self.strategy, "split": self.split, "augment": augment}


def export_goal_dataset(
    root: Path,
    dataset_id: str,
    dataset: GoalDataset,
    tracked: TrackedSet,
    card: DatasetCard,
    source: Path,
    eval_goals: np.ndarray | None,
    pure: bool = False,
) -> ExportResult:
    """Write ``dataset``, whose rows come from ``tracked``'s episodes, as Minari dataset ``dataset_id``.

    ``source`` is the file or folder the dataset was read from (its digest
    goes into the metadata); ``pure``: see :func:`provenance`.
    """
    metadata = {**card.metadata(), **layouts(tracked.fps), **provenance(Path(source), tracked.folder, pure)}
    buffers = episode_buffers(dataset, tracked, str(source))
    return write_minari(
        root, dataset_id, buffers, episode_metadata(dataset), metadata, eval_goals, card.algorithm_name, card.description
    )


def export_augmented(
    dataset_folder: Path, tracked_folder: Path, root: Path, version: int = 0, pure: bool = False
) -> ExportResult:
    """Write ``dataset_folder`` (``processed/datasets/<material>-<ratio>``) as :func:`augmented_id`.

    ``tracked_folder`` is the one the dataset was built from: it gives each
    episode's final observation and the held-out goals of the eval env.
    """
    material, ratio, augment = _read_config(dataset_folder)
    strategy = str(augment.get("strategy", ""))
    dataset_id = augmented_id(material, ratio, strategy, version)
    dataset = read_dataset(dataset_folder)
    tracked = read_tracked(tracked_folder)
    card = DatasetCard(
        material=material,
        ratio=ratio,
        strategy=strategy,
        split=TRAIN_SPLIT,
        augment=augment,
        algorithm_name=f"goal relabelling: {strategy} (paper §III-C)",
        description=f"{material} DLO, training split: recorded episodes and goal-relabelled ones ({strategy}, ratio {ratio})",
    )
    return export_goal_dataset(
        root, dataset_id, dataset, tracked, card, Path(dataset_folder), held_out_goals(read_held_out(tracked)), pure
    )


def export_held_out(tracked_folder: Path, material: str, root: Path, version: int = 0, pure: bool = False) -> ExportResult:
    """Write the ``split.test`` episodes of ``tracked_folder`` as :func:`held_out_id`."""
    dataset_id = held_out_id(material, version)
    tracked = read_tracked(tracked_folder)
    if not tracked.test_ids:
        raise SchemaError(f"{Path(tracked_folder) / 'meta' / 'info.json'}: split.test is empty; there are no test episodes")
    test = read_held_out(tracked)
    card = DatasetCard(
        material=material,
        ratio=1,
        strategy=ORIGINAL,
        split=TEST_SPLIT,
        augment=None,
        algorithm_name="recorded episodes, goal = own final shape",
        description=f"{material} DLO, held-out test episodes as recorded, each with its final shape as the goal (paper §IV-A)",
    )
    return export_goal_dataset(
        root, dataset_id, held_out_dataset(test), test, card, Path(tracked_folder), held_out_goals(test), pure
    )


def open_dataset(root: Path, dataset_id: str) -> Any:
    """``minari.load_dataset(dataset_id)`` (a ``MinariDataset``) with ``root`` as the datasets folder."""
    with datasets_root(root):
        return minari.load_dataset(dataset_id)


def read_goal_dataset(dataset: Any) -> GoalDataset:
    """The :class:`GoalDataset` a Minari dataset written here holds: arrays equal to the exported ones."""
    indices = [int(i) for i in dataset.episode_indices]
    if not indices:
        raise SchemaError(f"{dataset.id}: Minari dataset has no episodes")
    metas = list(dataset.storage.get_episode_metadata(indices))
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ROW_ARRAYS}
    episodes: dict[str, list[Any]] = {k: [] for k in EPISODE_ARRAYS}
    for e, (episode, meta) in enumerate(zip(dataset.iterate_episodes(indices), metas, strict=True)):
        n = len(episode)
        obs = episode.observations
        parts = {
            "observations": make_observations(obs["desired_goal"][:n], obs["observation"][:n]),
            "actions": episode.actions,
            "rewards": episode.rewards,
            "terminals": episode.terminations,
            "episode_ids": np.full(n, e),
            "source_ids": meta["source_ids"],
            "frame_ids": meta["frame_ids"],
        }
        for k, v in parts.items():
            rows[k].append(np.asarray(v))
        for k, v in (("episode_strategy", meta["strategy"]), ("episode_goal_source", meta["goal_source"])):
            episodes[k].append(v)
        episodes["episode_goal_frame"].append(meta["goal_frame"])
        episodes["episode_length"].append(n)
    return GoalDataset(
        rows={k: np.concatenate(v).astype(ROW_ARRAYS[k][0]) for k, v in rows.items()},
        episodes={
            k: np.array(v, dtype=None if EPISODE_ARRAYS[k][0] == "str" else EPISODE_ARRAYS[k][0]) for k, v in episodes.items()
        },
    )
