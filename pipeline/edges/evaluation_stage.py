"""The command-line and MLflow edge shared by the evaluation stages.

``evaluate_sim@<run>``, ``evaluate_robot@<run>`` and ``baseline@<material>``
differ only in the policy source they evaluate and in how they are recorded;
everything else is here, once:

* the arguments every evaluation takes (:func:`add_evaluation_args`);
* params.yaml read **once** (:meth:`pipeline.core.config.Params.read`) into
  :class:`~pipeline.evaluation.evaluate.EvaluationConfigs`, and the online
  tracker configured from the same object in robot mode;
* rolling out (:func:`~pipeline.evaluation.evaluate.evaluate_policy`) or,
  with ``--score-logs``, re-scoring (:func:`~pipeline.evaluation.evaluate.rescore_logs`),
  with the Rerun writer of :mod:`pipeline.edges.rerun_viz` passed in;
* MLflow (:func:`record_evaluation`): an own run in the study's experiment,
  and the key metrics onto the training run when there is one.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pipeline.core.config import Params, flatten
from pipeline.core.errors import DataError
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import make_parser
from pipeline.edges.rerun_viz import write_evaluation_rrd
from pipeline.evaluation.config import GOAL_SPLITS
from pipeline.evaluation.evaluate import EvaluationConfigs, EvaluationPaths, evaluate_policy, rescore_logs
from pipeline.evaluation.metrics import mlflow_metrics
from pipeline.evaluation.policies import PolicySource, read_model_info, train_info, train_run_id, trained_source
from pipeline.evaluation.rollout import load_online_tracker
from pipeline.train.runs import CONFIG_FILE, TABLE_RUNS_FILE, check_name


def add_evaluation_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tracked", type=Path, help="tracked folder whose split.test goals are the test shapes")
    parser.add_argument("--raw", type=Path, help="raw collection folder of those goals (recorded starts: from_source)")
    parser.add_argument("--out", type=Path, required=True, help="metrics JSON (reports/eval/<mode>/<run>.json)")
    parser.add_argument("--rrd", type=Path, help="Rerun recording (reports/rerun/<mode>/<run>.rrd)")
    parser.add_argument("--log-dir", type=Path, help="where the 20 Hz MCAP evaluation logs are written")
    parser.add_argument("--score-logs", type=Path, help="score the evaluation logs in this folder instead of running")
    parser.add_argument(
        "--goal-split",
        choices=GOAL_SPLITS,
        default="test",
        help="goals from split.test (reported) or split.train (for tuning only)",
    )


@dataclass(frozen=True)
class EvaluationRequest:
    """One stage invocation's inputs, read once."""

    params: Params
    cfgs: EvaluationConfigs
    paths: EvaluationPaths
    score_logs: bool
    goal_split: str

    @property
    def reported(self) -> bool:
        """Only test-goal results are a policy's evaluation; selection-goal ones (train or val) are for tuning."""
        return self.goal_split == "test"

    def run_name(self, name: str) -> str:
        return name if self.reported else f"{name}-{self.goal_split}-goals"

    def for_policy(self, policy: str) -> EvaluationRequest:
        """This request with ``{policy}`` in its output and log paths replaced by ``policy``."""

        def fill(path: Path | None) -> Path | None:
            return None if path is None else Path(str(path).replace(POLICY_FIELD, policy))

        p = self.paths
        paths = EvaluationPaths(p.tracked, fill(p.out_json), fill(p.rrd), fill(p.log_dir), p.raw)  # type: ignore[arg-type]
        return replace(self, paths=paths)


POLICY_FIELD = "{policy}"  # stands for the policy's name in the paths of a several-policy invocation


def parse_request(parser: argparse.ArgumentParser, args: argparse.Namespace) -> EvaluationRequest:
    log_dir = args.score_logs or args.log_dir
    if log_dir is None:
        parser.error("one of --log-dir or --score-logs is required")
    params = Params.read(args.params)
    paths = EvaluationPaths(args.tracked, args.out, args.rrd, log_dir, args.raw)
    return EvaluationRequest(params, EvaluationConfigs.from_params(params), paths, args.score_logs is not None, args.goal_split)


def evaluate_source(source: PolicySource, mode: str, request: EvaluationRequest) -> dict[str, Any]:
    """Roll the source out on the protocol (or re-score its logs) and write the outputs."""
    cfgs, paths = request.cfgs, request.paths
    if request.score_logs:
        return rescore_logs(paths, cfgs.logs, cfgs.evaluate, mode, source, write_evaluation_rrd)
    tracker = load_online_tracker(request.params, source.material, cfgs.sim.camera) if mode == "robot" else None
    return evaluate_policy(
        source, mode, paths, cfgs, tracker=tracker, write_rrd=write_evaluation_rrd, goal_split=request.goal_split
    )


def evaluated_name(run: str, material: str, info: Mapping[str, Any]) -> str:
    """An evaluated model's name from its trained values (as its training run's MLflow name), so an
    ``-S`` edit of α names the evaluation truthfully; the ``experiments`` key where the model's
    config.json lacks a value."""
    axes = [info.get(k) for k in ("ratio", "alpha", "seed")]
    numbers = [v for v in axes if isinstance(v, int | float) and not isinstance(v, bool)]
    if len(numbers) < len(axes):
        return run
    ratio, alpha, seed = numbers
    return mlflow_runs.run_values_name(material, ratio, alpha, int(seed), str(info.get("strategy") or "intra"))


def record_evaluation(
    metrics: Mapping[str, Any],
    stage: str,
    study: str,
    run_name: str,
    params: Mapping[str, Any],
    inputs: Sequence[Path | None],
    out_json: Path,
    train_run: str | None = None,
    run_key: str | None = None,
) -> None:
    """MLflow: an own run in the study's experiment, nested under the training run (one row
    per policy in the runs table), and the key metrics copied onto the training run (so the
    compare view lines up ratio or α against ``eval_sim/rmse_mean``)."""
    prefix = f"eval_{metrics['mode']}"
    scalars = mlflow_metrics(metrics, prefix)
    tags = {"mlflow.parentRunId": train_run} if train_run else {}
    if run_key:
        tags[mlflow_runs.RUN_KEY_TAG] = run_key
    with mlflow_runs.stage_run(stage, study, run_name, params, tags=tags, inputs=[p for p in inputs if p is not None]) as run:
        run.log_metrics(scalars)
        for i, v in enumerate(metrics.get("rmse_per_shape", [])):
            run.log_metrics({f"{prefix}/rmse_per_shape": v}, step=i)
        run.log_artifact(out_json)
    if train_run:
        mlflow_runs.log_metrics_to_run(train_run, scalars)


def summary_line(metrics: Mapping[str, Any]) -> str:
    m = metrics
    protocols = ", ".join(
        f"{name} {p['mean']:.4f}" for name, p in (m.get("protocols") or {}).items() if p.get("mean") is not None
    )
    if "rmse_mean" not in m:  # a from_source-only reference
        return f"{m['policy']} ({m['material']}, {m['mode']}): protocols (m): {protocols}; wall {m['wall_s']:.1f} s"
    rand = metrics["random"]
    random_mean = rand["rmse_mean"] if rand["rmse_mean"] is None else round(rand["rmse_mean"], 4)
    protocols = ", ".join(
        f"{name} {p['mean']:.4f}" for name, p in (m.get("protocols") or {}).items() if p.get("mean") is not None
    )
    return (
        f"{m['policy']} ({m['material']}, {m['mode']}): paper RMSE {m['rmse_mean']:.4f} ± {m['rmse_std']:.4f} m "
        f"[{m['rmse_min']:.4f}, {m['rmse_max']:.4f}], inversion {m['inversion_success']}; "
        f"{rand['n_sequences']} random: {random_mean} m; protocols (m): {protocols}; wall {m['wall_s']:.1f} s"
    )


def table_runs(group_dir: Path) -> list[str] | None:
    """The Table I runs of a train group (``<group>/table_runs.json``, selection.json's ``runs``); ``None``
    without the file."""
    path = Path(group_dir) / TABLE_RUNS_FILE
    if not path.is_file():
        return None
    try:
        runs = json.loads(path.read_text())["runs"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: no usable runs list ({exc})") from exc
    if not isinstance(runs, list) or not all(isinstance(r, str) for r in runs):
        raise DataError(f"{path}: runs must be a list of run names")
    return runs


def run_trained_stage(mode: str, description: str | None, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """``evaluate_<mode>@<run>``: a training run's policy on the protocol, scored and recorded."""
    parser = make_parser(description or "")
    parser.add_argument("--run", required=True, help="training run name (its model: processed/models/<group>/<run>)")
    parser.add_argument("--model", type=Path, required=True, help="model folder with policy_weights.npz and config.json")
    parser.add_argument("--material", help="override config.json's material")
    parser.add_argument("--study", help="MLflow experiment (default: config.json's study)")
    add_evaluation_args(parser)
    args = parser.parse_args(argv)
    request = parse_request(parser, args)
    info = read_model_info(args.model)
    if args.material is None and "material" not in info:
        where = args.model / CONFIG_FILE
        why = "has no run.material" if where.exists() else "not found"
        raise DataError(f"{where}: {why}, so the material is unknown; pass --material soft|elastic")
    key = "--material" if args.material is not None else f"{args.model / CONFIG_FILE}: run.material"
    material = request.cfgs.check_material(str(args.material or info["material"]), key)
    study = (
        check_name(args.study, "--study")
        if args.study
        else check_name(str(info.get("study") or "evaluation"), "config.json: run.study")
    )
    check_name(args.run, "--run")
    table = table_runs(args.model.parent)
    if table is not None and args.run not in table:  # a sweep point: the lighter evaluation (evaluate.sweep_*)
        request = replace(request, cfgs=replace(request.cfgs, evaluate=request.cfgs.evaluate.for_sweep()))
    metrics = evaluate_source(trained_source(args.run, args.model, material, info), mode, request)
    stage = f"evaluate_{mode}"
    mlflow_params = {
        "material": material,
        "run": args.run,
        "mode": mode,
        "goal_split": request.goal_split,
        **train_info(info),
        **flatten(request.cfgs.evaluate, "evaluate"),
    }
    values_name = evaluated_name(args.run, material, info)
    train_run = (
        (train_run_id(info) or mlflow_runs.find_run_id(study, args.run, stage="train", values_name=values_name))
        if request.reported
        else None
    )
    name = request.run_name(f"{stage}-{values_name}")
    record_evaluation(
        metrics, stage, study, name, mlflow_params, [args.model, request.paths.tracked], args.out, train_run, run_key=args.run
    )
    print(summary_line(metrics))
    return metrics
