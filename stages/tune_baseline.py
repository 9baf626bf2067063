"""DVC stage ``tune_baseline@<material>``: tune the baseline's k (per metre) and gain
on selection goals (pipeline/evaluation/tuning.py): the VALIDATION goals where
``ingest.n_val_episodes`` made a validation split, else the TRAINING goals; never a test goal.

``python -m stages.tune_baseline --material soft --tracked processed/soft/tracked
--out reports/selection/soft.json``

Evaluates every point of the ``baseline.tuning`` grid in the sim on the
tracked folder's ``split.train`` (or ``split.val``) goals with ``evaluate.selection_protocols``
and writes the grid, every point's selection-goal RMSE and the choice (lowest
mean RMSE) to ``--out``. ``stages/baseline.py --selection <out>`` then
evaluates the chosen (k, gain) on the test goals. The grid points' logs are
temporary unless ``--log-dir`` keeps them. MLflow: a run
``select-baseline-<material>`` in the ``--study`` experiment.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.config import Params, flatten
from pipeline.core.files import atomic_write_json
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import make_parser, run_stage
from pipeline.evaluation.evaluate import EvaluationConfigs
from pipeline.evaluation.servo import BaselineConfig
from pipeline.evaluation.tuning import point_name, tune_baseline
from pipeline.train.runs import check_name


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument(
        "--tracked",
        type=Path,
        required=True,
        help="tracked folder; only its selection goals are read (split.val where it has one, else split.train)",
    )
    parser.add_argument("--out", type=Path, required=True, help="selection JSON (reports/selection/<material>.json)")
    parser.add_argument("--log-dir", type=Path, help="keep each grid point's logs and metrics here (default: temporary)")
    parser.add_argument("--study", default="baselines", help="MLflow experiment of the selection run")
    args = parser.parse_args(argv)
    check_name(args.study, "--study")
    params = Params.read(args.params)
    cfgs = EvaluationConfigs.from_params(params)
    material = cfgs.check_material(args.material, "--material")
    cfg = params.section(BaselineConfig, "baseline")
    log = logging.getLogger("stages.tune_baseline")
    selection = tune_baseline(cfg, material, args.tracked, cfgs, args.log_dir, progress=log.info)
    atomic_write_json(args.out, selection)
    chosen = selection["selected"]
    mlflow_params = {"material": material, **flatten(cfg.tuning, "baseline.tuning"), **flatten(cfgs.evaluate, "evaluate")}
    scalars = {f"select/{point_name(p['k_per_m'], p['gain'])}_rmse": p["selection_rmse_m"] for p in selection["points"]}
    scalars |= {"select/k_per_m": chosen["k_per_m"], "select/gain": chosen["gain"], "select/rmse": chosen["selection_rmse_m"]}
    with mlflow_runs.stage_run("select", args.study, f"select-baseline-{material}", mlflow_params, inputs=[args.tracked]) as run:
        run.log_metrics(scalars)
        run.log_artifact(args.out)
    print(
        f"baseline-{material}: k = {chosen['k_per_m']:g} /m, gain = {chosen['gain']:g} "
        f"({selection['goal_split']}-goal RMSE {chosen['selection_rmse_m']:.4f} m over {len(selection['points'])} grid points)"
    )


if __name__ == "__main__":
    sys.exit(run_stage(main))
