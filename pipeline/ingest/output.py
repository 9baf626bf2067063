"""Ingest's output folder: built aside, swapped in whole, never half-written.

Output (``OUT``, dvc.yaml's ``processed/<material>``): ``episodes/``,
``meta/`` and ``quality.json``. The same folder holds the track stage's
``tracked/`` and ``tracking_metrics.json`` (and DVC's ``.gitignore``), which
ingest leaves alone.

Staging (:func:`staged_output`, :func:`pipeline.core.files.staged_outputs`):
every output is written into a hidden ``OUT/.ingest-staging.*`` folder
(inside OUT, so the final renames never cross a mount) and swapped in only
when the whole run succeeded, leaving the other stage's outputs in OUT alone.
A failed run leaves the old outputs as they were, consistent with each
other. The swap moves ``meta/`` out first and back in last, so
``meta/info.json`` is the commit record: a SIGKILL between the renames leaves
OUT without an ``info.json`` (which every reader reports), never new episodes
under the old ``info.json``, and the next run puts the old outputs back
before anything else (a rerun that fails then leaves them, not nothing). A
live run holds a lock on its staging folder, so a concurrent run never
touches it.

Episode identity (:func:`assign_indices`): recorded indices are kept when they
are unique (so a good data set ingests byte-identically to earlier versions);
when they repeat (two recordings, both starting at episode 0), all episodes are
renumbered 0..n-1 in order of start stamp, then source file, then recorded
index. The held-out test split is always the last ``ingest.n_test_episodes``
in that order, and the validation split (``ingest.n_val_episodes``, when set)
the episodes just before them (:func:`split_episodes`).
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from pipeline.core.config import ConfigError
from pipeline.core.errors import DataError
from pipeline.core.files import staged_outputs, writing
from pipeline.dataset.episodes import RAW_EPISODE_SCHEMA, episode_path, read_table, write_table

if TYPE_CHECKING:
    from pipeline.ingest.config import IngestConfig

STAGING_PREFIX = ".ingest-staging."
# Out first in this order, back in the reverse order: meta/info.json is the commit record.
OUTPUTS = ("meta", "episodes", "quality.json")
RENUMBER_ORDER = "start stamp, then source file, then recorded index"


def check_out_dir(out: Path) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: the output folder is an existing file")
    return out


@contextmanager
def staged_output(out: Path) -> Iterator[Path]:
    """A staging folder for ``episodes/``, ``meta/`` and ``quality.json``; swapped into ``out`` if the block succeeds
    (:func:`pipeline.core.files.staged_outputs`: a killed run's swap is settled by the next run)."""
    out = check_out_dir(out)
    created = not out.exists()
    with writing(out):
        out.mkdir(parents=True, exist_ok=True)
        for tmp in out.glob(".quality.json.*.tmp*"):  # temporaries of earlier versions
            tmp.unlink(missing_ok=True)
    swapped = False
    try:
        with staged_outputs(out, OUTPUTS, STAGING_PREFIX) as staging:
            yield staging
        swapped = True
    finally:
        if created and not swapped and not any(out.iterdir()):
            out.rmdir()  # a failed first run leaves no empty output folder behind


@dataclass(frozen=True)
class KeptEpisode:
    """An episode that passed alignment, written to ``pending`` until its final index is known."""

    source_index: int  # as recorded
    recording: str
    session: int  # the chain it belongs to (pipeline.rawlog.contract: the start event's "session")
    source_file: str
    start_ns: int
    end_ns: int
    length: int
    mode: str | None
    pending: Path

    def meta(self, index: int) -> dict[str, Any]:
        """Its entry in ``meta/info.json``."""
        return {
            "episode_index": index,
            "length": self.length,
            "duration_s": (self.end_ns - self.start_ns) / 1e9,
            "mode": self.mode,
            "source_file": self.source_file,
            "recording": self.recording,
            "session": self.session,
            "source_index": self.source_index,
            "start_stamp_ns": self.start_ns,
        }


def assign_indices(kept: list[KeptEpisode]) -> tuple[list[tuple[int, KeptEpisode]], dict[str, Any] | None]:
    """Final ``(index, episode)`` pairs in index order, and the renumbering record (``None`` if indices were kept)."""
    counts = Counter(e.source_index for e in kept)
    repeated = {i for i, n in counts.items() if n > 1}
    if not repeated:
        return sorted(((e.source_index, e) for e in kept), key=lambda p: p[0]), None
    ordered = sorted(kept, key=lambda e: (e.start_ns, e.source_file, e.source_index))
    recordings = list(dict.fromkeys(e.recording for e in ordered if e.source_index in repeated))  # in the new order
    record = {
        "reason": "recorded episode indices repeat (an episode is identified by its recording and recorded index)",
        "n_episodes": len(kept),
        "n_repeated_indices": len(repeated),
        "recordings": recordings,
        "order": RENUMBER_ORDER,
    }
    return list(enumerate(ordered)), record


def place_episodes(indexed: list[tuple[int, KeptEpisode]], episodes_dir: Path) -> None:
    """Move each pending episode to its final name, rewriting its ``episode_index`` column if it changed."""
    with writing(episodes_dir):
        episodes_dir.mkdir(parents=True, exist_ok=True)
    column = RAW_EPISODE_SCHEMA.get_field_index("episode_index")
    for index, ep in indexed:
        target = episode_path(episodes_dir, index)
        if index == ep.source_index:
            with writing(target):
                os.replace(ep.pending, target)
            continue
        table = read_table(ep.pending, RAW_EPISODE_SCHEMA)
        ids = pa.array(np.full(table.num_rows, index, dtype=np.int64))
        write_table(target, table.set_column(column, RAW_EPISODE_SCHEMA.field(column), ids), RAW_EPISODE_SCHEMA)
        ep.pending.unlink()


def split_episodes(ids: list[int], cfg: IngestConfig) -> dict[str, list[int]]:
    """The last ``n_test_episodes`` are the held-out test pool and the ``n_val_episodes`` before them the
    validation pool (listed only when there is one, so a split without it is what it always was); refuse
    fewer than ``min_train_episodes`` left to train on."""
    n_train = len(ids) - cfg.n_test_episodes - cfg.n_val_episodes
    if n_train < cfg.min_train_episodes:
        taken = f"ingest.n_test_episodes={cfg.n_test_episodes}" + (
            f" and ingest.n_val_episodes={cfg.n_val_episodes} leave" if cfg.n_val_episodes else " leaves"
        )
        raise ConfigError(
            f"{taken} {max(n_train, 0)} of the {len(ids)} usable episodes for training, fewer than "
            f"ingest.min_train_episodes={cfg.min_train_episodes}; lower one of them or record more episodes"
        )
    split = {"train": ids[:n_train]}
    if cfg.n_val_episodes:
        split["val"] = ids[n_train : n_train + cfg.n_val_episodes]
    return {**split, "test": ids[n_train + cfg.n_val_episodes :]}
