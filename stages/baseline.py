"""DVC stage ``baseline@<material>``: the policies that are not learned, on the same test
protocols, controller and limits as the RL policies, in the sim (``--mode sim``,
ground-truth state) or through the camera + tracker loop (``--mode robot``).

``--policy`` names one or several (comma-separated) of:

* ``baseline``: Berenson's diminishing-rigidity shape servo (pipeline/evaluation/servo.py),
  with the (k, gain) that ``stages/tune_baseline.py`` chose on training (or validation) goals when
  ``--selection reports/selection/<material>.json`` is given, else the
  ``baseline`` section's;
* ``do_nothing``: holds the start poses (the error a controller must remove);
* ``end_pose_replay``: commands the gripper poses that ended each goal's source
  episode, open loop (metrics ``reachability``: its per-goal RMSE against
  ``evaluate.reachable_tol_m``);
* ``replay``: the source episode's recorded commands from its recorded start
  (``from_source`` only; needs ``--raw``): reproduces the goal (the rig is
  deterministic);
* ``sim_planner``: plans every goal on copies of the live simulator
  (pipeline/evaluation/planner.py, the ``planner`` section): the upper
  reference for this command interface (sim mode only).

Every policy's actions pass the same command layer (pipeline/rig/command.py).

Outputs per policy, as evaluate_sim/evaluate_robot: MCAP logs (``--log-dir``),
metrics JSON scored from them (``--out``, reports/eval/<mode>/<policy>-<material>.json)
and a Rerun recording (``--rrd``); with several policies these paths contain
``{policy}``. ``--score-logs DIR`` re-scores logs. MLflow: a run
``<policy>-<material>-<mode>`` in the ``--study`` experiment.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from pipeline.core.config import ConfigError, flatten
from pipeline.edges.cli import make_parser, run_stage
from pipeline.edges.evaluation_stage import (
    POLICY_FIELD,
    EvaluationRequest,
    add_evaluation_args,
    evaluate_source,
    parse_request,
    record_evaluation,
    summary_line,
)
from pipeline.evaluation.config import MODES
from pipeline.evaluation.policies import BASELINE, NON_LEARNED, PLANNER, PolicySource, baseline_source, reference_source
from pipeline.evaluation.servo import BaselineConfig
from pipeline.evaluation.tuning import apply_selection, read_selection
from pipeline.train.runs import check_name


def parse_policies(text: str, request: EvaluationRequest) -> list[str]:
    """The ``--policy`` list, checked; several need ``{policy}`` in the output paths."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if n not in NON_LEARNED:
            raise ConfigError(f"--policy: unknown policy {n!r} (known: {', '.join(NON_LEARNED)})")
    if not names or len(set(names)) != len(names):
        raise ConfigError(f"--policy: must name each policy once, got {text!r}")
    p = request.paths
    if len(names) > 1:
        for flag, path in (("--out", p.out_json), ("--rrd", p.rrd), ("--log-dir/--score-logs", p.log_dir)):
            if path is not None and POLICY_FIELD not in str(path):
                raise ConfigError(f"{flag}: with several policies the path must contain {POLICY_FIELD}, got {path}")
    return names


def make_source(
    name: str, cfg: BaselineConfig, request: EvaluationRequest, material: str, selection: Mapping[str, Any] | None
) -> PolicySource:
    """The baseline (its metrics record the selection it runs with) or a reference policy."""
    if name == PLANNER:
        from pipeline.evaluation.planner import planner_source

        return planner_source(request.params, request.cfgs, material)
    if name != BASELINE:
        return reference_source(name, material, request.cfgs.evaluate.policy_rate_hz)
    source = baseline_source(cfg, request.cfgs.evaluate.policy_rate_hz, material)
    if selection is None:
        return source
    chosen = {k: selection["selected"][k] for k in ("k_per_m", "gain", "selection_rmse_m")}
    goals = {k: selection.get(k) for k in ("goal_split", "selection_episodes")}  # the goals it was tuned on
    return replace(source, info={**source.info, "selection": {**chosen, **goals}})


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument("--mode", choices=MODES, default="sim")
    parser.add_argument("--policy", default=BASELINE, help=f"comma-separated, of {', '.join(NON_LEARNED)}")
    parser.add_argument("--selection", type=Path, help="reports/selection/<material>.json: the baseline's tuned (k, gain)")
    parser.add_argument("--study", default="baselines", help="MLflow experiment of the baseline runs")
    add_evaluation_args(parser)
    args = parser.parse_args(argv)
    check_name(args.study, "--study")
    request = parse_request(parser, args)
    material = request.cfgs.check_material(args.material, "--material")
    policies = parse_policies(args.policy, request)
    cfg = request.params.section(BaselineConfig, "baseline")
    selection = read_selection(args.selection, material) if args.selection is not None else None
    if selection is not None:
        cfg = apply_selection(cfg, selection)
    for name in policies:
        req = request.for_policy(name)
        source = make_source(name, cfg, req, material, selection)
        metrics = evaluate_source(source, args.mode, req)
        mlflow_params = {
            "material": material,
            "mode": args.mode,
            "policy": name,
            "goal_split": req.goal_split,
            **(flatten(cfg, "baseline") if name == BASELINE else {}),
            **({"baseline.selection": str(args.selection)} if name == BASELINE and selection is not None else {}),
            **flatten(req.cfgs.evaluate, "evaluate"),
        }
        inputs = [req.paths.tracked, args.selection if name == BASELINE else None]
        run_name = req.run_name(f"{source.name}-{args.mode}")
        record_evaluation(metrics, f"baseline_{args.mode}", args.study, run_name, mlflow_params, inputs, req.paths.out_json)
        print(summary_line(metrics))


if __name__ == "__main__":
    sys.exit(run_stage(main))
