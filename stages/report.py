"""DVC stage ``report``: Table I, Fig. 5, Fig. 6, tracking error, training curves, an
HTML page and ``headline.json`` (the pipeline's one DVC metric), regenerated from the
stages' metric files (pipeline/report/).

``python -m stages.report --params params.yaml --eval reports/eval --tracking processed
--models processed/models --out reports``

Reads ``<eval>/<mode>/<run>.json`` (every ``experiments`` run,
``baseline-<material>``, ``do_nothing-<material>``, ``end_pose_replay-<material>``),
``<tracking>/<material>/tracking_metrics.json``,
``<models>/<group>/<run>/metrics.json`` and ``losses.csv``, and each train
group's ``<models>/<group>/selection.json``: the runs and α ``train@<group>``
chose on selection goals, which Table I pools (``report.rl_groups``). Files DVC
tracks, nothing else; the report chooses no α itself. A missing or broken
input shows as "missing"; the
stage fails (exit 2) only when none is usable. Records its own MLflow run
(experiment ``report.experiment``) with the HTML, figures and tables as
artifacts.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.config import Params, flatten
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import make_parser, run_stage
from pipeline.report import (
    FIGURE_FILES,
    TRACKING_FILE,
    InputPaths,
    Provenance,
    check_reportable,
    collect_inputs,
    load_report_params,
    table1,
    table1_metrics,
    write_report,
)
from pipeline.report.table1 import METHODS, ci_text, selection_text


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--eval", type=Path, required=True, help="evaluation metrics folder (reports/eval)")
    parser.add_argument("--tracking", type=Path, required=True, help="folder of <material>/tracking_metrics.json (processed)")
    parser.add_argument("--models", type=Path, required=True, help="trained models folder (processed/models)")
    parser.add_argument("--out", type=Path, required=True, help="report folder (reports)")
    args = parser.parse_args(argv)
    params = load_report_params(Params.read(args.params))
    cfg = params.report
    paths = InputPaths(args.eval, args.tracking, args.models)
    data = collect_inputs(params, paths)
    check_reportable(data)

    sha, dirty = mlflow_runs.git_commit()
    mlflow_params = {**flatten(cfg, "report"), "mode": cfg.mode, "n_experiments": len(params.experiments)}
    inputs = [args.eval / cfg.mode, args.models, *(args.tracking / m / TRACKING_FILE for m in params.materials)]
    with mlflow_runs.stage_run(
        "report", cfg.experiment, f"report-{cfg.mode}", mlflow_params, inputs=[p for p in inputs if p.exists()]
    ) as run:
        prov = Provenance(sha, dirty, str(args.params))
        table = table1(data)
        written = write_report(data, args.out, prov, table)
        missing = data.missing()
        run.log_metrics({**table1_metrics(table), "report/n_missing": len(missing), "report/n_usable": data.n_usable()})
        run.set_tags({"report.missing": "; ".join(f"{what}: {m.reason}" for what, m in missing)[:5000] or None})
        for path in written:
            run.log_artifact(path, "plots" if path.name == "plots" else None)

    print(f"{args.out / 'index.html'}: report of {data.n_usable()} inputs ({len(missing)} missing)")
    for material, e in table.items():
        sel = e["rl_selection"]
        print(f"  Table I {material} (RL: {', '.join(sel['runs']) or 'none'}; {selection_text(sel)}):")
        for protocol, diff in e["rl_minus_baseline"].items():
            cells = ", ".join(f"{m} {ci_text(e[m][protocol], 4)}" for m in METHODS)
            print(f"    {protocol}: {cells}; RL - baseline {ci_text(diff, 4)} m")
    for what, m in missing:
        print(f"  missing {what}: {m}", file=sys.stderr)
    print(f"  figures: {', '.join(FIGURE_FILES)}")


if __name__ == "__main__":
    sys.exit(run_stage(main))
