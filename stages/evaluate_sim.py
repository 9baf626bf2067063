"""DVC stage ``evaluate_sim@<run>``: a trained policy on the paper's test protocol in
the MuJoCo sim, observing the ground-truth 18-point state (pipeline/evaluate.py).

Writes the 20 Hz MCAP logs (``--log-dir``), the metrics JSON scored from them
(``--out``) and a Rerun recording (``--rrd``); ``--score-logs DIR`` scores
logs recorded elsewhere instead of running the sim.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.evaluate import EvaluationPaths, add_evaluation_args, evaluate_trained_run
from pipeline.stage import make_parser, run_stage
from pipeline.viz import write_evaluation_rrd

MODE = "sim"


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--run", required=True, help="training run name (processed/models/<run>)")
    parser.add_argument("--model", type=Path, required=True, help="model folder with policy.pt and config.json")
    parser.add_argument("--material", help="override config.json's material")
    parser.add_argument("--study", help="MLflow experiment (default: config.json's study)")
    add_evaluation_args(parser)
    args = parser.parse_args(argv)
    log_dir = args.score_logs or args.log_dir
    if log_dir is None:
        parser.error("one of --log-dir or --score-logs is required")
    paths = EvaluationPaths(args.tracked, args.out, args.rrd, log_dir)
    m = evaluate_trained_run(
        MODE,
        args.params,
        args.run,
        args.model,
        paths,
        args.score_logs is not None,
        args.material,
        args.study,
        write_evaluation_rrd,
        goal_split=args.goal_split,
    )
    rand = m["random"]
    print(
        f"{args.run} ({m['material']}, {MODE}): paper RMSE {m['rmse_mean']:.4f} ± {m['rmse_std']:.4f} m "
        f"[{m['rmse_min']:.4f}, {m['rmse_max']:.4f}], inversion {m['inversion_success']}; "
        f"{rand['n_sequences']} random: {rand['rmse_mean'] if rand['rmse_mean'] is None else round(rand['rmse_mean'], 4)} m; "
        f"wall {m['wall_s']:.1f} s"
    )


if __name__ == "__main__":
    sys.exit(run_stage(main))
