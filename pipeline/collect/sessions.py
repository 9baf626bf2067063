"""The sessions of a collection (:mod:`pipeline.collect.collection`): their plan, and recording them in worker processes.

A session is an independent chain of episodes ``first``..``last`` recorded
from a fresh rig (:func:`plan_sessions`: contiguous ``np.array_split``
blocks). :func:`record_in_workers` records sessions in ``spawn``-ed worker
processes (a MuJoCo/OSMesa context must not be forked; each worker builds
its own rig): the workers take sessions from a queue and report every
finished episode through another, and the calling process, which owns
``collect.json``, handles each report as it arrives. A failing session (or
a worker that dies) stops the others after their current episode, so that
nothing finished is lost, and is one :class:`CollectError` naming the
material, session and episode; an interrupt of the calling process
terminates the workers at once (their unfinished files are ``.partial``).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import queue
import signal
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.core.errors import DataError

log = logging.getLogger("pipeline")

# record(job, report, stop): records one session's episodes, report(record) for each, until stop().
RecordSession = Callable[[Any, Callable[[Any], None], Callable[[], bool]], None]


@dataclass(frozen=True)
class Session:
    """One independent chain: episodes ``first``..``last`` (inclusive), recorded from a fresh rig."""

    index: int
    first: int
    last: int

    def as_dict(self) -> dict[str, int]:
        return {"session": self.index, "first_episode": self.first, "last_episode": self.last}


def plan_sessions(n_episodes: int, sessions: int) -> list[Session]:
    """The contiguous ``np.array_split`` blocks of 0..n-1; a session with no episode is left out."""
    out, first = [], 0
    for s, block in enumerate(np.array_split(np.arange(n_episodes), sessions)):
        if len(block):
            out.append(Session(s, first, first + len(block) - 1))
        first += len(block)
    return out


class CollectError(DataError):
    """A session failed: names the material, session and episode. Finished episodes stay in ``collect.json``."""


def failure_message(material: str, session: int, k: int, what: str) -> str:
    return f"collect {material}: session {session}, episode {k}: {what} (finished episodes are kept in collect.json; rerun to resume)"


def _session_worker(record: RecordSession, jobs: Any, messages: Any, stop: Any) -> None:
    """A worker process: records the sessions it takes from ``jobs`` (None: no more) until ``stop`` is set."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the whole group; the parent stops the workers
    pid = os.getpid()
    try:
        while not stop.is_set():
            job = jobs.get()
            if job is None:
                break
            messages.put(("begin", pid, job.session.index))
            try:
                record(job, lambda rec: messages.put(("episode", pid, rec)), stop.is_set)
            except CollectError as exc:
                messages.put(("error", pid, str(exc), traceback.format_exc()))
                break
    finally:
        messages.put(("exit", pid, None))


def record_in_workers(
    record: RecordSession, jobs: Sequence[Any], n_workers: int, material: str, on_record: Callable[[Any], None]
) -> None:
    """``record(job, report, stop)`` every job in ``n_workers`` spawned processes; ``on_record``
    runs here, for each episode record (``.episode``, ``.session``) as it finishes.

    A job has ``.session`` (a :class:`Session`) and ``.start`` (its first episode to record);
    ``record`` is a module-level function (the workers import it) that raises
    :class:`CollectError` on a failure.

    A failing session (or a worker that dies) stops the other workers after their current
    episode; their reports are taken before the :class:`CollectError` is raised. An interrupt
    here (Ctrl-C, SIGTERM) terminates the workers at once: their unfinished files are
    ``.partial`` and are recorded again on resume.
    """
    ctx = multiprocessing.get_context("spawn")
    job_queue, messages, stop = ctx.Queue(), ctx.Queue(), ctx.Event()
    for job in jobs:
        job_queue.put(job)
    for _ in range(n_workers):
        job_queue.put(None)
    procs = [ctx.Process(target=_session_worker, args=(record, job_queue, messages, stop), daemon=True) for _ in range(n_workers)]
    for proc in procs:
        proc.start()
    running: dict[int, int | None] = {proc.pid: None for proc in procs if proc.pid is not None}  # pid -> its session
    next_episode = {job.session.index: job.start for job in jobs}
    silent_dead: set[int] = set()
    failure: tuple[str, str | None] | None = None
    clean = False
    try:
        while running:
            try:
                kind, pid, payload, *rest = messages.get(timeout=0.5)
            except queue.Empty:
                # A worker that died without saying so (killed, crashed): give its last messages one more round.
                for proc in procs:
                    if proc.pid in running and proc.exitcode is not None:
                        if proc.pid in silent_dead:
                            s = running.pop(proc.pid)
                            what = f"the worker process died (exit code {proc.exitcode})"
                            if failure is None:
                                failure = (
                                    failure_message(material, s, next_episode[s], what)
                                    if s is not None
                                    else f"collect {material}: {what}",
                                    None,
                                )
                            stop.set()
                        else:
                            silent_dead.add(proc.pid)
                continue
            if kind == "begin":
                running[pid] = payload
            elif kind == "episode":
                next_episode[payload.session] = payload.episode + 1
                on_record(payload)
            elif kind == "error":
                if failure is None:
                    failure = (payload, rest[0])
                stop.set()
            elif kind == "exit":
                running.pop(pid, None)
        clean = True
    finally:
        stop.set()
        for proc in procs:
            if not clean:
                proc.terminate()
            proc.join()
        job_queue.cancel_join_thread()
        job_queue.close()
        messages.close()
    if failure is not None:
        error = CollectError(failure[0])
        if failure[1]:
            error.add_note(f"worker traceback:\n{failure[1]}")
            log.error("%s\n%s", failure[0], failure[1])
        raise error
    unfinished = [job.session for job in jobs if next_episode[job.session.index] <= job.session.last]
    if unfinished:
        s = unfinished[0]
        raise CollectError(
            failure_message(material, s.index, next_episode[s.index], "its worker stopped before the end of the session")
        )
