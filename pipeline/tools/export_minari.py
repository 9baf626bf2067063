"""Export any datasets as Minari datasets, by hand.

The DVC stage ``export_minari@<material>`` (stages/export_minari.py) exports
Table I's dataset and the test episodes of each material into
``processed/minari/<material>``; this command exports any others.

``python -m pipeline.tools.export_minari --material soft --tracked processed/soft/tracked
--dataset processed/datasets/soft-8 --test --root processed/minari``

Writes each ``--dataset`` (an augmented dataset built from ``--tracked``) as
``dlo/<material>-<ratio>x-<strategy>-v<version>`` and, with ``--test``, the
tracked folder's held-out ``split.test`` episodes as
``dlo/<material>-test-v<version>``, under ``--root`` (Minari's
``MINARI_DATASETS_PATH``). An export replaces an earlier one of the same id.
Contract, layout and metadata: :mod:`pipeline.interop.minari`. Read back with

    MINARI_DATASETS_PATH=processed/minari python -c "import minari; print(minari.load_dataset('dlo/soft-8x-intra-v0'))"

Every dataset must be of ``--material``; errors are one ``error: ...`` line
(:func:`pipeline.edges.cli.run_stage`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.core.config import ConfigError, Params, check_material
from pipeline.core.errors import DataError
from pipeline.dataset.episodes import SchemaError
from pipeline.edges.cli import add_debug_flag, run_stage
from pipeline.interop.minari import ExportResult, check_dataset_material, export_augmented, export_held_out


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="its materials name the known ones")
    parser.add_argument("--material", required=True)
    parser.add_argument("--tracked", type=Path, required=True, help="processed/<material>/tracked")
    parser.add_argument(
        "--dataset", type=Path, action="append", default=[], help="processed/datasets/<material>-<ratio> (repeatable)"
    )
    parser.add_argument("--test", action="store_true", help="also export the held-out split.test episodes")
    parser.add_argument("--root", type=Path, default=Path("processed/minari"), help="Minari datasets folder")
    parser.add_argument("--version", type=int, default=0, help="dataset version, the -vN of the ids")
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    check_material(args.material, Params.read(args.params).materials(), "--material")
    if not args.dataset and not args.test:
        raise ConfigError("nothing to export: give --dataset and/or --test")
    results: list[ExportResult] = []
    try:
        for folder in args.dataset:
            check_dataset_material(folder, args.material)
        results.extend(export_augmented(folder, args.tracked, args.root, args.version) for folder in args.dataset)
        if args.test:
            results.append(export_held_out(args.tracked, args.material, args.root, args.version))
    except SchemaError as exc:
        raise DataError(str(exc)) from exc
    for r in results:
        print(f"{r.dataset_id}: {r.n_episodes} episodes, {r.n_steps} steps -> {r.path}")


if __name__ == "__main__":
    sys.exit(run_stage(main))
