"""A failed write of an output is never an input error (issue 28, item 1).

A full disk used to make ingest lose data with exit 0: the ENOSPC of an
episode it was writing was caught as if the input file being read were bad
("skipped 2 of 12 files: 2 unreadable"), and the run kept going. Now ENOSPC,
EDQUOT, EROFS and EIO on an output stop the stage with one line naming the
output path (exit 2), and the previous output stays byte-identical; EIO
*reading* an input is still that input's problem (a counted skip).

Faults are injected into the real writers (pyarrow's Parquet writer, the
bytes of a JSON file, the swap's rename, the checkpoint and export writes),
and a real full tmpfs is used where this machine allows a mount.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
import yaml

from pipeline.core.digests import file_digest
from pipeline.core.files import WriteError, atomic_write, atomic_write_bytes, staged_dir
from pipeline.edges.cli import run_stage
from pipeline.ingest.output import STAGING_PREFIX
from pipeline.rawlog.contract import LogReader
from stages import ingest as ingest_stage
from stages import track as track_stage
from stages import train as train_stage
from tests.logfixtures import write_log

CODES = [errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO]


def digests(folder: Path) -> dict[str, str]:
    """Every file under ``folder``, hidden ones included -> its sha256."""
    return {p.relative_to(folder).as_posix(): file_digest(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error_line(err: str) -> str:
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err
    return errors[0]


def fail_on(monkeypatch: pytest.MonkeyPatch, owner: object, name: str, when: Callable[..., bool], code: int) -> list[int]:
    """Make ``owner.name`` raise ``OSError(code)`` (no file name, as a failed ``write()`` does) on the
    calls ``when(*args)`` picks; returns the list of the calls it failed (one entry each)."""
    real = getattr(owner, name)
    failed: list[int] = []

    def faulty(*args: object, **kwargs: object) -> object:
        if when(*args):
            failed.append(code)
            raise OSError(code, os.strerror(code))
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, faulty)
    return failed


def nth(n: int) -> Callable[..., bool]:
    """A ``when`` for :func:`fail_on` that picks the ``n``-th call and every one after it."""
    calls = [0]

    def pick(*args: object) -> bool:
        calls[0] += 1
        return calls[0] >= n

    return pick


# ---- ingest --------------------------------------------------------------------------------------


def ingest_params(folder: Path) -> Path:
    path = folder / "params.yaml"
    ingest = {"n_test_episodes": 1, "n_val_episodes": 0, "min_episode_frames": 5, "min_train_episodes": 1}
    path.write_text(yaml.safe_dump({"materials": ["soft", "elastic"], "logs": {}, "ingest": ingest}))
    return path


def ingest_argv(params: Path, src: Path, out: Path) -> list[str]:
    return ["--params", str(params), "--material", "soft", "--source", str(src), "--out", str(out)]


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An old recording (3 episodes) and a new one (6 episodes in 3 files)."""
    root = tmp_path_factory.mktemp("raw")
    write_log(root / "old" / "a.mcap", [0, 1, 2])
    for k, episodes in enumerate(([0, 1], [2, 3], [4, 5])):
        write_log(root / "new" / f"episode_{k}.mcap", episodes, start_ns=(1 + 10 * k) * 10**9)
    return {"old": root / "old", "new": root / "new"}


@pytest.fixture
def ingested(tmp_path: Path, sources: dict[str, Path], store: str, capsys: pytest.CaptureFixture[str]) -> tuple[Path, Path]:
    """``(params, out)``: the old recording ingested by the stage, with the track stage's outputs beside."""
    params, out = ingest_params(tmp_path), tmp_path / "processed" / "soft"
    assert run_stage(ingest_stage.main, ingest_argv(params, sources["old"], out)) == 0
    (out / "tracked").mkdir()
    (out / "tracked" / "episode_000000.parquet").write_bytes(b"the track stage's")
    capsys.readouterr()
    return params, out


@pytest.mark.parametrize(
    ("writer", "code"),
    [("episode parquet", c) for c in CODES] + [(w, c) for w in ("info.json", "swap rename") for c in (errno.ENOSPC, errno.EIO)],
    ids=lambda v: errno.errorcode.get(v, v) if isinstance(v, int) else v,
)
def test_a_failed_ingest_write_stops_the_stage_naming_the_output_and_keeps_the_old_one(
    ingested: tuple[Path, Path],
    sources: dict[str, Path],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    writer: str,
    code: int,
) -> None:
    params, out = ingested
    before = digests(out)
    if writer == "episode parquet":  # the third episode written (pyarrow raises OSError(28) without a file name)
        failed = fail_on(monkeypatch, pq, "write_table", nth(3), code)
        named = out  # an episode not yet placed: the output folder
    elif writer == "info.json":
        failed = fail_on(monkeypatch, Path, "write_bytes", lambda p, *a: p.name.startswith(".info.json."), code)
        named = out / "meta" / "info.json"
    else:  # the new episodes going in, after the old outputs went aside

        def swap_in(src: object, dst: object) -> bool:
            return Path(str(dst)) == out / "episodes" and Path(str(src)).parent.name.startswith(STAGING_PREFIX)

        failed = fail_on(monkeypatch, os, "replace", swap_in, code)
        named = out / "episodes"
    assert run_stage(ingest_stage.main, ingest_argv(params, sources["new"], out)) == 2
    monkeypatch.undo()
    assert failed
    err = capsys.readouterr().err
    assert one_error_line(err) == f"error: {named}: cannot write ({os.strerror(code)})"
    assert "unreadable" not in err and "skipped" not in err
    assert digests(out) == before  # the old episodes, meta and quality, and the track stage's outputs
    assert not [p for p in out.iterdir() if p.name.startswith(STAGING_PREFIX)]
    # The same input ingests whole once the disk is back.
    assert run_stage(ingest_stage.main, ingest_argv(params, sources["new"], out)) == 0
    quality = json.loads((out / "quality.json").read_text())
    assert quality["episodes_kept"] == list(range(6)) and quality["files_failed"] == []


def test_eio_reading_an_input_file_is_still_that_files_counted_skip(
    ingested: tuple[Path, Path], sources: dict[str, Path], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Where the error happens decides, not its errno: EIO reading episode_1.mcap skips that file."""
    params, out = ingested
    bad = sources["new"] / "episode_1.mcap"
    real_iter = LogReader.__iter__

    def reading(self: LogReader) -> Iterator[object]:
        for k, m in enumerate(real_iter(self)):
            if Path(self.path) == bad and k == 50:
                raise OSError(errno.EIO, os.strerror(errno.EIO), str(bad))
            yield m

    monkeypatch.setattr(LogReader, "__iter__", reading)
    assert run_stage(ingest_stage.main, ingest_argv(params, sources["new"], out)) == 0
    quality = json.loads((out / "quality.json").read_text())
    assert quality["files_failed"] == [
        {"file": str(bad), "error": f"{bad}: unreadable (Input/output error)", "reason": "unreadable"}
    ]
    assert quality["episodes_kept"] == [0, 1, 4, 5]
    assert "skipped 1 of 3 files: 1 unreadable" in capsys.readouterr().err


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A real 256 KiB tmpfs (root only; skipped where mounting is not permitted)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "--lazy", str(mount)], capture_output=True)  # a failed writer may hold a file open


def test_ingest_into_a_really_full_disk_stops_and_keeps_the_old_output(
    small_tmpfs: Path, tmp_path: Path, store: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """The issue's case on a real file system: 4 episodes fit, 20 do not (each is ~18 KB)."""
    write_log(tmp_path / "small" / "a.mcap", [0, 1, 2, 3])
    write_log(tmp_path / "big" / "a.mcap", list(range(20)))
    params, out = ingest_params(tmp_path), small_tmpfs / "soft"
    assert run_stage(ingest_stage.main, ingest_argv(params, tmp_path / "small", out)) == 0
    before = digests(out)
    capsys.readouterr()
    assert run_stage(ingest_stage.main, ingest_argv(params, tmp_path / "big", out)) == 2
    err = capsys.readouterr().err
    assert one_error_line(err) == f"error: {out}: cannot write (No space left on device)"
    assert "unreadable" not in err
    assert digests(out) == before
    assert sorted(p.name for p in out.iterdir()) == ["episodes", "meta", "quality.json"]


def test_torchs_full_disk_runtime_error_is_a_write_error_naming_the_file(small_tmpfs: Path, tmp_path: Path) -> None:
    """torch's writer reports ENOSPC as ``RuntimeError: ... unexpected pos``; atomic_write names the file."""
    (small_tmpfs / "model.pt").write_bytes(b"the old model")
    with pytest.raises(WriteError) as exc:
        atomic_write(small_tmpfs / "model.pt", lambda p: torch.save({"w": torch.zeros(1_000_000)}, p))
    assert (exc.value.errno, exc.value.filename) == (errno.ENOSPC, str(small_tmpfs / "model.pt"))
    assert (small_tmpfs / "model.pt").read_bytes() == b"the old model"
    assert [p.name for p in small_tmpfs.iterdir()] == ["model.pt"]
    # Any other RuntimeError of a writer (on a disk with space left) is left alone.
    with pytest.raises(RuntimeError, match="not a disk problem"):
        atomic_write(tmp_path / "x", lambda p: (_ for _ in ()).throw(RuntimeError("not a disk problem")))


def test_a_failed_write_in_a_staged_folder_names_the_output_not_the_staging_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "tracked"
    fail_on(monkeypatch, Path, "write_bytes", lambda p, *a: True, errno.ENOSPC)
    with pytest.raises(WriteError) as exc, staged_dir(target) as tmp:
        atomic_write_bytes(tmp / "meta" / "info.json", b"{}")
    assert exc.value.filename == str(target / "meta" / "info.json")
    assert list(tmp_path.iterdir()) == []


# ---- track ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO], ids=errno.errorcode.get)
def test_a_failed_track_write_stops_the_stage_naming_the_output_and_keeps_the_old_one(
    ingested: tuple[Path, Path],
    tmp_path: Path,
    write_params: Callable[..., Path],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    code: int,
) -> None:
    _, processed = ingested
    (processed / "tracked" / "episode_000000.parquet").unlink()
    params = write_params(tmp_path / "track", {"track.source": "ground_truth", "track.workers": 1})
    out, metrics = processed / "tracked", processed / "tracking_metrics.json"
    argv = ["--params", str(params), "--material", "soft", "--episodes", str(processed / "episodes")]
    argv += ["--out", str(out), "--metrics", str(metrics)]
    assert run_stage(track_stage.main, argv) == 0
    before = digests(processed)
    capsys.readouterr()
    fail_on(monkeypatch, pq, "write_table", nth(2), code)
    assert run_stage(track_stage.main, argv) == 2
    monkeypatch.undo()
    assert (
        one_error_line(capsys.readouterr().err) == f"error: {out / 'episode_000001.parquet'}: cannot write ({os.strerror(code)})"
    )
    assert digests(processed) == before
    assert not [p for p in processed.iterdir() if ".staging." in p.name]


# ---- train ---------------------------------------------------------------------------------------

TRAIN_PARAMS = """
materials: [soft, elastic]
train:
  td3plusbc: {{n_steps: {n_steps}, n_steps_per_epoch: 10, checkpoint_every_steps: 10, batch_size: 32, hidden_units: 16,
    n_layers: 2}}
  execution: {{torch_threads: 1, workers: 1, backend: d3rlpy, precision: fp32}}
experiments:
  soft-2-a2p5-s0: {{study: unit_write_errors, material: soft, ratio: 2, alpha: 2.5, seed: 0, strategy: intra}}
train_groups:
  soft-2: {{material: soft, ratio: 2}}
"""


@pytest.mark.parametrize("writer", ["checkpoint", "model metrics.json"])
def test_a_failed_train_write_stops_the_stage_naming_the_output_and_keeps_the_old_model(
    dataset_dir: Path,
    tmp_path: Path,
    store: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    writer: str,
) -> None:
    params = tmp_path / "params.yaml"
    out = tmp_path / "models" / "soft-2"
    argv = ["--params", str(params), "--group", "soft-2", "--dataset", str(dataset_dir), "--out", str(out)]
    params.write_text(TRAIN_PARAMS.format(n_steps=20))
    assert run_stage(train_stage.main, argv) == 0
    before = digests(out)
    capsys.readouterr()
    params.write_text(TRAIN_PARAMS.format(n_steps=30))  # another fingerprint: the run is trained again
    run_dir = out / "soft-2-a2p5-s0"
    if writer == "checkpoint":
        fail_on(monkeypatch, Path, "write_bytes", lambda p, *a: p.name.startswith(".step_"), errno.ENOSPC)
        named = tmp_path / "models" / "soft-2.checkpoints" / "fixed" / "soft-2-a2p5-s0" / "step_000000010.pt"
    else:
        fail_on(monkeypatch, Path, "write_bytes", lambda p, *a: p.name.startswith(".metrics.json."), errno.ENOSPC)
        named = run_dir / "metrics.json"
    assert run_stage(train_stage.main, argv) == 2
    monkeypatch.undo()
    assert one_error_line(capsys.readouterr().err) == f"error: {named}: cannot write (No space left on device)"
    assert digests(out) == before
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


# ---- augment, and the MCAP writer of collect and evaluation ---------------------------------------


def test_a_failed_augment_write_stops_the_stage_naming_the_output_and_keeps_the_old_dataset(
    tmp_path: Path, store: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from _tracked import write_tracked

    from stages import augment as augment_stage

    tracked = write_tracked(tmp_path / "tracked", n_episodes=4, test_ids=(3,))
    out = tmp_path / "datasets" / "soft-2"
    argv = ["--params", str(Path(__file__).resolve().parents[1] / "params.yaml"), "--material", "soft"]
    argv += ["--tracked", str(tracked), "--out", str(out)]
    assert run_stage(augment_stage.main, [*argv, "--ratio", "2"]) == 0
    before = digests(out)
    capsys.readouterr()
    fail_on(monkeypatch, Path, "write_bytes", lambda p, *a: p.name.startswith(".dataset.npz."), errno.EDQUOT)
    assert run_stage(augment_stage.main, [*argv, "--ratio", "3"]) == 2
    monkeypatch.undo()
    assert one_error_line(capsys.readouterr().err) == f"error: {out / 'dataset.npz'}: cannot write (Disk quota exceeded)"
    assert digests(out) == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["soft-2"]


def test_the_mcap_writer_names_its_file_when_the_disk_fills(small_tmpfs: Path) -> None:
    """collect's episodes and evaluation's rollout logs: a full disk names the log, not just "[Errno 28]"."""
    import numpy as np

    from pipeline.rawlog.contract import LogConfig, LogWriter

    path = small_tmpfs / "episode_000000.mcap"
    noise = np.random.default_rng(0).integers(0, 255, 600_000, dtype=np.uint8)  # incompressible
    with pytest.raises(WriteError) as exc:
        with LogWriter(path, LogConfig(chunk_size_bytes=4096)) as w:
            for k in range(10):
                w.write(
                    w.topics.color,
                    {"header": _header(k), "format": "jpeg", "data": noise[k * 60_000 : (k + 1) * 60_000].tolist()},
                    k,
                )
            w.commit()
    assert (exc.value.errno, exc.value.filename) == (errno.ENOSPC, str(path))
    assert not path.exists()


def _header(k: int) -> dict[str, object]:
    return {"stamp": {"sec": 0, "nanosec": k}, "frame_id": "camera"}
