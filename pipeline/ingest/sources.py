"""Ingest's sources: the MCAP files under a folder, in reading order, each with its recording.

Input: a folder of ``*.mcap`` files and/or rosbag2 folders (``metadata.yaml``
plus MCAP storage files, as ``ros2 bag record -s mcap`` writes), or one such
folder or file itself. Bare files are read in name order, a rosbag2 folder in
the order of its ``relative_file_paths``.

A *recording* is a rosbag2 folder, or a bare MCAP file. A rig's recorder
may count episodes per recording, so two recordings may both hold an
episode 0; ingest identifies an episode by (recording, recorded index). A
recording is not a *session* (the continuous chain an episode belongs to,
stated by its start event, :mod:`pipeline.rawlog.contract`): the sim writes one bare
file per episode, many per session.

A broken description of the input is one :class:`~pipeline.core.errors.DataError`
line naming the file: a missing input folder, a ``metadata.yaml`` that is not
rosbag2 metadata, records another storage, or names a file that is missing or
outside its folder, and a symbolic link in the input folder that leads outside
it (``raw/sim/soft/evil.mcap -> /etc/passwd``: the link is named, nothing of
the target is read). Links that stay inside the folder are read as the files
they lead to; the input folder itself may be a link. A file that cannot be read as MCAP is not an error here:
:func:`file_problem` names its reason, and ingest counts it as a skipped file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from pipeline.core.errors import DataError
from pipeline.ingest.quality import EMPTY_FILE, NOT_MCAP, UNREADABLE
from pipeline.rawlog.contract import MCAP_MAGIC


@dataclass(frozen=True)
class LogSource:
    path: Path
    recording: str  # the rosbag2 folder, or the bare file itself


def find_log_sources(source: Path) -> list[LogSource]:
    """MCAP files of a folder (bare files and rosbag2 folders), in reading order, with their recordings."""
    source = Path(source)
    if source.is_file():
        return [LogSource(source, str(source))]
    if not source.is_dir():
        raise DataError(f"{source}: input folder not found")
    if (source / "metadata.yaml").exists():
        return [LogSource(p, str(source)) for p in rosbag2_files(source)]
    found: list[LogSource] = []
    root = source.resolve()
    for entry in sorted(source.iterdir()):
        if entry.is_symlink() and not entry.resolve().is_relative_to(root):
            raise DataError(f"{entry}: a symbolic link to outside the input folder {source} (refused: copy or move the data in)")
        if entry.is_dir() and (entry / "metadata.yaml").exists():
            found.extend(LogSource(p, str(entry)) for p in rosbag2_files(entry))
        elif entry.is_file() and entry.suffix == ".mcap":
            found.append(LogSource(entry, str(entry)))
    return found


def find_log_files(source: Path) -> list[Path]:
    """The files of :func:`find_log_sources`, in reading order."""
    return [s.path for s in find_log_sources(source)]


def rosbag2_files(bag: Path) -> list[Path]:
    """The storage files a rosbag2 folder's ``metadata.yaml`` names, each checked to exist inside the folder."""
    meta_path = bag / "metadata.yaml"
    try:
        meta = yaml.safe_load(meta_path.read_text())
        info = meta["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier", "mcap")
        rel = info.get("relative_file_paths") or sorted(p.name for p in bag.glob("*.mcap"))
    except OSError as exc:
        raise DataError(f"{meta_path}: unreadable ({exc.strerror})") from exc
    except (yaml.YAMLError, KeyError, TypeError, AttributeError) as exc:
        raise DataError(f"{meta_path}: not a rosbag2 metadata file ({exc})") from exc
    if storage != "mcap":
        raise DataError(f"{meta_path}: storage_identifier {storage!r} is not supported (record with -s mcap)")
    if not isinstance(rel, list) or not all(isinstance(r, str) for r in rel):
        raise DataError(f"{meta_path}: relative_file_paths must be a list of file names, got {rel!r}")
    files = []
    for name in rel:
        path = bag / name
        if not path.resolve().is_relative_to(bag.resolve()):
            raise DataError(f"{meta_path}: relative_file_paths names {name!r}, which is (or links to) outside the bag folder")
        if not path.is_file():
            raise DataError(f"{meta_path}: relative_file_paths names {name!r}, but {path} is missing")
        files.append(path)
    return files


def file_problem(path: Path) -> tuple[str, str] | None:
    """``(reason, error)`` when ``path`` cannot be read as MCAP at all, else ``None``."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        return UNREADABLE, f"{path}: unreadable ({exc.strerror})"
    if not head:
        return EMPTY_FILE, f"{path}: empty file (0 bytes)"
    if head != MCAP_MAGIC:  # what it starts with instead is the file's content: never quoted
        return NOT_MCAP, f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)"
    return None
