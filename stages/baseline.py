"""DVC stage ``baseline@<material>``: Berenson's diminishing-rigidity shape servo
(pipeline/baseline.py) on the same test protocol, controller and limits as the
RL policies, in the sim (``--mode sim``, ground-truth state) or through the
camera + tracker loop (``--mode robot``).

Outputs as evaluate_sim/evaluate_robot: MCAP logs (``--log-dir``), metrics
JSON scored from them (``--out``, reports/eval/<mode>/baseline-<material>.json)
and a Rerun recording (``--rrd``); ``--score-logs DIR`` re-scores logs.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from pipeline.baseline import evaluate_baseline
from pipeline.evaluate import MODES, EvaluationPaths, add_evaluation_args
from pipeline.stage import make_parser, run_stage
from pipeline.viz import write_evaluation_rrd


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument("--mode", choices=MODES, default="sim")
    parser.add_argument("--study", default="baselines", help="MLflow experiment of the baseline runs")
    add_evaluation_args(parser)
    args = parser.parse_args(argv)
    log_dir = args.score_logs or args.log_dir
    if log_dir is None:
        parser.error("one of --log-dir or --score-logs is required")
    paths = EvaluationPaths(args.tracked, args.out, args.rrd, log_dir)
    m = evaluate_baseline(
        args.mode,
        args.params,
        args.material,
        paths,
        args.score_logs is not None,
        args.study,
        write_evaluation_rrd,
        goal_split=args.goal_split,
    )
    print(
        f"baseline-{args.material} ({args.mode}): paper RMSE {m['rmse_mean']:.4f} ± {m['rmse_std']:.4f} m "
        f"[{m['rmse_min']:.4f}, {m['rmse_max']:.4f}], inversion {m['inversion_success']}; wall {m['wall_s']:.1f} s"
    )


if __name__ == "__main__":
    sys.exit(run_stage(main))
