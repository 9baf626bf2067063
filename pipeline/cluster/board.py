"""Where a sweep's tasks say how far they are, and how the driver shows it.

Contract
--------
* :class:`ProgressBoard` is plain Python that the driver runs as a Ray actor
  (0 CPUs, pinned to the driver's node): a task calls ``start(name,
  node_id)`` when an attempt begins (the return value is the attempt number:
  the board is what counts retries) and ``update(name, state)`` at each
  step; the driver polls ``snapshot()``. A task that cannot reach the board
  carries on: progress is never worth failing an experiment for.
* :class:`ProgressView` shows a snapshot: one tqdm bar per experiment with
  its step, node and attempt when stdout is a terminal; otherwise one plain
  line per change (``sweep: <name>: run on node 1a2b3c4d (attempt 2)``), so
  CI logs and pipes stay readable.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, TextIO

# The task's steps in order (pipeline.cluster.task), then the two ends.
STEPS = ("queued", "clone", "check", "pull", "run", "push", "mlflow", "done")
FINAL = ("done", "failed")


@dataclass(frozen=True)
class Status:
    state: str = "queued"
    node_id: str | None = None
    attempt: int = 0
    since: float = 0.0  # time.time() of the last change

    def describe(self) -> str:
        node = f" on node {self.node_id[:8]}" if self.node_id else ""
        tries = f" (attempt {self.attempt})" if self.attempt > 1 else ""
        return f"{self.state}{node}{tries}"


class ProgressBoard:
    """State of every experiment of one sweep (run as a Ray actor by the driver)."""

    def __init__(self, names: Sequence[str]):
        self._status = {name: Status(since=time.time()) for name in names}

    def start(self, name: str, node_id: str) -> int:
        attempt = self._status.get(name, Status()).attempt + 1
        self._status[name] = Status("clone", node_id, attempt, time.time())
        return attempt

    def update(self, name: str, state: str) -> None:
        self._status[name] = replace(self._status.get(name, Status()), state=state, since=time.time())

    def snapshot(self) -> dict[str, Status]:
        return dict(self._status)


class ProgressView:
    """One tqdm bar per experiment on a terminal, else a line per change."""

    def __init__(self, names: Sequence[str], out: TextIO | None = None, interactive: bool | None = None):
        self._out = out or sys.stdout
        self._interactive = self._out.isatty() if interactive is None else interactive
        self._shown: dict[str, str] = {}
        self._bars: dict[str, Any] = {}
        self._width = 0
        if self._interactive:
            from tqdm import tqdm

            self._width = max(len(n) for n in names) if names else 0
            for i, name in enumerate(names):
                self._bars[name] = tqdm(total=len(STEPS) - 1, desc=name, position=i, leave=True, bar_format="{bar:16} {desc}")

    def show(self, statuses: Mapping[str, Status]) -> None:
        for name, status in statuses.items():
            text = status.describe()
            if self._shown.get(name) == text:
                continue
            self._shown[name] = text
            bar = self._bars.get(name)
            if bar is not None:
                bar.n = STEPS.index(status.state) if status.state in STEPS else bar.n
                bar.set_description_str(f"{name.ljust(self._width)}  {text}")
            elif not self._interactive:
                print(f"sweep: {name}: {text}", file=self._out, flush=True)

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()
