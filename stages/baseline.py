"""DVC stage ``baseline@<material>``: Berenson's diminishing-rigidity shape servo
(pipeline/baseline.py) on the same test protocol, controller and limits as the
RL policies, in the sim (``--mode sim``, ground-truth state) or through the
camera + tracker loop (``--mode robot``).

Outputs as evaluate_sim/evaluate_robot: MCAP logs (``--log-dir``), metrics
JSON scored from them (``--out``, reports/eval/<mode>/baseline-<material>.json)
and a Rerun recording (``--rrd``); ``--score-logs DIR`` re-scores logs.
MLflow: a run ``baseline-<material>-<mode>`` in the ``--study`` experiment.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from pipeline.baseline import BaselineConfig
from pipeline.config import flatten
from pipeline.evaluation.config import MODES
from pipeline.evaluation.policies import baseline_source
from pipeline.runs import check_name
from pipeline.stage import make_parser, run_stage
from stages._evaluation import add_evaluation_args, evaluate_source, parse_request, record_evaluation, summary_line


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument("--mode", choices=MODES, default="sim")
    parser.add_argument("--study", default="baselines", help="MLflow experiment of the baseline runs")
    add_evaluation_args(parser)
    args = parser.parse_args(argv)
    check_name(args.study, "--study")
    request = parse_request(parser, args)
    cfg = request.params.section(BaselineConfig, "baseline")
    material = request.cfgs.check_material(args.material, "--material")
    source = baseline_source(cfg, request.cfgs.rig.workspace, request.cfgs.evaluate.policy_rate_hz, material)
    metrics = evaluate_source(source, args.mode, request)
    mlflow_params = {
        "material": material,
        "mode": args.mode,
        "goal_split": request.goal_split,
        **flatten(cfg, "baseline"),
        **flatten(request.cfgs.evaluate, "evaluate"),
    }
    name = request.run_name(f"{source.name}-{args.mode}")
    record_evaluation(metrics, f"baseline_{args.mode}", args.study, name, mlflow_params, [request.paths.tracked], args.out)
    print(summary_line(metrics))


if __name__ == "__main__":
    sys.exit(run_stage(main))
