"""A training run's spec and its model folder's file names, defined once.

A *run* is one params.yaml ``experiments`` entry: its key is the run name
(the ``evaluate_sim@<run>`` stage and the ``processed/models/<group>/<run>``
folder), its value the settings it trains with. Runs on the same dataset
form a *train group* (:attr:`RunSpec.group`, ``<material>-<ratio>``), which
``train@<group>`` trains together (:mod:`pipeline.train.groups`). A run's α
is a number, or ``select``: the α its group chooses on selection goals (validation,
or training where there is no validation split; never test) among the
group's numeric-α runs. Train, evaluation and the report all read runs
through :func:`load_experiments` / :class:`RunSpec`, so they agree on what
a valid run is (α > 0 or ``select``, ratio ≥ 1, a known material and
strategy).

Light on purpose (no torch): the report imports it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeGuard

from pipeline.core.config import (
    MAX_RATIO,
    MAX_SEED,
    ConfigError,
    check,
    check_material,
    check_name,
    check_range,
    from_mapping,
    shown,
)

STRATEGIES = ("intra", "inter", "mixed")  # goal relabelling (paper §III-C); pipeline.dataset.relabel

Select = Literal["select"]  # experiments.<run>.alpha: chosen by train@<group> on selection goals
SELECT: Select = "select"
Alpha = float | Select  # a run's alpha: a number, or SELECT until pipeline.train.groups.resolve sets the chosen one
TABLE_RUNS_FILE = (
    "table_runs.json"  # processed/models/<group>/table_runs.json: only selection.json's runs (evaluate_sim depends on it)
)
SELECTION_FILE = "selection.json"  # processed/models/<group>/selection.json: the group's alpha choice and Table I runs
NO_SELECTION = "no selection"  # its "source" for a group without select runs

# processed/models/<group>/<run>/
POLICY_FILE = "policy.pt"  # TorchScript actor with the scalers inside: the deployment export, a program (never loaded here)
WEIGHTS_FILE = "policy_weights.npz"  # the actor's arrays (pipeline.train.actor): what evaluation loads, with config.json
MODEL_FILE = "model.d3"  # d3rlpy export, for d3rlpy users
CONFIG_FILE = "config.json"  # resolved config and provenance of the run
METRICS_FILE = "metrics.json"  # final losses and throughput
LOSSES_FILE = "losses.csv"  # training curves, one row per epoch
SELECTION_GOALS_FILE = "selection_goals.json"  # a selection candidate's selection-goal metrics (pipeline.train.selection)
RETIRED_RUN_FILES = ("train_goals.json",)  # older names of these files, removed from kept folders (groups.remove_strays)

# Run, study and experiment names end up in paths, dvc.yaml's commands and MLflow names: plain
# names only (pipeline.core.names). check_name stays importable from here, where most callers look.


def is_select(alpha: Alpha) -> TypeGuard[Select]:
    """Whether ``alpha`` is :data:`SELECT` (chosen by the group) rather than a number."""
    return isinstance(alpha, str) and alpha == SELECT


@dataclass(frozen=True)
class RunSpec:
    """One training run: the sweep axes it trains with."""

    run: str
    material: str
    ratio: float  # augmentation ratio of its dataset (1 = none)
    alpha: Alpha  # TD3+BC regularisation (paper: 2.5 fixed, swept 1..3), or SELECT
    seed: int
    strategy: str = "intra"  # must equal the dataset's augment.strategy
    study: str = "train"  # MLflow experiment

    def validate(self, prefix: str = "train") -> None:
        check_name(self.run, f"{prefix}.run")
        check_name(self.material, f"{prefix}.material")
        check_range(self.ratio, f"{prefix}.ratio", lo=1.0, hi=MAX_RATIO)
        if isinstance(self.alpha, str):
            check(is_select(self.alpha), f"{prefix}.alpha", f"must be a number > 0 or {SELECT!r}, got {shown(self.alpha)}")
        else:
            check_range(self.alpha, f"{prefix}.alpha")
            check(self.alpha > 0, f"{prefix}.alpha", f"must be > 0 or {SELECT!r}, got {self.alpha!r}")
        check_range(self.seed, f"{prefix}.seed", lo=0, hi=MAX_SEED)
        check(self.strategy in STRATEGIES, f"{prefix}.strategy", f"must be one of {list(STRATEGIES)}, got {self.strategy!r}")
        check_name(self.study, f"{prefix}.study")

    @property
    def group(self) -> str:
        """Its train group and dataset name: ``soft-8`` (``processed/datasets/<group>``, ``processed/models/<group>``)."""
        return f"{self.material}-{self.ratio:g}"

    @property
    def selects_alpha(self) -> bool:
        return is_select(self.alpha)

    @property
    def fixed_alpha(self) -> float:
        """Its numeric α; ValueError for a ``select`` run not yet resolved (:func:`pipeline.train.groups.resolve`)."""
        if is_select(self.alpha):
            raise ValueError(f"{self.run}: alpha {SELECT!r} must be resolved (pipeline.train.groups.resolve) first")
        return float(self.alpha)

    def params(self) -> dict[str, Any]:
        """The run's MLflow params (the sweep axes at top level)."""
        ratio = int(self.ratio) if float(self.ratio).is_integer() else self.ratio
        return {"material": self.material, "ratio": ratio, "alpha": self.alpha, "seed": self.seed, "strategy": self.strategy}


def load_run(name: str, entry: Any, prefix: str) -> RunSpec:
    """One ``experiments`` entry (without its name) as a RunSpec; errors name ``prefix.<key>``."""
    if not isinstance(entry, Mapping):
        raise ConfigError(f"{prefix}: expected a mapping, got {type(entry).__name__}")
    check("run" not in entry, f"{prefix}.run", "unknown key (the run name is the entry's key)")
    values = dict(entry)
    if "alpha" in values:
        alpha = values["alpha"]
        quoted = "null" if alpha is None else shown(alpha)
        usable = alpha == SELECT or (isinstance(alpha, int | float) and not isinstance(alpha, bool))
        check(usable, f"{prefix}.alpha", f"must be a number > 0 or {SELECT!r}, got {quoted}")
    return from_mapping(RunSpec, {"run": name, **values}, prefix)


def load_experiments(raw: Any, materials: Sequence[str], key: str = "experiments") -> dict[str, RunSpec]:
    """The ``experiments`` section: run name -> RunSpec, each validated, its material one of
    ``materials`` (:meth:`pipeline.core.config.Params.materials`)."""
    if raw is None:
        return {}
    check(isinstance(raw, Mapping), key, "must map run names to their settings")
    runs: dict[str, RunSpec] = {}
    for name, entry in raw.items():
        run = runs[str(name)] = load_run(str(name), entry, f"{key}.{name}")
        check_material(run.material, materials, f"{key}.{name}.material")
    return runs
