"""What the report is made with: its params (``report``, ``experiments``, ``materials``) and provenance.

Contract: :func:`load_report_params` takes the stage's one
:class:`~pipeline.core.config.Params` (params.yaml read once) and returns a
validated :class:`ReportParams`. The ``report`` section is
:class:`ReportConfig`; the ``experiments`` go through
:func:`pipeline.train.runs.load_experiments`, the spec train and evaluation use,
so a run the train stage would refuse (α = 0, say) is refused here too,
with ``experiments.<run>.<key>`` in the error. ``report.rl_groups`` names,
per material, the train group (:attr:`pipeline.train.runs.RunSpec.group`) whose
``selection.json`` gives Table I's RL runs (:mod:`~pipeline.report.selection`);
each must be the group of some ``experiments`` run of that material.
:class:`Provenance` is the git commit, time and MLflow run the HTML page and
the manifest record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pipeline.core.config import MAX_RATIO, MAX_SEED, Params, check, check_material, check_range
from pipeline.evaluation.config import MODES
from pipeline.train.runs import RunSpec, check_name, load_experiments


@dataclass(frozen=True)
class SweepConfig:
    """Which ``experiments`` entries one Fig. 5 panel shows."""

    studies: tuple[str, ...]  # runs of these studies...
    material: str = "soft"  # ...on this material...
    ratio: float | None = None  # ...and, when set, only at this augmentation ratio
    alpha: float | None = None  # ...and, when set, only at this alpha

    def validate(self, prefix: str) -> None:
        check(len(self.studies) > 0, f"{prefix}.studies", "must name at least one study")
        check_name(self.material, f"{prefix}.material")  # one of params.yaml's materials: load_report_params
        if self.ratio is not None:
            check_range(self.ratio, f"{prefix}.ratio", lo=1.0, hi=MAX_RATIO)
        if self.alpha is not None:
            check_range(self.alpha, f"{prefix}.alpha", lo=0.0)

    def selects(self, run: RunSpec) -> bool:
        """Whether ``run`` is one of this panel's points; a ``select`` run (α chosen by its group) never is."""
        return (
            not run.selects_alpha
            and run.study in self.studies
            and run.material == self.material
            and (self.ratio is None or math.isclose(run.ratio, self.ratio))
            and (self.alpha is None or math.isclose(run.fixed_alpha, self.alpha))
        )


@dataclass(frozen=True)
class ReportConfig:
    """The ``report`` section of params.yaml."""

    # material -> the train group (<material>-<ratio>, pipeline.train.runs.RunSpec.group) of Table I's RL:
    # its train stage's selection.json names the runs (one per seed, at the alpha it chose on selection goals)
    rl_groups: dict[str, str]
    mode: str = "sim"  # which evaluations: <eval>/<mode>/ (one of pipeline.evaluation.config.MODES)
    # Fig. 5 left: soft at alpha 2.5 over the augmentation ratios.
    aug_sweep: SweepConfig = SweepConfig(studies=("aug_sweep",), material="soft", alpha=2.5)
    # Fig. 5 right: soft 8x over alpha; the paper's 2.5 point is the aug sweep's 8x run.
    alpha_sweep: SweepConfig = SweepConfig(studies=("alpha_sweep", "aug_sweep"), material="soft", ratio=8.0)
    experiment: str = "report"  # MLflow experiment of the report's own run
    n_bootstrap: int = 2000  # bootstrap replicates of every Table I interval (pipeline.report.stats)
    bootstrap_seed: int = 0  # their RNG seed: the report is a function of its inputs

    def validate(self, prefix: str) -> None:
        check(self.mode in MODES, f"{prefix}.mode", f"must be one of {list(MODES)}, got {self.mode!r}")
        check_range(self.n_bootstrap, f"{prefix}.n_bootstrap", lo=100, hi=1_000_000)
        check_range(self.bootstrap_seed, f"{prefix}.bootstrap_seed", lo=0, hi=MAX_SEED)
        check(len(self.rl_groups) > 0, f"{prefix}.rl_groups", "must name the RL train group of at least one material")
        for material, group in self.rl_groups.items():
            check_name(group, f"{prefix}.rl_groups.{material}")
        check_name(self.experiment, f"{prefix}.experiment")


@dataclass(frozen=True)
class ReportParams:
    """Everything the report reads from params.yaml, validated."""

    report: ReportConfig
    experiments: dict[str, RunSpec]
    materials: tuple[str, ...]
    raw: dict[str, Any]  # the whole params file, for the HTML and the manifest


def load_report_params(params: Params) -> ReportParams:
    """``report``, ``experiments`` and ``materials`` of the params file; ConfigError names the key."""
    cfg = params.section(ReportConfig, "report")
    materials = params.materials()
    experiments = load_experiments(params.raw("experiments", None), materials)
    for name in ("aug_sweep", "alpha_sweep"):
        check_material(getattr(cfg, name).material, materials, f"report.{name}.material")
    groups = sorted({r.group for r in experiments.values()})
    for material, group in cfg.rl_groups.items():
        key = f"report.rl_groups.{material}"
        check(material in materials, key, f"unknown material (known: {', '.join(materials)})")
        runs = [r for r in experiments.values() if r.group == group]
        check(bool(runs), key, f"no experiments run is in train group {group!r} (groups: {', '.join(groups) or 'none'})")
        check(runs[0].material == material, key, f"train group {group!r} trains on {runs[0].material}, not {material}")
    return ReportParams(cfg, experiments, materials, dict(params.data))


@dataclass(frozen=True)
class Provenance:
    """Where a report came from: the code's commit and the params file.

    No time stamp and no MLflow run id: the report is a DVC output, a function
    of its inputs (the MLflow run of the report stage records when, and its id)."""

    git_commit: str | None
    git_dirty: bool | None
    params_file: str = "params.yaml"

    def commit_text(self) -> str:
        if self.git_commit is None:
            return "unknown (not a git checkout)"
        return self.git_commit + (" (dirty working tree)" if self.git_dirty else " (clean)")
