"""Shared plumbing for the thin scripts in ``stages/``.

Each stage script parses its paths from the command line (``dvc.yaml`` names
them), loads its typed sections of ``params.yaml`` *before* any work, and
reports a :class:`~pipeline.config.ConfigError` or a data error as one
``error: ...`` line with exit status 2.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline.config import ConfigError

log = logging.getLogger("pipeline")


class DataError(ValueError):
    """Input data is missing, corrupt or violates the contract (names the file/topic/key)."""


def make_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="params file")
    return parser


def _sigterm_to_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def run_stage(main: Callable[[Sequence[str] | None], Any], argv: Sequence[str] | None = None) -> int:
    """Run a stage ``main`` with uniform error reporting and SIGTERM handling."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    signal.signal(signal.SIGTERM, _sigterm_to_interrupt)
    try:
        main(argv)
    except (ConfigError, DataError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished outputs are kept; rerun to resume", file=sys.stderr)
        return 130
    return 0
