"""Check a whole params file before DVC reads it: ``python -m pipeline.tools.check_params [--params params.yaml]``.

DVC acts on ``params.yaml`` before any stage can refuse a value: it puts the
materials, the ratios and the keys of the run tables into ``dvc.yaml``'s
commands (which its shell runs) and output paths (which it deletes before a
stage runs). A material named ``x;touch PWN;#`` ran a command, and a run named
``../../x`` deleted a folder outside the repo. So this check runs first:
``scripts/repro.sh`` runs it before ``dvc repro``, and the sweep runs
:func:`check_params` on every experiment's params (the commit's file with its
``-S`` overrides, :func:`pipeline.cluster.spec.check_sweep_params`) before it
submits anything.

It checks what the stages would: the file's bounds (size, encoding, depth,
aliases, known top-level sections: :func:`pipeline.core.config.read_params`),
every typed section (:data:`SECTIONS`), and every name and number that
``dvc.yaml`` interpolates: ``materials`` and the keys of ``experiments``,
``train_groups`` and ``robot_runs`` follow the one name rule
(:mod:`pipeline.core.names`), ``ratios`` are numbers in [1, MAX_RATIO].
Exit 0 with one ``<file>: ok`` line, or one ``error: ...`` line naming the key
and exit 2.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from typing import Any

from pipeline.collect.collection import CollectConfig
from pipeline.core.config import Params, check, check_name, shown
from pipeline.dataset.relabel import AugmentConfig, check_ratio
from pipeline.edges.cli import make_parser, run_stage
from pipeline.evaluation.config import EvaluateConfig
from pipeline.evaluation.planner import PlannerConfig
from pipeline.evaluation.servo import BaselineConfig
from pipeline.ingest.config import IngestConfig
from pipeline.rawlog.contract import LogConfig
from pipeline.report.config import ReportConfig, load_report_params
from pipeline.rig.robot import RigConfig
from pipeline.rig.sim import SimConfig
from pipeline.tracking.config import TrackConfig, TrackerConfig
from pipeline.train.config import TrainConfig
from pipeline.train.runs import RunSpec, load_experiments

# Each typed section of params.yaml and its dataclass (pipeline.core.config.TYPED_SECTIONS names them).
SECTIONS: dict[str, type] = {
    "sim": SimConfig,
    "rig": RigConfig,
    "logs": LogConfig,
    "collect": CollectConfig,
    "ingest": IngestConfig,
    "track": TrackConfig,
    "tracker": TrackerConfig,
    "augment": AugmentConfig,
    "train": TrainConfig,
    "evaluate": EvaluateConfig,
    "baseline": BaselineConfig,
    "planner": PlannerConfig,
    "report": ReportConfig,
}


def check_ratios(raw: Any) -> tuple[float, ...]:
    """``ratios``: a non-empty list of distinct augmentation ratios in [1, MAX_RATIO] (dvc.yaml's augment matrix)."""
    check(isinstance(raw, list) and len(raw) > 0, "ratios", f"must be a non-empty list of numbers, got {shown(raw)}")
    ratios = tuple(check_ratio(r, f"ratios[{i}]") for i, r in enumerate(raw))
    check(len(set(ratios)) == len(ratios), "ratios", f"names a ratio twice: {shown(raw)}")
    return ratios


def _check_table(raw: Any, key: str, materials: Sequence[str]) -> Mapping[str, Any]:
    """A run table (``train_groups``, ``robot_runs``): plain-name keys, each a mapping whose
    ``material`` is one of ``materials`` and whose ``ratio`` is a ratio (what dvc.yaml interpolates)."""
    check(isinstance(raw, Mapping), key, f"must map names to {{material, ratio}}, got {shown(raw)}")
    for name, entry in raw.items():
        prefix = f"{key}.{check_name(name, f'{key} key')}"
        check(isinstance(entry, Mapping), prefix, f"expected a mapping {{material, ratio}}, got {shown(entry)}")
        check(
            set(entry) == {"material", "ratio"},
            prefix,
            f"must have exactly the keys material and ratio, got {shown(list(entry))}",
        )
        check_name(entry["material"], f"{prefix}.material")
        check(entry["material"] in materials, f"{prefix}.material", f"unknown material {shown(entry['material'])}")
        check_ratio(entry["ratio"], f"{prefix}.ratio")
    return raw


def _check_robot_runs(raw: Any, runs: Mapping[str, RunSpec], materials: Sequence[str]) -> None:
    _check_table(raw, "robot_runs", materials)
    for name, entry in raw.items():
        key = f"robot_runs.{name}"
        check(name in runs, key, "is not an experiments run")
        run = runs[name]
        check(
            (entry["material"], float(entry["ratio"])) == (run.material, run.ratio),
            key,
            f"says {entry['material']}-{entry['ratio']:g}, its experiments entry trains on {run.group}",
        )


def check_params(params: Params) -> None:
    """ConfigError naming the first bad key of a whole params file (see the module docstring)."""
    for name, cls in SECTIONS.items():
        params.section(cls, name)
    materials = params.materials()
    check_ratios(params.raw("ratios"))
    raw_runs = params.raw("experiments")
    check(isinstance(raw_runs, Mapping) and len(raw_runs) > 0, "experiments", "must map run names to their settings")
    for name in raw_runs:
        check_name(name, "experiments key")  # before an entry's own errors, which quote the name
    runs = load_experiments(raw_runs, materials)
    _check_table(params.raw("train_groups"), "train_groups", materials)
    _check_robot_runs(params.raw("robot_runs", {}), runs, materials)
    load_report_params(params)  # report.rl_groups and the figure panels against the run table
    record = params.raw("cluster", None)
    check(
        record is None or isinstance(record, Mapping),
        "cluster",
        f"must be a mapping (a sweep's node record), got {shown(record)}",
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__ or "")
    args = parser.parse_args(argv)
    check_params(Params.read(args.params))
    print(f"{args.params}: ok")


if __name__ == "__main__":
    sys.exit(run_stage(main))
