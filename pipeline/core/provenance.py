"""Provenance: the git commit of the working tree and the digests of a stage's inputs.

``dataset_digest`` prefers the DVC md5 of a path from ``dvc.lock`` (when the lock lists it
and its size still matches), else a content md5 computed here.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path
from typing import Any

import yaml

from pipeline.core.files import tree_digest

REPO_ROOT = Path(__file__).resolve().parents[2]


def git_commit(root: Path = REPO_ROOT) -> tuple[str | None, bool | None]:
    """``(HEAD sha, working tree dirty)``; ``(None, None)`` outside git."""
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            # dvc.lock is rewritten by the running `dvc repro` itself: not a source change.
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)dvc.lock"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None, None
    return sha or None, bool(status.strip())


def content_digest(path: Path) -> str:
    """md5 of a file or folder (:func:`pipeline.core.files.tree_digest`)."""
    return tree_digest(path, "md5")


def _size_and_count(path: Path) -> tuple[int, int]:
    if path.is_file():
        return path.stat().st_size, 1
    files = [p for p in path.rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files), len(files)


# libyaml's parser where PyYAML was built with it: the default pipeline's dvc.lock is ~300 KB, which the
# pure-Python parser took seconds to read, in every stage that logs its inputs.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _lock_entries(lock_path: Path) -> list[dict[str, Any]]:
    try:
        text = lock_path.read_text()
    except OSError:
        return []
    return _parse_lock_entries(text)


@functools.lru_cache(maxsize=4)
def _parse_lock_entries(text: str) -> list[dict[str, Any]]:
    """The lock's out and dep records, parsed once per content of the file (read every time: cheap)."""
    try:
        lock = yaml.load(text, Loader=_YAML_LOADER) or {}  # noqa: S506 (a safe loader)
    except yaml.YAMLError:
        return []
    entries: list[dict[str, Any]] = []
    stages = lock.get("stages", {}) if isinstance(lock, dict) else {}
    for stage in stages.values() if isinstance(stages, dict) else []:
        # Outs first: the producing stage's record is the authoritative one.
        for kind in ("outs", "deps"):
            entries.extend(e for e in stage.get(kind, []) or [] if isinstance(e, dict) and "path" in e)
    return entries


def dataset_digest(path: Path, root: Path = REPO_ROOT) -> tuple[str, str]:
    """``(digest, source)`` of an input path; source is ``dvc.lock`` or ``content``.

    The ``dvc.lock`` md5 is used only when its recorded size (and file count
    for folders) still matches the path on disk, so a stale lock (a stage
    re-run by hand) falls back to hashing the content.
    """
    path = Path(path)
    resolved = path.resolve()
    lock_path = root / "dvc.lock"
    if lock_path.exists():
        for entry in _lock_entries(lock_path):
            if (root / entry["path"]).resolve() != resolved:
                continue
            md5 = entry.get("md5")
            if not md5 or not path.exists():
                break
            size, nfiles = _size_and_count(path)
            if entry.get("size", size) == size and entry.get("nfiles", nfiles) == nfiles:
                return str(md5), "dvc.lock"
            break
    if not path.exists():
        return "missing", "missing"
    return content_digest(path), "content"


def relative_path(path: Path, root: Path = REPO_ROOT) -> str:
    resolved = Path(path).resolve()
    try:
        return resolved.relative_to(root).as_posix()
    except ValueError:
        return resolved.as_posix()
