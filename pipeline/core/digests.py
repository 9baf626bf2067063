"""Every digest the pipeline writes or compares, each named for what it digests.

The values are stored: in ``dvc.lock`` and MLflow's dataset inputs, in
``collect.json`` (a collection resumes only under the same digest), in
checkpoints' ``latest.json`` and model folders' ``config.json`` (a run
resumes, and a finished model is kept, only under the same fingerprint), in
``selection_goals.json`` caches and in ``policy.pt``. So each function's
algorithm and byte layout is fixed: a change would orphan every stored value
(a resume would start over, a kept model would retrain). None is a security
measure; a collision would only mean a stale cache hit.

=================================  =======  ===============================================
function                           algo     why this one
=================================  =======  ===============================================
:func:`tree_digest` (default)      md5      DVC's: comparable with the md5 in ``dvc.lock``
:func:`input_digest`               md5      ``dvc.lock``'s own md5 where current, else the above
:func:`file_digest` (default)      sha256   a source recording's provenance (ingest's
                                            ``info.json``); no DVC value to match
:func:`config_and_code_digest`     sha256   ``collect.json``'s ``config_digest``
:func:`policy_archive_digest`      sha256   the ``serialization_id`` of ``policy.pt``
:func:`arrays_digest`              md5      a goal dataset's rows, in the run fingerprints
:func:`json_digest`                md5      run, group and model fingerprints, selection caches
:func:`name_digest`                sha1     the tail of a cut sweep name (8 hex digits)
=================================  =======  ===============================================

md5 is used where a value must match DVC's md5; the fingerprints were md5
from their first stored value, and sha1 the sweep names', and both stay so.
sha256 everywhere else.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.core.config import to_dict
from pipeline.core.provenance import REPO_ROOT

_CHUNK = 1 << 20


def file_digest(path: Path, algorithm: str = "sha256") -> str:
    """The hex digest of one file's bytes."""
    h = hashlib.new(algorithm)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def tree_digest(path: Path, algorithm: str = "md5") -> str:
    """Digest of a file, or of a folder's sorted ``(relative path, file digest)`` list.

    Not DVC's ``.dir`` hash (that one hashes DVC's JSON manifest), but just as
    stable: equal contents give equal digests.
    """
    path = Path(path)
    if path.is_file():
        return file_digest(path, algorithm)
    h = hashlib.new(algorithm)
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(f"{f.relative_to(path).as_posix()}\0{file_digest(f, algorithm)}\n".encode())
    return h.hexdigest()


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


def input_digest(path: Path, root: Path = REPO_ROOT) -> tuple[str, str]:
    """``(digest, source)`` of a stage's input path; source is ``dvc.lock``, ``content`` or ``missing``.

    The ``dvc.lock`` md5 is used only when its recorded size (and file count
    for folders) still matches the path on disk, so a stale lock (a stage
    re-run by hand) falls back to :func:`tree_digest` of the content.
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
    return tree_digest(path, "md5"), "content"


def config_and_code_digest(cfgs: Sequence[object], code_files: Iterable[Path]) -> str:
    """16 hex digits of sha256 over the configs (sorted-key JSON of :func:`~pipeline.core.config.to_dict`)
    and then the bytes of each code file, in order: what a recording is a function of."""
    h = hashlib.sha256(json.dumps([to_dict(c) for c in cfgs], sort_keys=True).encode())
    for path in code_files:
        h.update(Path(path).read_bytes())
    return h.hexdigest()[:16]


def arrays_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """md5 of named arrays: by sorted name, the name, dtype and shape, then the C-order bytes."""
    h = hashlib.md5()
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name])
        h.update(f"{name}{arr.dtype}{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def json_digest(value: Any) -> str:
    """md5 of ``value`` as sorted-key JSON (``str()`` of anything JSON has no type for)."""
    return hashlib.md5(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()


def policy_archive_digest(records: Iterable[tuple[str, bytes]]) -> str:
    """sha256 over a TorchScript archive's ``(name, data)`` records, each ``name \\0 data``, its
    ``serialization_id`` records left out (the id is derived from this digest)."""
    return hashlib.sha256(
        b"".join(n.encode() + b"\0" + data for n, data in records if not n.endswith("serialization_id"))
    ).hexdigest()


def name_digest(name: str) -> str:
    """8 hex digits of sha1 of ``name``: keeps a name cut to length unique."""
    return hashlib.sha1(name.encode()).hexdigest()[:8]
