"""File writes that never leave a half-written output, and never pass a failed write off as bad input.

Every output of the pipeline is written through :func:`atomic_write` (a
temporary name in the same folder, then ``os.replace``), so a killed stage
leaves either the old file or the new one, never a mix. A temporary file
keeps the target's extension (``.policy.pt.<random>.tmp.pt``) because some
writers pick their format from it (d3rlpy's ``save_policy``). Finished files
get the permissions of a plain ``open()`` under the current umask, not
``mkstemp``'s 0600, so a team can read a shared checkout.

Write errors (:class:`WriteError`): an ``OSError`` while writing an output
(a full disk, a quota, a read-only or failing file system) is re-raised as a
``WriteError`` naming the *output's* final path, never the temporary one, so
that a stage can tell it from an error reading its input (which it may count
as a damaged file) by where it happened, not by its errno: ``EIO`` reading an
input is the input's problem, ``EIO`` writing the output is not. It stays an
``OSError``, so :func:`pipeline.edges.cli.run_stage` reports it as one
``error: <path>: cannot write (<reason>)`` line with exit status 2. torch's
writer reports a full disk as a ``RuntimeError`` ("unexpected pos"); one
raised while the file system has no space left is taken as ``ENOSPC``.

Folder outputs (:func:`staged_outputs`, and :func:`staged_dir` for one
folder) are built in a hidden staging folder next to them and swapped in by
renames only when the block succeeded. The swap moves the old outputs into
the staging folder's ``.replaced/`` first, then the new ones in, the first
name last: ``names[0]`` is the commit record. Until it is in, the old
outputs are the good copy and are never deleted: a failure part-way puts them
back, and after a kill at any rename the next run puts them back
(:func:`recover_staging`) before it does anything else. Once it is in, the
new outputs are complete and the moved-aside ones are removed. A live run
holds a lock on its staging folder, so another run never touches it.

Content digests live in :mod:`pipeline.core.digests`.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

REPLACED = ".replaced"  # inside a staging folder: the old outputs a swap moved aside, until it is complete
# Free space below which a writer's RuntimeError is taken for a full disk (a file system may refuse
# a write with a few blocks left, for its own metadata), or 1 % of the file system where that is less.
_FULL_BYTES = 1 << 20


class WriteError(OSError):
    """An output could not be written (disk full, quota, read-only or failing file system).

    Never the input's fault: a stage does not count it as a damaged input file.
    ``filename`` is the output's path, ``strerror`` ``cannot write (<reason>)``.
    """


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        return os.strerror(exc.errno)
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__


def write_error(path: Path, exc: BaseException, code: int | None = None) -> WriteError:
    """``exc``, raised while writing ``path``, as a :class:`WriteError` naming ``path``."""
    code = code if code is not None else exc.errno if isinstance(exc, OSError) else None
    return WriteError(code, f"cannot write ({_reason(exc) if code is None else os.strerror(code)})", str(path))


def _no_space(folder: Path) -> bool:
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < min(_FULL_BYTES, st.f_blocks * st.f_frsize // 100)


@contextmanager
def writing(path: Path, only: Sequence[Path] | None = None) -> Iterator[None]:
    """Re-raise an ``OSError`` of the block as a :class:`WriteError` naming ``path``.

    With ``only`` (the files the block writes: ``path``, its temporary name),
    the error of another file, one the block reads, is left as it is. A
    :class:`WriteError` of a nested write keeps its own path.
    """
    mine = None if only is None else {str(p) for p in only}
    try:
        yield
    except WriteError:
        raise
    except OSError as exc:
        if mine is not None and exc.filename is not None and str(exc.filename) not in mine:
            raise
        raise write_error(path, exc) from exc
    except RuntimeError as exc:  # torch's writer: "[enforce fail at inline_container.cc] unexpected pos"
        if _no_space(Path(path).parent):
            raise write_error(path, exc, errno.ENOSPC) from exc
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Call ``write(tmp)`` on a temporary path next to ``path``, then rename it to ``path``.

    An ``OSError`` writing it is a :class:`WriteError` naming ``path``; ``path`` is then as it was.
    """
    path = Path(path)
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")
        os.close(fd)
    tmp = Path(tmp_name)
    try:
        with writing(path, only=(path, tmp)):
            write(tmp)
            os.chmod(tmp, 0o666 & ~_umask())
            os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def json_default(o: Any) -> Any:
    """numpy scalars and arrays and paths as plain JSON values."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def json_text(obj: Any) -> str:
    return json.dumps(obj, indent=2, sort_keys=False, default=json_default) + "\n"


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json_text(obj))


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ---- staged folder outputs: built aside, swapped in by renames that survive a kill at any point


def _exists(path: Path) -> bool:
    return os.path.lexists(path)


def _move(src: Path, dst: Path, output: Path) -> None:
    """``os.replace`` of a part of the swap of ``output``; a failure is a :class:`WriteError` naming it."""
    with writing(output):
        os.replace(src, dst)


def _swap(folder: Path, staging: Path, names: Sequence[str]) -> None:
    """Old outputs into ``staging/.replaced`` (``names`` in order), then the new ones in, ``names[0]`` last."""
    aside = staging / REPLACED
    with writing(folder):
        aside.mkdir()
    for name in names:
        if _exists(folder / name):
            _move(folder / name, aside / name, folder / name)
    for name in reversed(names):
        _move(staging / name, folder / name, folder / name)


def _settle(folder: Path, staging: Path, names: Sequence[str]) -> None:
    """End the swap a staging folder records, then remove the folder.

    No ``.replaced``: the swap never started; the staging folder holds nothing
    but the unfinished new outputs. ``names[0]`` moved in: the swap is complete,
    the moved-aside old outputs are left over. Otherwise it stopped part-way:
    every new output that went in is taken back out and every old one put back,
    and ``.replaced`` is removed (empty) only then, so that a kill during this
    leaves a state this function finishes the next time, and the staging folder
    is deleted only once it holds no good copy.
    """
    aside = staging / REPLACED
    if aside.is_dir() and _exists(staging / names[0]):
        for name in names:
            if not _exists(staging / name) and _exists(folder / name):
                _move(folder / name, staging / name, folder / name)  # a new output that went in
            if _exists(aside / name):
                _move(aside / name, folder / name, folder / name)
        with writing(folder):
            aside.rmdir()
    shutil.rmtree(staging, ignore_errors=True)


def _try_lock(path: Path) -> int | None:
    """A locked descriptor of ``path``, or None when a live run holds it (or it cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def recover_staging(folder: Path, names: Sequence[str], prefix: str) -> list[Path]:
    """Settle and remove the staging folders ``folder/<prefix>*`` of killed runs (a live run's is locked).

    A run killed part-way through its swap gets its old outputs back
    (:func:`_settle`); its staging folder is removed only after that.
    Returns the folders removed.
    """
    removed = []
    for staging in sorted(Path(folder).glob(f"{prefix}*")):
        fd = _try_lock(staging)
        if fd is None:
            continue
        try:
            pid = staging.name[len(prefix) :].split(".", 1)[0]
            if not (staging / REPLACED).exists() and pid.isdigit() and int(pid) != os.getpid() and pid_alive(int(pid)):
                continue  # a live run's folder in the instant between its creation and its lock (it holds no old output)
            _settle(Path(folder), staging, names)
        finally:
            os.close(fd)
        removed.append(staging)
    return removed


@contextmanager
def staged_outputs(folder: Path, names: Sequence[str], prefix: str) -> Iterator[Path]:
    """A locked staging folder ``folder/<prefix><pid>.<random>`` for the outputs ``names``; when the block
    succeeds (and wrote every one of them), ``staging/<name>`` replaces ``folder/<name>`` for each.

    ``folder`` must exist. Other entries of ``folder`` are left alone; other
    entries of the staging folder are scratch, removed with it. On any failure
    (in the block or part-way through the swap) the old outputs are as they
    were. An ``OSError`` writing into the staging folder is a
    :class:`WriteError` naming the output it was for.
    """
    folder = Path(folder)
    recover_staging(folder, names, prefix)
    with writing(folder):
        staging = Path(tempfile.mkdtemp(dir=folder, prefix=f"{prefix}{os.getpid()}."))
    lock = os.open(staging, os.O_RDONLY)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield staging
            if missing := [n for n in names if not _exists(staging / n)]:
                raise FileNotFoundError(errno.ENOENT, f"the staged outputs lack {', '.join(missing)}", str(staging))
            _swap(folder, staging, names)
        except OSError as exc:
            named = _for_output(exc, folder, staging, names)
            if named is exc:
                raise
            raise named from exc
        finally:
            _settle(folder, staging, names)
    finally:
        os.close(lock)


def _for_output(exc: OSError, folder: Path, staging: Path, names: Sequence[str]) -> OSError:
    """A :class:`WriteError` of a file in the staging folder, named as the output it was for."""
    if not isinstance(exc, WriteError) or exc.filename is None:
        return exc
    try:
        rel = Path(exc.filename).relative_to(staging)
    except ValueError:
        return exc
    target = folder / rel if rel.parts and rel.parts[0] in names else folder
    return WriteError(exc.errno, exc.strerror, str(target))


def _legacy_old(target: Path) -> None:
    """Earlier versions moved the old output to ``.<name>.old.<pid>.<random>/<name>`` and deleted that
    at the next run, even when a kill had left no ``<name>``: put such a copy back first."""
    for old in sorted(target.parent.glob(f".{target.name}.old.*")):
        fd = _try_lock(old)
        if fd is None:
            continue
        try:
            pid = old.name.split(".")[-2] if old.name.count(".") >= 4 else ""
            if pid.isdigit() and pid_alive(int(pid)):
                continue
            if not _exists(target) and _exists(old / target.name):
                os.replace(old / target.name, target)
            shutil.rmtree(old, ignore_errors=True)
        finally:
            os.close(fd)


def remove_stale_staging(target: Path) -> list[Path]:
    """Settle and remove the staging folders of ``target`` left by killed runs (:func:`recover_staging`)."""
    target = Path(target)
    _legacy_old(target)
    return recover_staging(target.parent, [target.name], f".{target.name}.staging.")


@contextmanager
def staged_dir(target: Path) -> Iterator[Path]:
    """Build a folder aside and swap it in for ``target`` only when the block succeeds.

    The block fills the yielded folder (``.<name>.staging.<pid>.<random>/<name>``).
    On any exception ``target`` is left as it was. Staging folders of killed
    earlier runs are settled first (a run killed mid-swap gets its old
    ``target`` back).
    """
    target = Path(target)
    with writing(target):
        target.parent.mkdir(parents=True, exist_ok=True)
    _legacy_old(target)
    with staged_outputs(target.parent, [target.name], f".{target.name}.staging.") as staging:
        (staging / target.name).mkdir()
        yield staging / target.name


def replace_dir(target: Path, files: Mapping[str, bytes]) -> None:
    """Make ``target`` hold exactly ``files`` (relative path -> content), swapped in whole."""
    with staged_dir(target) as tmp:
        for rel, content in files.items():
            with writing(target / rel):
                (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                (tmp / rel).write_bytes(content)
