"""Output swaps survive a kill at any rename (issue 28, item 5).

A SIGKILL after the old output was moved aside but before the new one was
moved in, followed by a rerun that failed, used to leave neither: the
rerun's stale-staging cleanup deleted the moved-aside copy. Both swaps
(:func:`pipeline.core.files.staged_dir`, one folder; ingest's
:func:`pipeline.ingest.output.staged_output`, three outputs beside another
stage's) are now one implementation, :func:`pipeline.core.files.staged_outputs`,
and these tests kill it at every step of the swap, then kill the recovering
rerun at every step too, then run a rerun that fails: the last good output is
always there and intact, and a rerun that succeeds gives the new output.

In process, a kill is simulated by :class:`Killer`: the N-th rename, rmdir,
mkdir or tree removal raises :class:`Killed` instead of running, and from then
on none of them touches the disk (the ``finally`` blocks still run, as they
would not after SIGKILL, but do nothing). The slow test kills real processes
with ``os._exit`` at each rename.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, suppress
from pathlib import Path

import pytest

from pipeline.core.files import REPLACED, staged_dir
from pipeline.ingest.output import STAGING_PREFIX, staged_output

REPO = Path(__file__).resolve().parents[1]


class Killed(BaseException):
    """The simulated SIGKILL."""


class Killer:
    """Counts the disk-changing calls once armed; the ``at``-th raises :class:`Killed`, and every one
    after it (armed or not) does nothing, so the disk stays as the kill left it."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, at: int, armed: bool = False) -> None:
        self.at, self.armed, self.calls, self.dead = at, armed, 0, False
        for owner, name in ((os, "replace"), (os, "rename"), (os, "rmdir"), (os, "mkdir"), (shutil, "rmtree")):
            monkeypatch.setattr(owner, name, self._wrap(getattr(owner, name)))

    def _wrap(self, real: Callable[..., object]) -> Callable[..., object]:
        def call(*args: object, **kwargs: object) -> object:
            if self.dead:
                return None
            if self.armed:
                self.calls += 1
                if self.calls == self.at:
                    self.dead = True
                    raise Killed(f"killed at disk call {self.at}")
            return real(*args, **kwargs)

        return call


Files = dict[str, str]


class Swap:
    """One staged output kind: how to write a version of it and read what is there."""

    def __init__(self, root: Path, kind: str) -> None:
        self.kind = kind
        self.folder = root / "processed" / "soft"
        self.target = self.folder / "tracked" if kind == "staged_dir" else self.folder
        self.folder.mkdir(parents=True)
        if kind == "staged_output":  # what shares ingest's folder: never touched by its swap
            (self.folder / "tracked").mkdir()
            (self.folder / "tracked" / "episode_000000.parquet").write_text("the track stage's")

    def staged(self) -> AbstractContextManager[Path]:
        return staged_dir(self.target) if self.kind == "staged_dir" else staged_output(self.target)

    def write(self, tag: str, killer: Killer | None = None, fail: bool = False) -> None:
        with self.staged() as tmp:
            if self.kind == "staged_dir":
                files = {"episode_000000.parquet": tag, "meta/info.json": tag}
            else:
                files = {"episodes/episode_000000.parquet": tag, "meta/info.json": tag, "quality.json": tag}
                (tmp / "pending").mkdir()  # scratch of the staging folder, not an output
                (tmp / "pending" / "000000.parquet").write_text(tag)
            for rel, text in files.items():
                (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                (tmp / rel).write_text(text)
            if killer is not None:
                killer.armed = True  # from here on: the swap
            if fail:
                raise RuntimeError("no usable episode")

    def outputs(self) -> Files:
        """The outputs as they stand (relative path -> content)."""
        names = ("episodes", "meta", "quality.json") if self.kind == "staged_output" else ()
        root = self.target
        files = [p for p in root.rglob("*") if p.is_file()] if root.is_dir() else []
        if names:
            files = [p for p in files if p.relative_to(root).parts[0] in names]
        return {p.relative_to(root).as_posix(): p.read_text() for p in sorted(files)}

    def leftovers(self) -> list[str]:
        return sorted(p.name for p in self.folder.iterdir() if p.name.startswith((".tracked.staging.", STAGING_PREFIX)))

    def neighbours_intact(self) -> bool:
        if self.kind == "staged_dir":
            return True
        return (self.folder / "tracked" / "episode_000000.parquet").read_text() == "the track stage's"


def _expected(swap: Swap, tag: str) -> Files:
    if swap.kind == "staged_dir":
        return {"episode_000000.parquet": tag, "meta/info.json": tag}
    return {"episodes/episode_000000.parquet": tag, "meta/info.json": tag, "quality.json": tag}


def _kills(monkeypatch: pytest.MonkeyPatch, run: Callable[[Killer], None], armed: bool = False) -> Iterator[int]:
    """Yield ``at`` = 1, 2, ... after running ``run`` killed at that call, until a run ends without a kill."""
    at = 1
    while True:
        with monkeypatch.context() as m:
            killer = Killer(m, at, armed)
            try:
                run(killer)
            except Killed:
                pass
        if not killer.dead:
            return
        yield at
        at += 1


@pytest.mark.parametrize("kind", ["staged_dir", "staged_output"])
def test_a_kill_at_any_step_of_the_swap_then_a_failed_rerun_keeps_the_last_good_output(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    n_cases = 0
    for first in range(1, 40):
        root = tmp_path / f"{first}"
        swap = Swap(root, kind)
        swap.write("old")
        with monkeypatch.context() as m:
            killer = Killer(m, first)
            try:
                swap.write("new", killer)
            except Killed:
                pass
        if not killer.dead:
            break  # the swap has fewer steps than this
        committed = _committed(swap, "new")
        good = "new" if committed else "old"

        # The recovering rerun is killed at each of its own steps too, then a plain rerun fails.
        second_cases = list(_kills(monkeypatch, lambda k, swap=swap: _fails(swap, k), armed=True))
        assert second_cases  # the recovery itself was killed at each of its steps
        with pytest.raises(RuntimeError, match="no usable episode"):
            swap.write("newer", fail=True)
        assert swap.outputs() == _expected(swap, good), (first, second_cases)
        assert swap.leftovers() == [] and swap.neighbours_intact()
        swap.write("newest")
        assert swap.outputs() == _expected(swap, "newest") and swap.leftovers() == []
        assert swap.neighbours_intact()
        n_cases += 1
    # At least: .replaced/ made, the old output(s) aside, the new one(s) in, the staging folder removed
    # (staged_dir: 1 + 1 + 1 + 1; ingest's: 1 + 3 + 3 + 1), and the steps of that removal.
    assert n_cases > {"staged_dir": 4, "staged_output": 8}[kind]


def _committed(swap: Swap, tag: str) -> bool:
    """Whether the swap's commit record (``meta/`` of ingest, moved in last; the folder of staged_dir) holds ``tag``."""
    record = swap.target / "meta" / "info.json"
    return record.is_file() and record.read_text() == tag


def _fails(swap: Swap, killer: Killer) -> None:
    with suppress(RuntimeError):
        swap.write("newer", killer, fail=True)


def test_a_kill_between_the_two_renames_left_no_output_until_the_rerun_restored_it(tmp_path: Path) -> None:
    """The issue's case, spelled out: after the kill the old folder is only in the staging folder's
    ``.replaced/``, and a rerun that fails puts it back instead of deleting it."""
    swap = Swap(tmp_path, "staged_dir")
    swap.write("old")
    with pytest.MonkeyPatch.context() as m:
        killer = Killer(m, 3)  # 1: .replaced/ made; 2: the old folder moved into it; 3: the new one in
        with pytest.raises(Killed):
            swap.write("new", killer)
    assert not swap.target.exists()
    (staging,) = [swap.folder / n for n in swap.leftovers()]
    assert (staging / REPLACED / "tracked" / "meta" / "info.json").read_text() == "old"
    with pytest.raises(RuntimeError):
        swap.write("newer", fail=True)
    assert swap.outputs() == _expected(swap, "old") and swap.leftovers() == []


def test_the_moved_aside_copy_of_an_earlier_version_is_put_back_not_deleted(tmp_path: Path) -> None:
    """Earlier versions moved the old folder to ``.<name>.old.<pid>.<random>/<name>``; a kill left that
    as the only copy, and the next run deleted it."""
    target = tmp_path / "tracked"
    old = tmp_path / ".tracked.old.99999999.abcd" / "tracked"  # a pid no process has
    (old / "meta").mkdir(parents=True)
    (old / "meta" / "info.json").write_text("old")
    with pytest.raises(RuntimeError), staged_dir(target):
        raise RuntimeError("no usable episode")
    assert (target / "meta" / "info.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tracked"]


SCRIPT = """
import os, sys
from pathlib import Path
from pipeline.core.files import staged_dir
from pipeline.ingest.output import staged_output

kind, target, at = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
real, calls = os.replace, [0]

def replace(src, dst):
    calls[0] += 1
    if calls[0] == at:
        os._exit(9)  # no cleanup at all, as after SIGKILL
    real(src, dst)

with (staged_dir(target) if kind == "staged_dir" else staged_output(target)) as tmp:
    names = ["meta/info.json"] + ([] if kind == "staged_dir" else ["episodes/episode_000000.parquet", "quality.json"])
    for rel in names:
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / rel).write_text("new")
    os.replace = replace
"""


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["staged_dir", "staged_output"])
def test_a_process_killed_at_each_rename_of_its_swap_loses_no_output(tmp_path: Path, kind: str) -> None:
    n_renames = {"staged_dir": 2, "staged_output": 6}[kind]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for at in range(1, n_renames + 1):
        swap = Swap(tmp_path / str(at), kind)
        swap.write("old")
        proc = subprocess.run([sys.executable, "-c", SCRIPT, kind, str(swap.target), str(at)], cwd=REPO, env=env, timeout=60)
        assert proc.returncode == 9
        # The commit record goes in at the last rename, so every kill here comes before it.
        with pytest.raises(RuntimeError):
            swap.write("newer", fail=True)
        assert swap.outputs() == _expected(swap, "old"), at
        assert swap.leftovers() == [] and swap.neighbours_intact()
        swap.write("newest")
        assert swap.outputs() == _expected(swap, "newest")
