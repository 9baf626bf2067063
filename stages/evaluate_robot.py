"""DVC stage ``evaluate_robot@<run>``: the full Fig. 2 loop for a trained policy: camera ->
online tracking (pipeline.tracking) -> policy -> trajectory generator ->
controller -> robot. The robot is the simulated rig (pipeline.rig.robot.SimRig), the
default implementation of the robot protocol (pipeline/evaluation/rollout.py).

Writes the 20 Hz MCAP logs (``--log-dir``), the metrics JSON scored from them
(``--out``) and a Rerun recording (``--rrd``); ``--score-logs DIR`` scores
logs recorded elsewhere instead of running the robot. The shared arguments
and the MLflow recording are in ``pipeline/edges/evaluation_stage.py``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from pipeline.edges.cli import run_stage
from pipeline.edges.evaluation_stage import run_trained_stage


def main(argv: Sequence[str] | None = None) -> None:
    run_trained_stage("robot", __doc__, argv)


if __name__ == "__main__":
    sys.exit(run_stage(main))
