"""Rerun recordings of evaluations and dataset episodes (the paper's Fig. 1 view).

Contract
--------
* :func:`write_evaluation_rrd` (evaluation logs + scores -> ``.rrd``): per
  sequence ``<name>/`` (``paper``, ``random_000``, ...) on the ``time``
  timeline (seconds since the sequence start): ``goal`` (red line strip,
  changes at each goal event), ``current`` (green: the scored shape, tracked
  in robot mode), ``ground_truth`` (blue, robot mode in sim only),
  ``grippers`` (arrows at the measured poses, along each gripper's yawed x
  axis), ``camera`` (JPEG frames, when logged), ``rmse`` (RMSE of the
  current shape to the active goal at every sample) and ``rmse_window_end``
  (the scored values). ``summary`` holds a static text of the paper-sequence
  metrics.
* :func:`write_episode_rrd` / :func:`log_episode`: one Parquet episode
  (ingested or tracked folder): ``shape`` (green), ``gt_shape`` (blue),
  ``goal`` (red), ``grippers`` and ``commanded``, and ``camera`` from the
  episode's ``color_jpeg`` column or, for a tracked folder, from the sibling
  ``episodes/`` folder of the same material.
* :func:`start_viewer`: a local viewer on ``bind:port`` (127.0.0.1 unless
  asked), as a :class:`Viewer` that owns its whole process group and whose
  ``stop()`` leaves nothing of it running or listening.

Shapes are drawn in a top-down *table view*: ``(u, v) = (-y, -x)`` so that
the picture has the orientation of the top-down camera image (image right
is world -y, image down is world -x). Recordings are built with an explicit
:class:`rerun.RecordingStream` saved to a file (no viewer, no network),
using columnar ``send_columns`` so a 40 s sequence costs milliseconds.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.errors import DataError
from pipeline.core.files import atomic_write
from pipeline.core.shape import N_POINTS, rmse
from pipeline.dataset.episodes import episode_path
from pipeline.evaluation.protocol import sequence_name
from pipeline.evaluation.scoring import SequenceLog, SequenceScore

if TYPE_CHECKING:
    import rerun as rr

GOAL_RGB = (230, 40, 40)
CURRENT_RGB = (40, 200, 60)
GT_RGB = (60, 120, 255)
LEFT_RGB = (255, 170, 0)
RIGHT_RGB = (170, 0, 255)
COMMAND_RGB = (128, 128, 128)
TIMELINE = "time"
ARROW_M = 0.04
STRIP_RADIUS_M = 0.003


def table_view(xy: np.ndarray) -> np.ndarray:
    """(..., 2) table-frame x, y -> top-down view u, v (camera-image orientation)."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([-xy[..., 1], -xy[..., 0]], axis=-1)


def make_recording(application_id: str, path: Path | None) -> rr.RecordingStream:
    """A recording saved to ``path`` (a temporary name until :func:`finish_recording`),
    or, without a path, one to connect to a viewer (:func:`start_viewer`)."""
    import rerun as rr

    rec = rr.RecordingStream(application_id)
    if path is not None:
        rec.save(str(path))
    return rec


def send_layout(rec: rr.RecordingStream, prefixes: Sequence[str]) -> None:
    """The blueprint sent with every recording: per prefix, one view of the goal
    (red), the reached shape (green), the ground truth (blue, when tracked) and
    the grippers in a top view (metres), beside the camera image and the RMSE
    over time; one tab per prefix. :func:`rrd_views` reads it back."""
    import rerun.blueprint as rrb

    views = [
        rrb.Horizontal(
            rrb.Spatial2DView(
                name=f"{p}: goal (red), reached (green), grippers", origin=p, contents=[f"+ {p}/**", f"- {p}/camera"]
            ),
            rrb.Vertical(
                rrb.Spatial2DView(name=f"{p} camera", origin=f"{p}/camera"),
                rrb.TimeSeriesView(name=f"{p} RMSE", origin=p, contents=[f"+ {p}/rmse", f"+ {p}/rmse_window_end"]),
            ),
            column_shares=[3, 2],
            name=p,
        )
        for p in prefixes
    ]
    rec.send_blueprint(rrb.Blueprint(rrb.Tabs(*views) if len(views) > 1 else views[0], collapse_panels=True))


def finish_recording(rec: rr.RecordingStream) -> None:
    rec.flush()
    rec.disconnect()  # writes the file's footer


def _time(times_s: np.ndarray) -> Any:
    import rerun as rr

    return rr.TimeColumn(TIMELINE, duration=np.asarray(times_s, dtype=np.float64))


def log_shape_series(
    rec: rr.RecordingStream, entity: str, times_s: np.ndarray, shapes: np.ndarray, rgb: tuple[int, int, int]
) -> None:
    """(T, N, 2) shapes as one line strip per time, in the table view."""
    import rerun as rr

    if len(times_s) == 0:
        return
    rec.log(entity, rr.LineStrips2D.from_fields(colors=[rgb], radii=[STRIP_RADIUS_M]), static=True)
    strips = list(table_view(np.asarray(shapes).reshape(len(times_s), -1, 2)))
    rec.send_columns(entity, indexes=[_time(times_s)], columns=rr.LineStrips2D.columns(strips=strips))


def log_gripper_series(
    rec: rr.RecordingStream,
    entity: str,
    times_s: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    rgb: Sequence[tuple[int, int, int]] = (LEFT_RGB, RIGHT_RGB),
) -> None:
    """Measured (x, y, yaw) of both grippers as arrows along their yawed x axis."""
    import rerun as rr

    n = len(times_s)
    if n == 0:
        return
    poses = np.stack([np.asarray(left)[:n], np.asarray(right)[:n]], axis=1)  # (T, 2, 3)
    origins = table_view(poses[..., :2])
    tips = table_view(poses[..., :2] + ARROW_M * np.stack([np.cos(poses[..., 2]), np.sin(poses[..., 2])], axis=-1))
    rec.log(entity, rr.Arrows2D.from_fields(colors=list(rgb), radii=[0.002]), static=True)
    rec.send_columns(
        entity,
        indexes=[_time(times_s)],
        columns=rr.Arrows2D.columns(origins=origins.reshape(-1, 2), vectors=(tips - origins).reshape(-1, 2)).partition(
            np.full(n, 2)
        ),
    )


def log_scalar_series(rec: rr.RecordingStream, entity: str, times_s: np.ndarray, values: np.ndarray) -> None:
    import rerun as rr

    if len(times_s) == 0:
        return
    rec.send_columns(entity, indexes=[_time(times_s)], columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))


def log_image_series(rec: rr.RecordingStream, entity: str, times_s: np.ndarray, jpegs: Sequence[bytes]) -> None:
    import rerun as rr

    if len(times_s) == 0:
        return
    rec.log(entity, rr.EncodedImage.from_fields(media_type="image/jpeg"), static=True)
    rec.send_columns(entity, indexes=[_time(times_s)], columns=rr.EncodedImage.columns(blob=list(jpegs)))


def _active_goal_rmse(log: SequenceLog, times_ns: np.ndarray, shapes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMSE of each sample to the goal active at its time (samples before the first goal dropped)."""
    starts = np.array([g.start_ns for g in log.goals], np.int64)
    active = np.searchsorted(starts, times_ns, side="right") - 1
    keep = active >= 0
    goals = np.stack([g.shape for g in log.goals])
    return times_ns[keep], rmse(goals[active[keep]], shapes[keep])


def log_sequence(rec: rr.RecordingStream, log: SequenceLog, score: SequenceScore | None) -> None:
    """One evaluation sequence under ``<log.name>/``."""
    prefix = log.name
    t0 = log.start_ns

    def sec(t_ns: np.ndarray) -> np.ndarray:
        return (np.asarray(t_ns, np.int64) - t0) * 1e-9

    goal_t = np.array([g.start_ns for g in log.goals], np.int64)
    log_shape_series(rec, f"{prefix}/goal", sec(goal_t), np.stack([g.shape for g in log.goals]), GOAL_RGB)
    source = score.source if score is not None else log.default_source
    series = log.shapes(source)
    if series is not None:
        times, shapes = series
        log_shape_series(rec, f"{prefix}/current", sec(times), shapes, CURRENT_RGB)
        rt, rv = _active_goal_rmse(log, times, shapes)
        log_scalar_series(rec, f"{prefix}/rmse", sec(rt), rv)
    if source == "tracked" and log.gt_shapes is not None and log.gt_times_ns is not None:
        log_shape_series(rec, f"{prefix}/ground_truth", sec(log.gt_times_ns), log.gt_shapes, GT_RGB)
    log_gripper_series(rec, f"{prefix}/grippers", sec(log.pose_times_ns), log.left, log.right)
    log_image_series(rec, f"{prefix}/camera", sec(log.camera_times_ns), log.camera_jpegs)
    if score is not None:
        ends = np.array([g.end_ns for g in log.goals], np.int64)
        log_scalar_series(rec, f"{prefix}/rmse_window_end", sec(ends), score.rmse)


def _summary_text(scores: Sequence[SequenceScore]) -> str:
    lines = ["| sequence | goal | episode | curvature | reached | RMSE (m) |", "|---|---|---|---|---|---|"]
    for s in scores:
        name = sequence_name(s.kind, s.index)
        for g in s.goals:
            lines.append(f"| {name} | {g.index} | {g.episode} | {g.curvature} | {g.reached_curvature} | {g.rmse_m:.4f} |")
    return "\n".join(lines)


def write_evaluation_rrd(logs: Sequence[SequenceLog], scores: Sequence[SequenceScore], path: Path) -> Path:
    """All sequences of one evaluation into one ``.rrd`` (temporary name, then rename)."""
    import rerun as rr

    path = Path(path)

    def write(tmp: Path) -> None:
        policy = logs[0].policy if logs else None
        rec = make_recording(f"dlo_eval_{policy or 'policy'}", tmp)
        by_path = {s.path: s for s in scores}
        for log in logs:
            log_sequence(rec, log, by_path.get(log.path))
        send_layout(rec, [log.name for log in logs])
        rec.log("summary", rr.TextDocument(_summary_text(scores), media_type=rr.MediaType.MARKDOWN), static=True)
        finish_recording(rec)

    atomic_write(path, write)
    return path


# --------------------------------------------------------------------------- dataset episodes


def _rows(table: pa.Table, name: str, width: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A fixed-size-list column as (valid mask, (rows, width) array with NaN for nulls)."""
    if name not in table.column_names:
        return None
    col = table.column(name)
    values = col.to_pylist()
    mask = np.array([v is not None for v in values], bool)
    if not mask.any():
        return None
    arr = np.full((len(values), width), np.nan)
    arr[mask] = np.asarray([v for v in values if v is not None], dtype=np.float64).reshape(-1, width)
    return mask, arr


def _camera_frames(folder: Path, episode: int, table: pa.Table) -> tuple[np.ndarray, list[bytes]] | None:
    """(frame times, JPEG bytes) from the episode itself or the ingested sibling folder."""
    source = table
    if "color_jpeg" not in table.column_names:
        sibling = episode_path(Path(folder).parent / "episodes", episode)
        if not sibling.exists():
            return None
        source = pq.read_table(sibling, columns=["timestamp", "color_jpeg"])
    jpegs = source.column("color_jpeg").to_pylist()
    times = np.asarray(source.column("timestamp").to_numpy(), np.float64)
    keep = [i for i, j in enumerate(jpegs) if j]
    if not keep:
        return None
    return times[keep], [jpegs[i] for i in keep]


def log_episode(rec: rr.RecordingStream, folder: Path, episode: int, prefix: str = "episode") -> dict[str, int]:
    """Log one Parquet episode under ``prefix/``; returns the rows logged per entity."""
    path = episode_path(folder, episode)
    if not path.exists():
        raise DataError(f"{path}: no episode {episode} in {folder}")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataError(f"{path}: not a readable Parquet episode ({exc})") from exc
    if "timestamp" not in table.column_names or table.num_rows == 0:
        raise DataError(f"{path}: episode has no timestamp column or no frames")
    t = np.asarray(table.column("timestamp").to_numpy(), np.float64)
    counts: dict[str, int] = {}
    for name, rgb in (("shape", CURRENT_RGB), ("gt_shape", GT_RGB), ("goal", GOAL_RGB)):
        got = _rows(table, name, 2 * N_POINTS)
        if got is not None:
            mask, arr = got
            log_shape_series(rec, f"{prefix}/{name}", t[mask], arr[mask], rgb)
            counts[name] = int(mask.sum())
    pose_sets: tuple[tuple[str, str, tuple[tuple[int, int, int], ...]], ...] = (
        ("pose", "grippers", (LEFT_RGB, RIGHT_RGB)),
        ("cmd", "commanded", (COMMAND_RGB, COMMAND_RGB)),
    )
    for name, entity, colours in pose_sets:
        left, right = _rows(table, f"{name}_left", 3), _rows(table, f"{name}_right", 3)
        if left is not None and right is not None:
            mask = left[0] & right[0]
            log_gripper_series(rec, f"{prefix}/{entity}", t[mask], left[1][mask], right[1][mask], colours)
            counts[entity] = int(mask.sum())
    frames = _camera_frames(Path(folder), episode, table)
    if frames is not None:
        log_image_series(rec, f"{prefix}/camera", frames[0], frames[1])
        counts["camera"] = len(frames[1])
    return counts


VIEWER_PORT = 9876
LOCALHOST = "127.0.0.1"


def rerun_executable() -> str:
    """The ``rerun`` CLI of this interpreter's environment (the venv's), else the one on PATH."""
    here = Path(sys.executable).parent / "rerun"
    found = str(here) if here.exists() else shutil.which("rerun")
    if found is None:
        raise DataError("rerun: the Rerun viewer executable was not found (pip install rerun-sdk)")
    return found


class Viewer:
    """A Rerun viewer started by :func:`start_viewer`: the process group it leads.

    The ``rerun`` command is a Python launcher (``rerun_cli``) that runs the
    real viewer as its child and does not pass signals on, so signalling the
    launcher alone leaves the viewer listening. The launcher leads a session
    of its own, and :meth:`stop` ends the whole group: SIGTERM, then SIGKILL
    after ``grace_s``. Nothing stops it implicitly (no finalizer, no atexit):
    ``view_episode`` leaves its viewer open for the user after it exits.
    """

    def __init__(self, proc: subprocess.Popen[bytes], bind: str, port: int):
        self.proc = proc
        self.bind = bind
        self.port = port

    @property
    def pgid(self) -> int:
        return self.proc.pid  # start_new_session: the launcher's pid is the group's id

    def group_alive(self) -> bool:
        self.proc.poll()  # reap the launcher: a zombie leader still counts as a member
        try:
            os.killpg(self.pgid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def stop(self, grace_s: float = 5.0) -> None:
        """End every process of the viewer's group (SIGTERM, SIGKILL after ``grace_s``); returns when none is left."""
        # A local copy of pipeline.cluster.watchdog.kill_group: evaluation stages import this module, and no
        # stage imports pipeline.cluster; this one also reaps its launcher while it waits.
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.pgid, sig)
            except ProcessLookupError:
                break
            deadline = time.monotonic() + grace_s
            while self.group_alive() and time.monotonic() < deadline:
                time.sleep(0.05)
            if not self.group_alive():
                break
        self.proc.wait(timeout=grace_s)
        if self.proc.stderr is not None:
            self.proc.stderr.close()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_viewer(bind: str = LOCALHOST, port: int = VIEWER_PORT, headless: bool = False, timeout_s: float = 30.0) -> Viewer:
    """Start a Rerun viewer (or, ``headless``, only its gRPC server) listening on ``bind:port``.

    ``RecordingStream.spawn`` starts a viewer that listens on every interface
    (rerun's ``--bind`` defaults to 0.0.0.0); this one binds to ``bind``,
    localhost unless the caller asks otherwise, as scripts/mlflow_ui.sh does.
    Returns once the port accepts connections; :meth:`Viewer.stop` ends it.
    """
    cmd = [rerun_executable(), "--bind", bind, "--port", str(port), *(["--serve-grpc"] if headless else [])]
    viewer = Viewer(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True), bind, port)
    proc = viewer.proc
    host = LOCALHOST if bind in ("0.0.0.0", "::") else bind
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace").strip().splitlines() if proc.stderr else []
            viewer.stop()  # the launcher is gone; a viewer it left is not
            raise DataError(f"rerun viewer on {bind}:{port} exited with {proc.returncode}: {err[-1] if err else 'no output'}")
        with socket.socket() as probe:
            probe.settimeout(0.5)
            if probe.connect_ex((host, port)) == 0:
                return viewer
        time.sleep(0.2)
    viewer.stop()
    raise DataError(f"rerun viewer on {bind}:{port} did not start within {timeout_s:.0f} s")


def viewer_url(bind: str = LOCALHOST, port: int = VIEWER_PORT) -> str:
    host = LOCALHOST if bind in ("0.0.0.0", "::") else bind
    return f"rerun+http://{host}:{port}/proxy"


def write_episode_rrd(
    folder: Path, episode: int, path: Path | None, bind: str = LOCALHOST, port: int = VIEWER_PORT
) -> dict[str, int]:
    """Write one episode to ``path`` (``.rrd``), or show it in a viewer on ``bind:port`` when ``path`` is None."""
    folder = Path(folder)
    app = f"dlo_episode_{folder.parent.name}_{episode}"
    counts: dict[str, int] = {}
    if path is None:
        rec = make_recording(app, None)
        start_viewer(bind, port)
        rec.connect_grpc(viewer_url(bind, port))
        counts.update(log_episode(rec, folder, episode))
        send_layout(rec, ["episode"])
        rec.flush()
        return counts

    def write(tmp: Path) -> None:
        rec = make_recording(app, tmp)
        counts.update(log_episode(rec, folder, episode))
        send_layout(rec, ["episode"])
        finish_recording(rec)

    atomic_write(Path(path), write)
    return counts


def rrd_entities(path: Path) -> dict[str, int]:
    """Entity path -> number of timed rows in a saved ``.rrd`` (static-only entities: 0)."""
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).stream().collect()
    rows: dict[str, int] = {}
    for chunk in store.stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + (0 if chunk.is_static else chunk.num_rows)
    return rows


def rrd_views(path: Path) -> list[dict[str, Any]]:
    """The views of a saved ``.rrd``'s blueprint: ``class`` (``2D``, ``TimeSeries``), ``name``, ``origin``, ``contents``."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    fields: dict[str, dict[str, Any]] = {}
    for blueprint in reader.blueprints():
        for chunk in reader.stream(store=blueprint).collect().stream():
            parts = chunk.entity_path.strip("/").split("/")
            if parts[0] != "view" or len(parts) < 2:
                continue
            batch = chunk.to_record_batch()
            view = fields.setdefault(parts[1], {})
            for column, key in (
                ("ViewBlueprint:class_identifier", "class"),
                ("ViewBlueprint:display_name", "name"),
                ("ViewBlueprint:space_origin", "origin"),
                ("ViewContents:query", "contents"),
            ):
                if column in batch.schema.names:
                    value = batch.column(column).to_pylist()[-1]
                    view[key] = value if key == "contents" else value[0]
    return sorted(fields.values(), key=lambda v: (v.get("origin", ""), v.get("name", "")))
