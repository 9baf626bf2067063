"""Kill a command's process group when the process that started it dies.

``python -m pipeline.cluster.watchdog <pid> <start_ticks> <pgid>`` detaches
at once (it forks and the first process exits, so the caller can reap it),
then polls every :data:`POLL_S`: when process ``pid`` (started at
``start_ticks``, field 22 of ``/proc/<pid>/stat``, so a recycled pid does not
count as alive) is gone, it sends SIGTERM to process group ``pgid``, and
SIGKILL after :data:`GRACE_S`; when the group is empty it exits.

Why: a Ray worker whose raylet is killed exits without running any cleanup,
and Ray then kills only the worker's direct children. The grandchildren a
sweep experiment runs (``dvc exp run`` -> ``python -m stages.train``) would
go on training and logging to MLflow next to the retry. Being detached, the
watchdog is nobody's child and outlives both.

Standard library only: it starts in well under a second on every node.
"""

from __future__ import annotations

import os
import signal
import sys
import time

POLL_S = 0.5
GRACE_S = 5.0


def process_start_ticks(pid: int) -> int | None:
    """Start time of ``pid`` in clock ticks since boot, or ``None`` when it is gone (or a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rpartition(")")[2].split()
    except OSError:
        return None
    return None if fields[0] in ("Z", "X") else int(fields[19])


def alive(pid: int, start_ticks: int) -> bool:
    return process_start_ticks(pid) == start_ticks


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def kill_group(pgid: int, grace_s: float = GRACE_S) -> None:
    """SIGTERM the group, SIGKILL whatever is left after ``grace_s``."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 0.0)):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and group_alive(pgid):
            time.sleep(0.1)


def watch(pid: int, start_ticks: int, pgid: int) -> None:
    while group_alive(pgid):
        if not alive(pid, start_ticks):
            kill_group(pgid)
            return
        time.sleep(POLL_S)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    pid, start_ticks, pgid = (int(a) for a in args)
    if os.fork() > 0:
        os._exit(0)  # the caller reaps this one; the child below is an orphan nobody sweeps
    watch(pid, start_ticks, pgid)
    return 0


if __name__ == "__main__":
    sys.exit(main())
