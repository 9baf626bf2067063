"""pipeline.core.files: atomic writes leave the old file or the new one, never a mix or a
stray temporary file; finished files follow the umask; a staged folder replaces
its target only on success."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from pipeline.core.files import atomic_write, atomic_write_json, replace_dir, staged_dir


@pytest.fixture
def umask() -> Iterator[None]:
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize(("mask", "file_mode", "dir_mode"), [(0o022, 0o644, 0o755), (0o002, 0o664, 0o775), (0o077, 0o600, 0o700)])
def test_outputs_follow_the_umask(tmp_path: Path, umask: None, mask: int, file_mode: int, dir_mode: int) -> None:
    os.umask(mask)
    atomic_write_json(tmp_path / "a.json", {"x": 1})
    assert _mode(tmp_path / "a.json") == file_mode
    with staged_dir(tmp_path / "out") as tmp:
        (tmp / "f").write_text("x")
    assert _mode(tmp_path / "out") == dir_mode


def test_failed_write_keeps_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "policy.pt"
    target.write_bytes(b"old")

    def half_then_fail(tmp: Path) -> None:
        tmp.write_bytes(b"new but incomplete")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, half_then_fail)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.pt"]


def test_temporary_name_keeps_the_extension(tmp_path: Path) -> None:
    seen: list[str] = []
    atomic_write(tmp_path / "policy.pt", lambda tmp: seen.append(tmp.name) or tmp.write_bytes(b"x"))
    assert seen[0].startswith(".policy.pt.") and seen[0].endswith(".pt")


def test_staged_dir_swaps_in_only_on_success(tmp_path: Path) -> None:
    target = tmp_path / "episodes"
    replace_dir(target, {"a.parquet": b"good", "meta/info.json": b"{}"})
    with pytest.raises(RuntimeError):
        with staged_dir(target) as tmp:
            (tmp / "b.parquet").write_bytes(b"partial")
            raise RuntimeError("no usable episode")
    assert sorted(p.relative_to(target).as_posix() for p in target.rglob("*") if p.is_file()) == ["a.parquet", "meta/info.json"]
    assert [p.name for p in tmp_path.iterdir()] == ["episodes"]  # no staging folder left behind
    replace_dir(target, {"c.parquet": b"new"})
    assert [p.name for p in target.iterdir()] == ["c.parquet"]


@pytest.mark.slow
def test_a_killed_runs_staging_folder_is_removed_by_the_next_run_but_a_live_one_is_kept(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    script = (
        "import sys, time\nfrom pathlib import Path\nfrom pipeline.core.files import staged_dir\n"
        "with staged_dir(Path(sys.argv[1])) as tmp:\n"
        "    (tmp / 'half.parquet').write_bytes(b'x')\n    print('staged', flush=True)\n    time.sleep(600)\n"
    )
    repo = Path(__file__).resolve().parents[1]
    target = tmp_path / "tracked"
    procs = [
        subprocess.Popen([sys.executable, "-c", script, str(target)], cwd=repo, stdout=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    try:
        for p in procs:
            assert p.stdout is not None and p.stdout.readline().strip() == "staged"
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(timeout=30)
        time.sleep(0.1)
        assert len(list(tmp_path.glob(".tracked.staging.*"))) == 2
        with staged_dir(target) as tmp:
            (tmp / "episode_000000.parquet").write_bytes(b"new")
        left = list(tmp_path.glob(".tracked.staging.*"))
        assert [p.name.split(".")[3] for p in left] == [str(procs[1].pid)]  # only the live run's folder
        assert [p.name for p in target.iterdir()] == ["episode_000000.parquet"]
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=30)
