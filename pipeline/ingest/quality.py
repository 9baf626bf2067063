"""Ingest's quality report: what was read, kept and skipped, and why.

Contract: one :class:`Quality` per ingest run, filled while the logs stream
through the segmenter and written as ``quality.json`` next to the episodes.
Nothing is dropped silently: every file that is not read, every episode that
is not kept and every sample that is dropped is counted here with its reason.
A skipped file carries one of the short reasons below (so the console can
print counts by reason) and the full error text.

:func:`summary_lines` gives the console lines that tell the user about the
files skipped and the episodes renumbered; the stage prints them.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Short reasons a whole file is skipped (quality.json ``files_failed[].reason``).
EMPTY_FILE = "empty (0 bytes)"
NOT_MCAP = "not an MCAP file"
UNREADABLE = "unreadable"
CONTRACT = "breaks the topic contract"  # wrong schema or encoding on a contract topic
BAD_EVENT = "malformed episode event"


@dataclass
class Counters:
    """The sample counters, as they stood before a file (restored when the file is skipped)."""

    frames_interpolated: int
    samples_dropped: dict[str, int]


@dataclass
class Quality:
    files_read: list[str] = field(default_factory=list)
    files_failed: list[dict[str, str]] = field(default_factory=list)
    damage: list[dict[str, Any]] = field(default_factory=list)
    episodes_kept: list[int] = field(default_factory=list)
    episodes_skipped: list[dict[str, Any]] = field(default_factory=list)
    frames_interpolated: int = 0
    samples_dropped: dict[str, int] = field(default_factory=lambda: {"nonfinite": 0, "duplicate_stamp": 0, "out_of_order": 0})
    renumbered: dict[str, Any] | None = None

    def skip(self, episode: int | None, file: str, reason: str) -> None:
        self.episodes_skipped.append({"episode": episode, "file": file, "reason": reason})

    def fail_file(self, file: str, reason: str, error: str) -> None:
        self.files_failed.append({"file": file, "error": error, "reason": reason})

    def counters(self) -> Counters:
        return Counters(self.frames_interpolated, dict(self.samples_dropped))

    def restore(self, counters: Counters) -> None:
        self.frames_interpolated = counters.frames_interpolated
        self.samples_dropped = dict(counters.samples_dropped)

    def files_failed_by_reason(self) -> dict[str, int]:
        return dict(sorted(Counter(f["reason"] for f in self.files_failed).items()))

    def report(self) -> dict[str, Any]:
        """The content of ``quality.json`` (the keys of earlier versions first, in their order)."""
        report: dict[str, Any] = {
            **{k: v for k, v in self.__dict__.items() if k != "renumbered"},
            "n_episodes_kept": len(self.episodes_kept),
            "n_episodes_skipped": len(self.episodes_skipped),
        }
        report["files_failed_by_reason"] = self.files_failed_by_reason()
        report["renumbered"] = self.renumbered
        return report


def _names(paths: list[str], limit: int = 3) -> str:
    shown = ", ".join(paths[:limit])
    return shown if len(paths) <= limit else f"{shown} and {len(paths) - limit} more"


def summary_lines(quality: Quality, out_dir: Path) -> list[str]:
    """One line on the files skipped (counts by reason), one on renumbering; none when there is nothing to say."""
    lines = []
    if quality.files_failed:
        n_files = len(quality.files_read) + len(quality.files_failed)
        counts = ", ".join(f"{n} {reason}" for reason, n in quality.files_failed_by_reason().items())
        lines.append(
            f"skipped {len(quality.files_failed)} of {n_files} files: {counts}; per-file errors in {Path(out_dir) / 'quality.json'}"
        )
    if quality.renumbered:
        r = quality.renumbered
        lines.append(
            f"renumbered {r['n_episodes']} episodes to 0..{r['n_episodes'] - 1}: {r['n_repeated_indices']} recorded "
            f"indices repeat in {len(r['recordings'])} recording(s) ({_names(r['recordings'])}); ordered by {r['order']}; "
            f"each episode's recorded (recording, index) is in {Path(out_dir) / 'meta' / 'info.json'}"
        )
    return lines
