"""Reading the report's inputs: the metric files DVC tracks, each loaded or :class:`Missing`.

Contract
--------
:func:`collect_inputs` reads, under the folders of :class:`InputPaths`:

* ``<eval>/<mode>/<run>.json`` for every run in ``experiments`` and
  ``<eval>/<mode>/<policy>-<material>.json`` for the baseline and the
  reference policies ``do_nothing`` and ``end_pose_replay``
  (:func:`read_evaluation`: the evaluation stages' metric files, their
  per-protocol, per-goal RMSEs and the end-pose replay's reachability);
* ``<tracking>/<material>/tracking_metrics.json`` (:func:`read_tracking`);
* ``<models>/<group>/<run>/metrics.json`` (:func:`read_train_metrics`) and
  ``<models>/<group>/<run>/losses.csv`` (:func:`read_loss_csv`) of every
  run, ``<group>`` its train group (:attr:`pipeline.train.runs.RunSpec.group`),
  file names from :mod:`pipeline.train.runs`;
* ``<models>/<group>/selection.json`` of every train group
  (:func:`read_rl_choice`, checked by
  :func:`~pipeline.report.selection.parse_selection`): the runs and α its
  ``train@<group>`` chose on selection goals, which Table I pools for the
  groups of ``report.rl_groups``, and the α of its ``select`` runs.

Nothing else: a run without ``losses.csv`` has a missing training curve,
and no selection-goal evaluation is opened (the α was chosen by the train
stage), so the report is a function of files ``dvc.yaml`` lists as its deps.

A file that is absent, unreadable, not JSON, of another material or mode, or
missing keys becomes a :class:`Missing` (path and reason); only
:func:`check_reportable` turns "nothing usable at all" into a
:class:`~pipeline.core.errors.DataError`.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.errors import DataError
from pipeline.core.shape import N_POINTS
from pipeline.report.config import ReportConfig, ReportParams
from pipeline.report.selection import SELECTION_FILE, RlChoice, parse_selection, resolved_alpha
from pipeline.train.runs import LOSSES_FILE, METRICS_FILE, RunSpec

STAT_KEYS = ("mean", "std", "min", "max")
EVAL_STAT_KEYS = ("rmse_mean", "rmse_std", "rmse_min", "rmse_max")
TRACKING_KEYS = ("mean_mm", "p95_mm", "max_mm")
TRACKING_FILE = "tracking_metrics.json"  # <tracking>/<material>/, written by the track stage


@dataclass(frozen=True)
class Missing:
    """An input the report could not use, and why."""

    path: Path
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


def missing_text(m: Missing) -> str:
    """The reason as a table cell: always starts with "missing" (the HTML marks such cells)."""
    return m.reason if m.reason.startswith("missing") else f"missing: {m.reason}"


@dataclass(frozen=True)
class FinalShape:
    index: int
    curvature: str
    goal: np.ndarray  # (18, 2)
    reached: np.ndarray  # (18, 2)


@dataclass(frozen=True)
class GoalResult:
    """One scored goal of a protocol: the test episode it came from and its RMSE (m)."""

    episode: int
    cls: str
    sequence: str
    position: int
    rmse_m: float
    rollout_seed: int = 0  # evaluations before rollout seeds: 0


@dataclass(frozen=True)
class Evaluation:
    """The parts of one evaluation metric file the report uses."""

    name: str  # training run name or <policy>-<material>
    path: Path
    material: str
    rmse_per_shape: tuple[float, ...]
    random: dict[str, float | None] | None  # mean, std, min, max, n_sequences over the random sequences
    inversion_success: float | None
    final_shapes: tuple[FinalShape, ...]
    notes: tuple[str, ...] = ()  # what was unusable without making the file unusable
    protocols: dict[str, tuple[GoalResult, ...]] = field(default_factory=dict)  # protocol -> its scored goals
    reachability: dict[str, Any] | None = None  # the end-pose replay's (pipeline.evaluation.metrics.reachability)
    stand_ins: tuple[dict[str, Any], ...] = ()  # S-shapes that stood in for a class the pool lacks

    def stats(self) -> dict[str, float]:
        """Table I statistics: mean, population std (as the evaluation's scoring), min, max."""
        arr = np.asarray(self.rmse_per_shape)
        return {"mean": float(arr.mean()), "std": float(arr.std()), "min": float(arr.min()), "max": float(arr.max())}


def read_json(path: Path) -> dict[str, Any] | Missing:
    """A JSON object from ``path``, or why not."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        return Missing(path, "missing (file not found)")
    except (OSError, UnicodeDecodeError) as exc:
        return Missing(path, f"unreadable ({exc})")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        return Missing(path, f"not valid JSON ({exc.msg} at line {exc.lineno})")
    if not isinstance(data, dict):
        return Missing(path, f"not a JSON object (a {type(data).__name__})")
    return data


def number(value: Any) -> float | None:
    """A finite float, or ``None`` (JSON null, a string, NaN...)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _shape(value: Any) -> np.ndarray | None:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.size != 2 * N_POINTS or not np.isfinite(arr).all():
        return None
    return arr.reshape(N_POINTS, 2)


def _final_shapes(value: Any, notes: list[str]) -> tuple[FinalShape, ...]:
    if value is None:
        notes.append("no final_shapes")
        return ()
    if not isinstance(value, list):
        notes.append("final_shapes is not a list")
        return ()
    shapes = []
    for i, entry in enumerate(value):
        goal = _shape(entry.get("goal")) if isinstance(entry, dict) else None
        reached = _shape(entry.get("reached")) if isinstance(entry, dict) else None
        if goal is None or reached is None:
            notes.append(f"final_shapes[{i}] has no {N_POINTS}x2 goal and reached shape")
            return ()
        shapes.append(FinalShape(int(entry.get("index", i)), str(entry.get("curvature", "?")), goal, reached))
    return tuple(shapes)


def _random_stats(value: Any, notes: list[str]) -> dict[str, float | None] | None:
    if not isinstance(value, dict):
        notes.append("no random-sequence statistics")
        return None
    out = {k: number(value.get(f"rmse_{k}")) for k in STAT_KEYS}
    out["n_sequences"] = number(value.get("n_sequences"))
    if out["mean"] is None:
        notes.append("random-sequence rmse_mean is missing or null")
    return out


def _goal_results(value: Any) -> tuple[GoalResult, ...] | None:
    if not isinstance(value, list):
        return None
    out = []
    for g in value:
        v = number(g.get("rmse_m")) if isinstance(g, dict) else None
        if v is None or not isinstance(g.get("episode"), int):
            return None
        out.append(
            GoalResult(
                int(g["episode"]),
                str(g.get("class", "?")),
                str(g.get("sequence", "?")),
                int(g.get("position", 0)),
                v,
                int(g.get("rollout_seed", 0)),
            )
        )
    return tuple(out)


def _protocols(data: dict[str, Any], per_shape: tuple[float, ...], notes: list[str]) -> dict[str, tuple[GoalResult, ...]]:
    """The ``protocols`` section; a file written before it existed gives its paper sequence only."""
    section = data.get("protocols")
    if isinstance(section, dict):
        out = {}
        for name, entry in section.items():
            goals = _goal_results(entry.get("goals") if isinstance(entry, dict) else None)
            if goals is None:
                notes.append(f"protocols.{name} has no usable goals list")
            else:
                out[str(name)] = goals
        return out
    notes.append("no protocols section (paper sequence only)")
    seq = data.get("paper_sequence")
    episodes = [e.get("episode") for e in seq] if isinstance(seq, list) and len(seq) == len(per_shape) else []
    if not all(isinstance(k, int) for k in episodes) or not episodes:
        episodes = list(range(len(per_shape)))  # unknown goals: paired by position
    return {
        "paper": tuple(GoalResult(int(k), "?", "paper", j, v) for j, (k, v) in enumerate(zip(episodes, per_shape, strict=True)))
    }


def read_evaluation(path: Path, name: str, material: str, mode: str) -> Evaluation | Missing:
    """One evaluation metric file (the evaluation stages' format), checked, or why it is unusable.

    Unusable: absent, not JSON, another material or mode than expected, no
    finite ``rmse_per_shape`` list, or summary statistics that disagree with
    it. Missing final shapes or random statistics only add a note.
    """
    data = read_json(path)
    if isinstance(data, Missing):
        return data
    protocols = data.get("protocols")
    # A reference that runs only from_source (replay, sim_planner) has no paper headline.
    no_paper = "rmse_per_shape" not in data and isinstance(protocols, dict) and bool(protocols) and "paper" not in protocols
    for key in ("material",) if no_paper else ("material", "rmse_per_shape", *EVAL_STAT_KEYS):
        if key not in data:
            return Missing(Path(path), f"missing key {key!r}")
    if data["material"] != material:
        return Missing(Path(path), f"material is {data['material']!r}, expected {material!r}")
    if "mode" in data and data["mode"] != mode:
        return Missing(Path(path), f"mode is {data['mode']!r}, expected {mode!r}")
    if no_paper:
        notes_only: list[str] = []
        return Evaluation(
            name=name,
            path=Path(path),
            material=material,
            rmse_per_shape=(),
            random=None,
            inversion_success=None,
            final_shapes=(),
            protocols=_protocols(data, (), notes_only),
            reachability=None,
            stand_ins=(),
            notes=tuple(notes_only),
        )
    per_shape = data["rmse_per_shape"]
    values = [number(v) for v in per_shape] if isinstance(per_shape, list) else []
    if not values or any(v is None for v in values):
        return Missing(Path(path), "rmse_per_shape is not a non-empty list of finite numbers")
    arr = np.asarray(values, dtype=np.float64)
    for key, expected in (("rmse_mean", arr.mean()), ("rmse_min", arr.min()), ("rmse_max", arr.max())):
        got = number(data[key])
        if got is None or not math.isclose(got, float(expected), rel_tol=1e-6, abs_tol=1e-9):
            return Missing(Path(path), f"{key} {data[key]!r} disagrees with rmse_per_shape ({float(expected):.6g})")
    notes: list[str] = []
    per = tuple(float(v) for v in arr)
    reach = data.get("reachability")
    stand_ins = data.get("stand_ins")
    return Evaluation(
        name=name,
        path=Path(path),
        material=material,
        rmse_per_shape=per,
        random=_random_stats(data.get("random"), notes),
        inversion_success=number(data.get("inversion_success")),
        final_shapes=_final_shapes(data.get("final_shapes"), notes),
        protocols=_protocols(data, per, notes),
        reachability=reach if isinstance(reach, dict) else None,
        stand_ins=tuple(x for x in stand_ins if isinstance(x, dict)) if isinstance(stand_ins, list) else (),
        notes=tuple(notes),
    )


def read_rl_choice(models_dir: Path, params: ReportParams, group: str) -> RlChoice | Missing:
    """``<models_dir>/<group>/selection.json``, the runs and α ``train@<group>`` chose, or why it is unusable."""
    path = Path(models_dir) / group / SELECTION_FILE
    data = read_json(path)
    if isinstance(data, Missing):
        return data
    choice = parse_selection(data, params, group)
    return Missing(path, choice) if isinstance(choice, str) else choice


def read_tracking(path: Path) -> dict[str, float | None] | Missing:
    """``mean_mm``, ``p95_mm``, ``max_mm`` of one material (``None`` where absent)."""
    data = read_json(path)
    if isinstance(data, Missing):
        return data
    out = {k: number(data.get(k)) for k in TRACKING_KEYS}
    if all(v is None for v in out.values()):
        return Missing(Path(path), f"none of {', '.join(TRACKING_KEYS)}")
    return out


def read_train_metrics(path: Path) -> dict[str, Any] | Missing:
    """The train stage's ``metrics.json``: ``losses`` (final), ``total_steps``, ``wall_s``..."""
    data = read_json(path)
    if isinstance(data, Missing):
        return data
    if not isinstance(data.get("losses"), dict):
        return Missing(Path(path), "missing key 'losses'")
    return data


LossHistory = dict[str, tuple[np.ndarray, np.ndarray]]  # loss name -> (steps, values)


def read_loss_csv(path: Path) -> LossHistory | Missing:
    """``losses.csv``: a ``step`` column and one column per loss (``epoch``, ``time_*`` ignored)."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        return Missing(path, "missing (file not found)")
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        return Missing(path, f"unreadable ({exc})")
    if not rows or "step" not in rows[0]:
        return Missing(path, "no rows, or no 'step' column")
    names = [k for k in rows[0] if k not in ("step", "epoch") and not k.startswith("time_")]
    history: LossHistory = {}
    try:
        steps = np.array([float(r["step"]) for r in rows])
        for name in names:
            history[name] = (steps, np.array([float(r[name]) if r[name] not in ("", None) else np.nan for r in rows]))
    except (TypeError, ValueError) as exc:
        return Missing(path, f"non-numeric value ({exc})")
    return history if history else Missing(path, "no loss columns")


@dataclass(frozen=True)
class InputPaths:
    eval_dir: Path  # reports/eval (the mode's folder below it)
    tracking_dir: Path  # processed (<material>/tracking_metrics.json below it)
    models_dir: Path  # processed/models (<group>/<run>/ and <group>/selection.json below it)


@dataclass(frozen=True)
class ReportData:
    """Every input of the report, each loaded or :class:`Missing`."""

    params: ReportParams
    evaluations: dict[str, Evaluation | Missing]  # run name / <policy>-<material>
    train: dict[str, dict[str, Any] | Missing]
    curves: dict[str, LossHistory | Missing]
    tracking: dict[str, dict[str, float | None] | Missing]
    selections: dict[str, RlChoice | Missing]  # train group -> what its selection.json records

    @property
    def cfg(self) -> ReportConfig:
        return self.params.report

    def rl_choice(self, material: str) -> RlChoice | Missing:
        """Table I's RL runs of ``material``: the selection of its ``report.rl_groups`` group."""
        group = self.cfg.rl_groups[material]
        return self.selections.get(group) or Missing(Path(group) / SELECTION_FILE, "missing (not a train group)")

    def run_alpha(self, run: RunSpec) -> float | None:
        """The α ``run`` trains at; a ``select`` run's from its group's selection (None while that is missing)."""
        return resolved_alpha(run, self.selections.get(run.group))

    def evaluation(self, name: str) -> Evaluation | Missing:
        """The evaluation of a run or baseline; Missing for a name that is not evaluated at all."""
        return self.evaluations.get(name) or Missing(Path(name), "not an evaluated run")

    def missing(self) -> list[tuple[str, Missing]]:
        """(what, why) of every unusable input."""
        out: list[tuple[str, Missing]] = []
        for kind, items in self._groups():
            out.extend((f"{kind} {name}", v) for name, v in items.items() if isinstance(v, Missing))
        return out

    def _groups(self) -> list[tuple[str, Mapping[str, Any]]]:
        return [
            ("evaluation", self.evaluations),
            ("training metrics", self.train),
            ("training curve", self.curves),
            ("tracking", self.tracking),
            ("selection", self.selections),
        ]

    def n_usable(self) -> int:
        groups: Iterable[Mapping[str, Any]] = (g for _, g in self._groups())
        return sum(not isinstance(v, Missing) for g in groups for v in g.values())


REFERENCES = ("do_nothing", "end_pose_replay", "replay", "sim_planner")  # the baseline stage's other policies


def baseline_name(material: str) -> str:
    return f"baseline-{material}"


def reference_name(policy: str, material: str) -> str:
    """``do_nothing-soft``: a reference policy's evaluation (the baseline stage's ``--policy``)."""
    return f"{policy}-{material}"


def collect_inputs(params: ReportParams, paths: InputPaths) -> ReportData:
    """Load every input the report can show; none of them is required."""
    mode = params.report.mode
    evals: dict[str, Evaluation | Missing] = {}
    for material in params.materials:
        for name in (baseline_name(material), *(reference_name(r, material) for r in REFERENCES)):
            evals[name] = read_evaluation(paths.eval_dir / mode / f"{name}.json", name, material, mode)
    for run in params.experiments.values():
        evals[run.run] = read_evaluation(paths.eval_dir / mode / f"{run.run}.json", run.run, run.material, mode)
    train: dict[str, dict[str, Any] | Missing] = {}
    curves: dict[str, LossHistory | Missing] = {}
    for run in params.experiments.values():
        model_dir = paths.models_dir / run.group / run.run
        train[run.run] = read_train_metrics(model_dir / METRICS_FILE)
        curves[run.run] = read_loss_csv(model_dir / LOSSES_FILE)
    tracking = {m: read_tracking(paths.tracking_dir / m / TRACKING_FILE) for m in params.materials}
    groups = dict.fromkeys(r.group for r in params.experiments.values())
    selections = {g: read_rl_choice(paths.models_dir, params, g) for g in groups}
    return ReportData(params, evals, train, curves, tracking, selections)


def check_reportable(data: ReportData) -> None:
    """DataError when not one input is usable (the report would be all "missing")."""
    if data.n_usable() == 0:
        missing = data.missing()
        first = "; ".join(str(m) for _, m in missing[:3])
        more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
        raise DataError(f"nothing to report: none of the {len(missing)} inputs is usable: {first}{more}")
