"""DVC stage ``evaluate_sim@<run>``: a trained policy on the paper's test protocol in
the MuJoCo sim, observing the ground-truth 18-point state (pipeline/evaluation/).

Writes the 20 Hz MCAP logs (``--log-dir``), the metrics JSON scored from them
(``--out``) and a Rerun recording (``--rrd``); ``--score-logs DIR`` scores
logs recorded elsewhere instead of running the sim. The shared arguments and
the MLflow recording are in ``pipeline/edges/evaluation_stage.py``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from pipeline.edges.cli import run_stage
from pipeline.edges.evaluation_stage import run_trained_stage


def main(argv: Sequence[str] | None = None) -> None:
    run_trained_stage("sim", __doc__, argv)


if __name__ == "__main__":
    sys.exit(run_stage(main))
