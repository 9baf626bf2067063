"""Running git and DVC for a sweep: captured short commands, logged long ones.

Contract
--------
* :func:`run_captured` runs a short command (``git ls-remote``, ``dvc config
  --list``) and returns its stdout, or raises :class:`CommandError` with the
  command, exit status and the end of its output.
* :func:`run_logged` runs a long command (``dvc exp run``) with its output
  appended to a log file, in a process group of its own guarded by
  :mod:`pipeline.cluster.watchdog`: when the calling process dies (a Ray
  worker whose node was lost) or is interrupted (``ray.cancel``), the whole
  group goes with it, stage processes included. Returns the exit status.
* :func:`dvc_command` is ``python -m dvc`` of the running interpreter, so a
  node uses the DVC of the environment Ray runs in, not whatever is on PATH.
* :func:`log_tail` is the last lines of a log, for a failed experiment's report.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from pipeline.cluster.watchdog import kill_group, process_start_ticks

TAIL_LINES = 40


class CommandError(RuntimeError):
    """A command exited non-zero; the message has its output's end."""

    def __init__(self, cmd: Sequence[str], returncode: int, output: str):
        self.cmd = list(cmd)
        self.returncode = returncode
        self.output = output
        tail = "\n".join(output.strip().splitlines()[-TAIL_LINES:])
        super().__init__(f"`{shlex.join(self.cmd)}` exited {returncode}" + (f":\n{tail}" if tail else ""))


def dvc_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "dvc", *args]


def run_captured(
    cmd: Sequence[str], cwd: Path | None = None, env: Mapping[str, str] | None = None, timeout_s: float = 300.0
) -> str:
    try:
        proc = subprocess.run(
            list(cmd), cwd=cwd, env=dict(env) if env is not None else None, capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired as exc:
        raise CommandError(cmd, -1, f"timed out after {timeout_s:.0f} s") from exc
    except OSError as exc:
        raise CommandError(cmd, -1, str(exc)) from exc
    if proc.returncode != 0:
        raise CommandError(cmd, proc.returncode, proc.stdout + proc.stderr)
    return proc.stdout


def _start_watchdog(pgid: int) -> None:
    me = os.getpid()
    ticks = process_start_ticks(me)
    if ticks is None:  # no /proc (not Linux): the group is still killed on interrupt, below
        return
    cmd = [sys.executable, "-m", "pipeline.cluster.watchdog", str(me), str(ticks), str(pgid)]
    # The first process forks the real watchdog and exits; reaping it here is immediate.
    subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def run_logged(cmd: Sequence[str], cwd: Path, env: Mapping[str, str], log_path: Path) -> int:
    """Run ``cmd`` with its output appended to ``log_path``; the exit status."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "ab") as log:
        log.write(f"$ {shlex.join(list(cmd))}\n".encode())
        log.flush()
        proc = subprocess.Popen(
            list(cmd),
            cwd=cwd,
            env=dict(env),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            _start_watchdog(proc.pid)
            return proc.wait()
        except BaseException:
            # ray.cancel() (KeyboardInterrupt) or anything else: take the stages down too.
            kill_group(proc.pid)
            proc.wait()
            raise


def log_tail(path: Path, n_lines: int = TAIL_LINES) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n_lines:])
