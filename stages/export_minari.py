"""DVC stage ``export_minari@<material>``: Table I's dataset and the test episodes -> Minari datasets.

``python -m stages.export_minari --material soft --dataset processed/datasets/soft-8
--tracked processed/soft/tracked --out processed/minari/soft``

Writes ``--dataset`` (the augmented dataset of ``report.rl_groups.<material>``,
the train group Table I's RL comes from) as ``dlo/<material>-<ratio>x-<strategy>-v0``
and the tracked folder's held-out ``split.test`` episodes as ``dlo/<material>-test-v0``
under ``--out``, Minari's ``MINARI_DATASETS_PATH`` for that material
(:mod:`pipeline.interop.minari`). The files are a function of the inputs
(content digests, no git commit: ``pure``); the commit is on the MLflow run.
Read back with

    MINARI_DATASETS_PATH=processed/minari/soft python -c "import minari; print(minari.load_dataset('dlo/soft-8x-intra-v0'))"
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.config import Params, check_material
from pipeline.core.errors import DataError
from pipeline.dataset.episodes import SchemaError
from pipeline.edges import mlflow_runs
from pipeline.edges.cli import make_parser, run_stage
from pipeline.interop.minari import check_dataset_material, export_augmented, export_held_out


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--material", required=True)
    parser.add_argument("--dataset", type=Path, required=True, help="processed/datasets/<material>-<ratio>")
    parser.add_argument("--tracked", type=Path, required=True, help="processed/<material>/tracked")
    parser.add_argument("--out", type=Path, required=True, help="processed/minari/<material>")
    args = parser.parse_args(argv)
    check_material(args.material, Params.read(args.params).materials(), "--material")
    try:
        check_dataset_material(args.dataset, args.material)  # before any work, and before the MLflow run
    except SchemaError as exc:
        raise DataError(str(exc)) from exc
    params = {"material": args.material, "dataset": str(args.dataset)}
    with mlflow_runs.stage_run("export_minari", "data", f"minari-{args.material}", params, inputs=[args.dataset]) as run:
        try:
            results = [
                export_augmented(args.dataset, args.tracked, args.out, pure=True),
                export_held_out(args.tracked, args.material, args.out, pure=True),
            ]
        except SchemaError as exc:
            raise DataError(str(exc)) from exc
        for r in results:
            kind = "test" if r.dataset_id.endswith("-test-v0") else "train"
            run.log_metrics({f"minari/{kind}_episodes": r.n_episodes, f"minari/{kind}_steps": r.n_steps})
    for r in results:
        print(f"{r.dataset_id}: {r.n_episodes} episodes, {r.n_steps} steps -> {r.path}")


if __name__ == "__main__":
    sys.exit(run_stage(main))
