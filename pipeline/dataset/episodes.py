"""Parquet episode schemas, defined once and checked at every stage boundary.

Layout of a processed material folder (LeRobot-style)::

    processed/<material>/
        episodes/episode_000000.parquet   # ingest: 10 Hz frames + camera bytes
        meta/info.json                    # ingest: fps, features, split, digests, sessions
        quality.json                      # ingest: files read, kept, skipped
        tracked/episode_000000.parquet    # track: 10 Hz frames + 18x2 shape
        tracked/meta/info.json            # track: as above + tracking params

One row per 10 Hz frame. Poses are ``(x, y, yaw)`` in metres/radians in the
table frame; shapes are 18 (x, y) points flattened to 36 values
``[x0, y0, x1, y1, ...]`` in metres.

Sessions: ``info["episodes"][i]["session"]`` is the continuous chain episode
i belongs to (:mod:`pipeline.rawlog.contract`: a session starts straight, its episodes
follow each other without a reset), and ``info["sessions"]`` lists each run
of consecutive episodes of one session as ``{"session": s, "episodes":
[first, last]}``. An info.json without them is one session, 0
(:func:`episode_sessions`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.files import atomic_write
from pipeline.core.mdp import SHAPE_DIM

POSE = pa.list_(pa.float64(), 3)
SHAPE = pa.list_(pa.float64(), SHAPE_DIM)

# Quality codes of a tracked frame.
TRACK_OK = 0
TRACK_FILLED = 1  # gap-filled or rejected-and-interpolated
TRACK_REINIT = 2  # the tracker was re-initialised on this frame
TRACK_LOST = 3  # no usable measurement; shape held from the last good frame

_COMMON = [
    pa.field("episode_index", pa.int64(), nullable=False),
    pa.field("frame_index", pa.int64(), nullable=False),
    pa.field("timestamp", pa.float64(), nullable=False),  # s since episode start
    pa.field("pose_left", POSE, nullable=False),  # measured
    pa.field("pose_right", POSE, nullable=False),
    pa.field("cmd_left", POSE, nullable=False),  # commanded (desired) pose
    pa.field("cmd_right", POSE, nullable=False),
]

RAW_EPISODE_SCHEMA = pa.schema(
    _COMMON
    + [
        pa.field("log_time_ns", pa.int64(), nullable=False),
        pa.field("state_interpolated", pa.bool_(), nullable=False),
        pa.field("color_jpeg", pa.binary(), nullable=True),
        pa.field("depth_mm", pa.binary(), nullable=True),  # raw <u2 H x W, millimetres
        pa.field("camera_age_s", pa.float64(), nullable=True),
        pa.field("gt_shape", SHAPE, nullable=True),  # sim only
    ]
)

TRACKED_EPISODE_SCHEMA = pa.schema(
    _COMMON
    + [
        pa.field("shape", SHAPE, nullable=False),
        pa.field("goal", SHAPE, nullable=False),  # the episode's final shape
        pa.field("track_quality", pa.int8(), nullable=False),
        pa.field("gt_shape", SHAPE, nullable=True),
    ]
)


class SchemaError(ValueError):
    """A Parquet file does not match the contract."""


def check_schema(table: pa.Table, schema: pa.Schema, source: str) -> pa.Table:
    """Check column names/types; returns the table cast to ``schema`` order."""
    missing = [f.name for f in schema if f.name not in table.column_names]
    if missing:
        raise SchemaError(f"{source}: missing column(s) {', '.join(missing)}")
    for f in schema:
        col = table.schema.field(f.name)
        if not col.type.equals(f.type):
            raise SchemaError(f"{source}: column {f.name!r} has type {col.type}, expected {f.type}")
        if not f.nullable and table.column(f.name).null_count:
            raise SchemaError(f"{source}: column {f.name!r} has nulls")
    return table.select(schema.names)


def write_table(path: Path, table: pa.Table, schema: pa.Schema) -> None:
    """Schema-checked, atomic Parquet write (temporary name, then rename)."""
    table = check_schema(table, schema, str(path))
    atomic_write(
        Path(path),
        lambda tmp: pq.write_table(table.cast(schema), tmp, compression="zstd", compression_level=1, use_dictionary=False),
    )


def read_table(path: Path, schema: pa.Schema) -> pa.Table:
    path = Path(path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise SchemaError(f"{path}: not a readable Parquet file ({exc})") from exc
    return check_schema(table, schema, str(path))


def episode_path(folder: Path, episode_index: int) -> Path:
    return Path(folder) / f"episode_{episode_index:06d}.parquet"


def list_episodes(folder: Path) -> list[Path]:
    return sorted(Path(folder).glob("episode_*.parquet"))


def column_array(table: pa.Table, name: str) -> np.ndarray:
    """A fixed-size-list column as a 2-D float array (rows, width)."""
    col = table.column(name).combine_chunks()
    width = col.type.list_size
    return np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1, width)


def fixed_list(values: np.ndarray, width: int) -> pa.FixedSizeListArray:
    values = np.asarray(values, dtype=np.float64).reshape(-1, width)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), width)


def read_info(folder: Path) -> dict[str, Any]:
    path = Path(folder) / "meta" / "info.json"
    if not path.exists():
        raise SchemaError(f"{path}: missing dataset metadata")
    return json.loads(path.read_text())


def session_runs(pairs: list[tuple[int, int]]) -> list[dict[str, Any]]:
    """``[(episode_index, session)]`` in index order -> one ``{"session", "episodes": [first, last]}`` per run."""
    runs: list[dict[str, Any]] = []
    for index, session in pairs:
        if runs and runs[-1]["session"] == session:
            runs[-1]["episodes"][1] = index
        else:
            runs.append({"session": session, "episodes": [index, index]})
    return runs


def episode_sessions(info: dict[str, Any]) -> dict[int, int]:
    """episode_index -> session, from an info.json's ``episodes`` (an episode without one is session 0)."""
    return {int(e["episode_index"]): int(e.get("session", 0)) for e in info.get("episodes", [])}
