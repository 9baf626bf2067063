"""Shared plumbing for the thin scripts in ``stages/``.

Each stage script parses its paths from the command line (``dvc.yaml`` names
them), loads its typed sections of ``params.yaml`` *before* any work, and
reports a :class:`~pipeline.core.config.ConfigError`, a data error or an
environment problem (a read-only folder, a path that is a file, a missing
file: any ``OSError``) as one ``error: ...`` line naming the key or path,
with exit status 2. ``--debug`` (or ``PIPELINE_DEBUG=1``) lets the traceback
through instead.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline.core.config import ConfigError
from pipeline.core.errors import DataError

log = logging.getLogger("pipeline")


def make_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="params file")
    add_debug_flag(parser)
    return parser


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--debug", action="store_true", help="show the Python traceback of an error")


def _debug(argv: Sequence[str] | None) -> bool:
    args = sys.argv[1:] if argv is None else list(argv)
    return "--debug" in args or os.environ.get("PIPELINE_DEBUG", "") not in ("", "0")


def describe_os_error(exc: OSError) -> str:
    """``<path>: <reason>`` for an OSError, naming both paths of a failed rename."""
    reason = exc.strerror or str(exc)
    if exc.filename is not None and exc.filename2 is not None:
        return f"{exc.filename} -> {exc.filename2}: {reason}"
    if exc.filename is not None:
        return f"{exc.filename}: {reason}"
    return reason


_signalled: list[int] = []


def _sigterm_to_interrupt(signum: int, frame: Any) -> None:
    # Remember the signal: raised inside a ctypes call (MuJoCo, OpenGL) the
    # KeyboardInterrupt comes back as ctypes.ArgumentError, and a stage's own
    # error wrapping would report a failure instead of an interrupt.
    _signalled.append(signum)
    raise KeyboardInterrupt(f"signal {signum}")


def _interrupted() -> int:
    print("interrupted: finished outputs are kept; rerun to resume", file=sys.stderr)
    return 130


def run_stage(main: Callable[[Sequence[str] | None], Any], argv: Sequence[str] | None = None) -> int:
    """Run a stage ``main`` with uniform error reporting and SIGTERM handling."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    signal.signal(signal.SIGTERM, _sigterm_to_interrupt)
    _signalled.clear()
    try:
        main(argv)
    except KeyboardInterrupt:
        return _interrupted()
    except (ConfigError, DataError, OSError) as exc:
        if _signalled:
            return _interrupted()
        if _debug(argv):
            raise
        text = describe_os_error(exc) if isinstance(exc, OSError) else str(exc)
        print(f"error: {text}", file=sys.stderr)
        return 2
    except Exception:
        if _signalled:
            return _interrupted()
        raise
    return 0
