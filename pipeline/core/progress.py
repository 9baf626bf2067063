"""Progress bars for long stages, shown only to a person at a terminal.

:func:`progress_bar` is tqdm when stdout is a terminal and a no-op bar
otherwise (DVC's logs, CI, a pipe), so ``dvc repro`` output stays clean.
``PIPELINE_PROGRESS=1`` / ``0`` forces it on or off. tqdm draws on stderr;
the decision follows stdout because that is what DVC and CI capture.
"""

from __future__ import annotations

import os
import sys
from typing import Any


class NullBar:
    """The interface of a tqdm bar that the stages use, doing nothing."""

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> NullBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress_enabled() -> bool:
    forced = os.environ.get("PIPELINE_PROGRESS")
    if forced is not None and forced != "":
        return forced not in ("0", "false", "no")
    return sys.stdout.isatty()


def progress_bar(total: int | None, desc: str, unit: str = "it", initial: int = 0, enabled: bool | None = None) -> Any:
    """A tqdm bar (steps, rate, ETA) when enabled, else a :class:`NullBar`."""
    if not (progress_enabled() if enabled is None else enabled):
        return NullBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, mininterval=0.5)
