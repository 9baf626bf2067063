"""The paper's results, regenerated from the stages' metric files (paper §IV, Fig. 5, Fig. 6, Table I).

Contract
--------
Inputs (paths from ``dvc.yaml``; nothing here is tuned or re-run):

* ``<eval>/<mode>/<run>.json`` for every training run in params.yaml
  ``experiments`` and ``<eval>/<mode>/baseline-<material>.json``: the metric
  files of :mod:`pipeline.evaluate` (``rmse_per_shape`` over the paper test
  sequence, its ``rmse_mean/std/min/max``, ``random`` statistics,
  ``inversion_success``, ``final_shapes`` with goal and reached 18x2 shapes);
* ``<tracking>/<material>/tracking_metrics.json`` (``mean_mm``, ``p95_mm``,
  ``max_mm``, ``fps``) of the track stage;
* ``<models>/<run>/metrics.json`` (final losses, steps, wall time) of the
  train stage, and the per-epoch losses: ``<models>/<run>/losses.csv``
  (``step`` + one column per loss) when the train stage writes it, else the
  ``losses/*`` metric history of the run's MLflow train run (a reader the
  stage passes in, :func:`mlflow_loss_history`).

Outputs (:func:`write_report`, every file written atomically) under ``<out>``:
``table1.md`` / ``table1.json`` (Table I: per material, baseline vs the RL run
``report.rl_runs`` names, mean, population std, min and max of the RMSE over
the paper sequence's shapes, in metres, plus the random-sequence statistics
under ``random``), ``fig5_aug_sweep.png`` / ``fig5_alpha_sweep.png`` (Fig. 5:
boxes over the per-shape RMSEs, seeds of a setting pooled, means as black
dots, the baseline first), ``fig6_final_shapes.png`` (Fig. 6: goal, RL and
baseline final shapes of every paper-sequence goal, both materials),
``tracking_error.png`` / ``tracking.json``, ``training_curves.png``,
``plots/`` (CSV files for ``dvc plots``), ``index.html`` (all of it, images
inline, with the per-run metrics, the resolved params and the git commit) and
``report_manifest.json`` (resolved config, provenance, status of every input).

Bad input never stops the report: a file that is absent, unreadable, not
JSON or missing keys becomes a :class:`Missing` entry, shown as "missing"
(with the reason) in the tables, figures and HTML. Only when not one input
is usable does :func:`check_reportable` raise a
:class:`~pipeline.stage.DataError`.

Params: the ``report`` section (:class:`ReportConfig`), plus ``experiments``
and ``materials``.
"""

from __future__ import annotations

import base64
import csv
import datetime as dt
import html
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from pipeline.config import MATERIALS, ConfigError, check, check_range, from_mapping, to_dict
from pipeline.episodes import atomic_write_bytes, atomic_write_json
from pipeline.stage import DataError

MODES = ("sim", "robot")  # pipeline.evaluate.MODES (not imported: it pulls in MuJoCo and OpenCV)
N_POINTS = 18
STAT_KEYS = ("mean", "std", "min", "max")
EVAL_STAT_KEYS = ("rmse_mean", "rmse_std", "rmse_min", "rmse_max")
TRACKING_KEYS = ("mean_mm", "p95_mm", "max_mm", "fps")
LOSS_FILE = "losses.csv"  # <models>/<run>/losses.csv, proposed output of the train stage
TRAIN_METRICS_FILE = "metrics.json"  # pipeline.train.METRICS_FILE
TRAIN_CONFIG_FILE = "config.json"  # pipeline.train.CONFIG_FILE


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class SweepConfig:
    """Which ``experiments`` entries one Fig. 5 panel shows."""

    studies: tuple[str, ...]  # runs of these studies...
    material: str = "soft"  # ...on this material...
    ratio: float | None = None  # ...and, when set, only at this augmentation ratio
    alpha: float | None = None  # ...and, when set, only at this alpha

    def validate(self, prefix: str) -> None:
        check(len(self.studies) > 0, f"{prefix}.studies", "must name at least one study")
        check(self.material in MATERIALS, f"{prefix}.material", f"must be one of {list(MATERIALS)}, got {self.material!r}")
        if self.ratio is not None:
            check_range(self.ratio, f"{prefix}.ratio", lo=1.0)
        if self.alpha is not None:
            check_range(self.alpha, f"{prefix}.alpha", lo=0.0)

    def selects(self, run: Experiment) -> bool:
        return (
            run.study in self.studies
            and run.material == self.material
            and (self.ratio is None or math.isclose(run.ratio, self.ratio))
            and (self.alpha is None or math.isclose(run.alpha, self.alpha))
        )


@dataclass(frozen=True)
class ReportConfig:
    """The ``report`` section of params.yaml."""

    rl_runs: dict[str, str]  # material -> the run Table I and Fig. 6 show (paper: 8x, alpha 3.0 for both)
    mode: Literal["sim", "robot"] = "sim"  # which evaluations: <eval>/<mode>/
    # Fig. 5 left: soft at alpha 2.5 over the augmentation ratios.
    aug_sweep: SweepConfig = SweepConfig(studies=("aug_sweep",), material="soft", alpha=2.5)
    # Fig. 5 right: soft 8x over alpha; the paper's 2.5 point is the aug sweep's 8x run.
    alpha_sweep: SweepConfig = SweepConfig(studies=("alpha_sweep", "aug_sweep"), material="soft", ratio=8.0)
    experiment: str = "report"  # MLflow experiment of the report's own run

    def validate(self, prefix: str) -> None:
        check(len(self.rl_runs) > 0, f"{prefix}.rl_runs", "must name the RL run of at least one material")
        for material, run in self.rl_runs.items():
            check(material in MATERIALS, f"{prefix}.rl_runs.{material}", f"unknown material (known: {', '.join(MATERIALS)})")
            check(bool(run) and "/" not in run, f"{prefix}.rl_runs.{material}", f"must be a run name, got {run!r}")
        check(bool(self.experiment), f"{prefix}.experiment", "must not be empty")


@dataclass(frozen=True)
class Experiment:
    """One params.yaml ``experiments`` entry (a train@<name> stage).

    The same fields as :class:`pipeline.train.RunSpec`, which is not reused
    because importing :mod:`pipeline.train` loads torch and d3rlpy.
    """

    name: str
    study: str
    material: str
    ratio: float
    alpha: float
    seed: int
    strategy: str = "intra"


@dataclass(frozen=True)
class _ExperimentEntry:
    study: str
    material: str
    ratio: float
    alpha: float
    seed: int
    strategy: str = "intra"

    def validate(self, prefix: str) -> None:
        check(self.material in MATERIALS, f"{prefix}.material", f"must be one of {list(MATERIALS)}, got {self.material!r}")
        check_range(self.ratio, f"{prefix}.ratio", lo=1.0)
        check_range(self.alpha, f"{prefix}.alpha", lo=0.0)


@dataclass(frozen=True)
class ReportParams:
    """Everything the report reads from params.yaml, validated."""

    report: ReportConfig
    experiments: dict[str, Experiment]
    materials: tuple[str, ...]
    raw: dict[str, Any]  # the whole params file, for the HTML and the manifest


def load_report_params(raw: Mapping[str, Any]) -> ReportParams:
    """``report``, ``experiments`` and ``materials`` of a parsed params.yaml; ConfigError names the key."""
    if "report" not in raw:
        raise ConfigError("report: missing section in params")
    cfg = from_mapping(ReportConfig, raw["report"], "report")
    entries = raw.get("experiments") or {}
    check(isinstance(entries, Mapping), "experiments", "must map run names to their settings")
    experiments = {}
    for name, entry in entries.items():
        e = from_mapping(_ExperimentEntry, entry, f"experiments.{name}")
        experiments[str(name)] = Experiment(str(name), e.study, e.material, e.ratio, e.alpha, e.seed, e.strategy)
    materials = raw.get("materials", list(MATERIALS))
    check(
        isinstance(materials, list) and all(m in MATERIALS for m in materials),
        "materials",
        f"must be a list of {list(MATERIALS)}",
    )
    for material, run in cfg.rl_runs.items():
        key = f"report.rl_runs.{material}"
        check(run in experiments, key, f"run {run!r} is not in experiments (known: {', '.join(experiments) or 'none'})")
        check(
            experiments[run].material == material,
            key,
            f"run {run!r} trains on {experiments[run].material}, not {material}",
        )
        check(material in materials, key, f"material {material!r} is not in materials {materials}")
    return ReportParams(cfg, experiments, tuple(materials), dict(raw))


# --------------------------------------------------------------------------- reading inputs


@dataclass(frozen=True)
class Missing:
    """An input the report could not use, and why."""

    path: Path
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


@dataclass(frozen=True)
class FinalShape:
    index: int
    curvature: str
    goal: np.ndarray  # (18, 2)
    reached: np.ndarray  # (18, 2)


@dataclass(frozen=True)
class Evaluation:
    """The parts of one evaluation metric file the report uses."""

    name: str  # training run name or baseline-<material>
    path: Path
    material: str
    rmse_per_shape: tuple[float, ...]
    random: dict[str, float | None] | None  # mean, std, min, max, n_sequences over the random sequences
    inversion_success: float | None
    final_shapes: tuple[FinalShape, ...]
    notes: tuple[str, ...] = ()  # what was unusable without making the file unusable

    def stats(self) -> dict[str, float]:
        """Table I statistics: mean, population std (as pipeline.evaluate), min, max."""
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


def _number(value: Any) -> float | None:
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
    out = {k: _number(value.get(f"rmse_{k}")) for k in STAT_KEYS}
    out["n_sequences"] = _number(value.get("n_sequences"))
    if out["mean"] is None:
        notes.append("random-sequence rmse_mean is missing or null")
    return out


def read_evaluation(path: Path, name: str, material: str, mode: str) -> Evaluation | Missing:
    """One evaluation metric file (pipeline.evaluate's format), checked, or why it is unusable.

    Unusable: absent, not JSON, another material or mode than expected, no
    finite ``rmse_per_shape`` list, or summary statistics that disagree with
    it. Missing final shapes or random statistics only add a note.
    """
    data = read_json(path)
    if isinstance(data, Missing):
        return data
    for key in ("material", "rmse_per_shape", *EVAL_STAT_KEYS):
        if key not in data:
            return Missing(Path(path), f"missing key {key!r}")
    if data["material"] != material:
        return Missing(Path(path), f"material is {data['material']!r}, expected {material!r}")
    if "mode" in data and data["mode"] != mode:
        return Missing(Path(path), f"mode is {data['mode']!r}, expected {mode!r}")
    per_shape = data["rmse_per_shape"]
    values = [_number(v) for v in per_shape] if isinstance(per_shape, list) else []
    if not values or any(v is None for v in values):
        return Missing(Path(path), "rmse_per_shape is not a non-empty list of finite numbers")
    arr = np.asarray(values, dtype=np.float64)
    for key, expected in (("rmse_mean", arr.mean()), ("rmse_min", arr.min()), ("rmse_max", arr.max())):
        got = _number(data[key])
        if got is None or not math.isclose(got, float(expected), rel_tol=1e-6, abs_tol=1e-9):
            return Missing(Path(path), f"{key} {data[key]!r} disagrees with rmse_per_shape ({float(expected):.6g})")
    notes: list[str] = []
    return Evaluation(
        name=name,
        path=Path(path),
        material=material,
        rmse_per_shape=tuple(float(v) for v in arr),
        random=_random_stats(data.get("random"), notes),
        inversion_success=_number(data.get("inversion_success")),
        final_shapes=_final_shapes(data.get("final_shapes"), notes),
        notes=tuple(notes),
    )


def read_tracking(path: Path) -> dict[str, float | None] | Missing:
    """``mean_mm``, ``p95_mm``, ``max_mm``, ``fps`` of one material (``None`` where absent)."""
    data = read_json(path)
    if isinstance(data, Missing):
        return data
    out = {k: _number(data.get(k)) for k in TRACKING_KEYS}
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
HistoryReader = Callable[[Experiment, Path], "LossHistory | Missing"]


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


def mlflow_loss_history(client_factory: Callable[[], Any] | None = None) -> HistoryReader:
    """A :data:`HistoryReader` over the ``losses/*`` metrics of each run's MLflow train run.

    The run is the one ``config.json`` names (``mlflow_run_id``), else the
    latest train run of that name in the study's experiment.
    """

    def read(run: Experiment, model_dir: Path) -> LossHistory | Missing:
        from pipeline import experiment

        where = Path(f"mlflow:{run.study}/{run.name}")
        try:
            config = read_json(Path(model_dir) / TRAIN_CONFIG_FILE)
            run_id = config.get("mlflow_run_id") if isinstance(config, dict) else None
            client = (client_factory or experiment.make_client)()
            if run_id is None:
                run_id = experiment.find_run_id(run.study, run.name, stage="train")
            if run_id is None:
                return Missing(where, "no losses.csv and no MLflow train run")
            names = sorted(k for k in client.get_run(run_id).data.metrics if k.startswith("losses/"))
            history: LossHistory = {}
            for key in names:
                points = sorted(client.get_metric_history(run_id, key), key=lambda m: m.step)
                history[key.removeprefix("losses/")] = (
                    np.array([m.step for m in points], dtype=np.float64),
                    np.array([m.value for m in points], dtype=np.float64),
                )
        except Exception as exc:  # noqa: BLE001 - an unreachable store is a missing curve
            return Missing(where, f"MLflow history unavailable ({type(exc).__name__}: {exc})")
        return history if history else Missing(where, f"MLflow run {run_id} has no losses/* metrics")

    return read


# --------------------------------------------------------------------------- collected inputs


@dataclass(frozen=True)
class InputPaths:
    eval_dir: Path  # reports/eval (the mode's folder below it)
    tracking_dir: Path  # processed (<material>/tracking_metrics.json below it)
    models_dir: Path  # processed/models


@dataclass(frozen=True)
class ReportData:
    """Every input of the report, each loaded or :class:`Missing`."""

    params: ReportParams
    evaluations: dict[str, Evaluation | Missing]  # run name / baseline-<material>
    train: dict[str, dict[str, Any] | Missing]
    curves: dict[str, LossHistory | Missing]
    tracking: dict[str, dict[str, float | None] | Missing]

    @property
    def cfg(self) -> ReportConfig:
        return self.params.report

    def missing(self) -> list[tuple[str, Missing]]:
        """(what, why) of every unusable input."""
        out: list[tuple[str, Missing]] = []
        for kind, items in (
            ("evaluation", self.evaluations),
            ("training metrics", self.train),
            ("training curve", self.curves),
            ("tracking", self.tracking),
        ):
            out.extend((f"{kind} {name}", v) for name, v in items.items() if isinstance(v, Missing))
        return out

    def n_usable(self) -> int:
        groups: Iterable[Mapping[str, Any]] = (self.evaluations, self.train, self.curves, self.tracking)
        return sum(not isinstance(v, Missing) for g in groups for v in g.values())


def baseline_name(material: str) -> str:
    return f"baseline-{material}"


def collect_inputs(params: ReportParams, paths: InputPaths, history_fallback: HistoryReader | None = None) -> ReportData:
    """Load every input the report can show; none of them is required."""
    mode = params.report.mode
    evals: dict[str, Evaluation | Missing] = {}
    for material in params.materials:
        name = baseline_name(material)
        evals[name] = read_evaluation(paths.eval_dir / mode / f"{name}.json", name, material, mode)
    for run in params.experiments.values():
        evals[run.name] = read_evaluation(paths.eval_dir / mode / f"{run.name}.json", run.name, run.material, mode)
    train: dict[str, dict[str, Any] | Missing] = {}
    curves: dict[str, LossHistory | Missing] = {}
    for run in params.experiments.values():
        model_dir = paths.models_dir / run.name
        train[run.name] = read_train_metrics(model_dir / TRAIN_METRICS_FILE)
        history = read_loss_csv(model_dir / LOSS_FILE)
        # No losses.csv from a run that did train: its curve is in its MLflow run.
        if (
            isinstance(history, Missing)
            and history_fallback is not None
            and history.reason.startswith("missing")
            and model_dir.is_dir()
        ):
            history = history_fallback(run, model_dir)
        curves[run.name] = history
    tracking = {m: read_tracking(paths.tracking_dir / m / "tracking_metrics.json") for m in params.materials}
    return ReportData(params, evals, train, curves, tracking)


def check_reportable(data: ReportData) -> None:
    """DataError when not one input is usable (the report would be all "missing")."""
    if data.n_usable() == 0:
        missing = data.missing()
        first = "; ".join(str(m) for _, m in missing[:3])
        more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
        raise DataError(f"nothing to report: none of the {len(missing)} inputs is usable: {first}{more}")


# --------------------------------------------------------------------------- derived tables


def _evaluation(data: ReportData, name: str) -> Evaluation | Missing:
    return data.evaluations.get(name) or Missing(Path(name), "not an evaluated run")


def table1(data: ReportData) -> dict[str, Any]:
    """Table I as JSON: ``{material: {baseline: {mean, std, min, max}, rl: {...}, random: {...}, ...}}`` (m).

    An unusable side has ``None`` values, and its reason under ``missing``.
    """
    out: dict[str, Any] = {}
    for material, rl_run in data.cfg.rl_runs.items():
        entry: dict[str, Any] = {"random": {}, "runs": {}, "n_shapes": {}, "missing": {}}
        for side, name in (("baseline", baseline_name(material)), ("rl", rl_run)):
            ev = _evaluation(data, name)
            entry["runs"][side] = name
            if isinstance(ev, Missing):
                entry[side] = dict.fromkeys(STAT_KEYS)
                entry["random"][side] = None
                entry["n_shapes"][side] = None
                entry["missing"][side] = str(ev)
            else:
                entry[side] = ev.stats()
                entry["random"][side] = ev.random
                entry["n_shapes"][side] = len(ev.rmse_per_shape)
        out[material] = {"baseline": entry.pop("baseline"), "rl": entry.pop("rl"), **entry}
    return out


def _fmt(value: float | None, digits: int = 3) -> str:
    return "missing" if value is None else f"{value:.{digits}f}"


def _mean_std(stats: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not stats or stats.get("mean") is None:
        return "missing"
    std = stats.get("std")
    return f"{stats['mean']:.{digits}f} ± {std:.{digits}f}" if std is not None else f"{stats['mean']:.{digits}f}"


def _range(stats: Mapping[str, Any] | None, digits: int = 3) -> str:
    if not stats or stats.get("min") is None or stats.get("max") is None:
        return "missing"
    return f"[{stats['min']:.{digits}f}, {stats['max']:.{digits}f}]"


TABLE1_HEADER = (
    "DLO",
    "Baseline mean ± σ",
    "Baseline [min, max]",
    "RL mean ± σ",
    "RL [min, max]",
    "Baseline random mean ± σ",
    "RL random mean ± σ",
)


def table1_rows(table: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for material, e in table.items():
        rows.append(
            [
                f"{material} (RL: {e['runs']['rl']})",
                _mean_std(e["baseline"]),
                _range(e["baseline"]),
                _mean_std(e["rl"]),
                _range(e["rl"]),
                _mean_std(e["random"].get("baseline")),
                _mean_std(e["random"].get("rl")),
            ]
        )
    return rows


def render_table1_md(table: Mapping[str, Any], mode: str) -> str:
    """Table I as Markdown, with the reasons of missing entries below it."""
    lines = [
        f"# Table I ({mode} evaluation)",
        "",
        "RMSE (m) over the paper test sequence's shapes: mean ± population σ and [min, max]; "
        "random: over all goals of the random sequences.",
        "",
        "| " + " | ".join(TABLE1_HEADER) + " |",
        "|" + "---|" * len(TABLE1_HEADER),
    ]
    lines += ["| " + " | ".join(row) + " |" for row in table1_rows(table)]
    notes = [f"- {material} {side}: {why}" for material, e in table.items() for side, why in e["missing"].items()]
    if notes:
        lines += ["", "Missing:", *notes]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class SweepPoint:
    """One setting of a sweep: its runs' per-shape RMSEs pooled over seeds."""

    value: float  # the swept ratio or alpha
    runs: tuple[str, ...]
    rmse: tuple[float, ...]  # pooled per-shape RMSEs of the usable runs
    missing: tuple[str, ...]  # runs of this setting that are unusable

    @property
    def label_suffix(self) -> str:
        if not self.rmse:
            return "\n(missing)"
        if self.missing:
            return f"\n({len(self.runs) - len(self.missing)}/{len(self.runs)} runs)"
        return ""


def sweep_points(data: ReportData, sweep: SweepConfig, axis: Literal["ratio", "alpha"]) -> list[SweepPoint]:
    """The settings of one sweep in increasing ``axis`` order; seeds of a setting pooled."""
    by_value: dict[float, list[Experiment]] = {}
    for run in data.params.experiments.values():
        if sweep.selects(run):
            by_value.setdefault(float(getattr(run, axis)), []).append(run)
    points = []
    for value in sorted(by_value):
        runs = sorted(by_value[value], key=lambda r: (r.seed, r.name))
        rmse: list[float] = []
        missing = []
        for run in runs:
            ev = _evaluation(data, run.name)
            if isinstance(ev, Missing):
                missing.append(run.name)
            else:
                rmse.extend(ev.rmse_per_shape)
        points.append(SweepPoint(value, tuple(r.name for r in runs), tuple(rmse), tuple(missing)))
    return points


def _axis_label(axis: str, value: float) -> str:
    text = f"{value:g}"
    return f"{text}x" if axis == "ratio" else f"α={text}"


def sweep_summary_rows(points: Sequence[SweepPoint], axis: str, baseline: Evaluation | Missing) -> list[dict[str, Any]]:
    """Per-setting rows for ``dvc plots`` (usable settings only; missing ones are in the HTML/PNG)."""
    base_mean = None if isinstance(baseline, Missing) else baseline.stats()["mean"]
    rows = []
    for p in points:
        if not p.rmse:
            continue
        arr = np.asarray(p.rmse)
        rows.append(
            {
                axis: f"{p.value:g}",
                "rmse_mean": float(arr.mean()),
                "rmse_std": float(arr.std()),
                "rmse_min": float(arr.min()),
                "rmse_max": float(arr.max()),
                "n_shapes": int(arr.size),
                "n_runs": len(p.runs) - len(p.missing),
                "baseline_rmse_mean": "" if base_mean is None else base_mean,
            }
        )
    return rows


def sweep_shape_rows(points: Sequence[SweepPoint], axis: str) -> list[dict[str, Any]]:
    """One row per pooled per-shape RMSE (a scatter of the Fig. 5 box contents)."""
    return [{axis: f"{p.value:g}", "rmse": v} for p in points for v in p.rmse]


def tracking_summary(data: ReportData) -> dict[str, Any]:
    """``{material: {mean_mm, p95_mm, max_mm, fps}}`` of the usable tracking files."""
    return {m: dict(v) for m, v in data.tracking.items() if not isinstance(v, Missing)}


def run_rows(data: ReportData) -> list[dict[str, Any]]:
    """The per-run metrics table: baselines, then every training run."""
    rows = []
    for material in data.params.materials:
        rows.append(_run_row(data, baseline_name(material), None))
    for run in data.params.experiments.values():
        rows.append(_run_row(data, run.name, run))
    return rows


def _missing_text(m: Missing) -> str:
    return m.reason if m.reason.startswith("missing") else f"missing: {m.reason}"


def _run_row(data: ReportData, name: str, run: Experiment | None) -> dict[str, Any]:
    ev = _evaluation(data, name)
    row: dict[str, Any] = {
        "run": name,
        "study": run.study if run else "baseline",
        "material": run.material if run else name.removeprefix("baseline-"),
        "ratio": run.ratio if run else None,
        "alpha": run.alpha if run else None,
        "seed": run.seed if run else None,
    }
    if isinstance(ev, Missing):
        row["evaluation"] = _missing_text(ev)
        row.update(dict.fromkeys(("rmse", "random", "inversion_success")))
    else:
        row["evaluation"] = "ok" + (f" ({'; '.join(ev.notes)})" if ev.notes else "")
        row["rmse"] = ev.stats()
        row["random"] = ev.random
        row["inversion_success"] = ev.inversion_success
    if run is not None:
        tm = data.train.get(name)
        if isinstance(tm, Missing) or tm is None:
            row["training"] = _missing_text(tm) if tm else "missing"
            row["losses"] = None
            row["total_steps"] = row["train_wall_s"] = None
        else:
            row["training"] = "ok"
            row["losses"] = {k: _number(v) for k, v in tm["losses"].items()}
            row["total_steps"] = tm.get("total_steps")
            row["train_wall_s"] = _number(tm.get("wall_s"))
    return row


# --------------------------------------------------------------------------- figures


def _figure(width_in: float, height_in: float) -> Any:
    # The object API, not pyplot: no global backend or figure state.
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    return buf.getvalue()


def _placeholder(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.35", wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def plot_sweep(points: Sequence[SweepPoint], baseline: Evaluation | Missing, axis: str, title: str) -> bytes:
    """Fig. 5 panel: the baseline then one box per setting over the per-shape RMSEs; means as black dots."""
    fig = _figure(1.1 * (len(points) + 1) + 1.8, 4.0)
    ax = fig.add_subplot()
    columns: list[tuple[str, tuple[float, ...]]] = [
        (
            "Baseline" + ("\n(missing)" if isinstance(baseline, Missing) else ""),
            () if isinstance(baseline, Missing) else baseline.rmse_per_shape,
        )
    ]
    columns += [(_axis_label(axis, p.value) + p.label_suffix, p.rmse) for p in points]
    have = [(i + 1, np.asarray(v)) for i, (_, v) in enumerate(columns) if v]
    if have:
        ax.boxplot([v for _, v in have], positions=[i for i, _ in have], widths=0.6, showfliers=True)
        ax.plot([i for i, _ in have], [v.mean() for _, v in have], "ko", label="mean")
        ax.legend(loc="upper right", frameon=False)
        top = max(float(v.max()) for _, v in have)
        for i, (_, v) in enumerate(columns):
            if not v:
                ax.text(i + 1, top / 2, "missing", ha="center", va="center", rotation=90, color="tab:red")
        ax.set_ylim(bottom=0)
    else:
        _placeholder(ax, "no usable evaluations for this sweep")
    ax.set_xticks(range(1, len(columns) + 1), [c[0] for c in columns])
    ax.set_xlim(0.4, len(columns) + 0.6)
    ax.set_ylabel("RMSE (m)")
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def _draw_shape(ax: Any, shape: np.ndarray, **style: Any) -> None:
    # Top-down view from behind the robot: y across (left arm, +y, on the left), x up.
    ax.plot(shape[:, 1], shape[:, 0], **style)


def plot_final_shapes(data: ReportData, max_cols: int = 4) -> bytes:
    """Fig. 6: for each material a block of panels, one per paper-sequence goal: goal vs RL vs baseline final shapes.

    Every panel has the same limits and a 1:1 aspect, so bows compare across
    goals and materials as they are on the table.
    """
    materials = list(data.cfg.rl_runs)
    evals = {m: (_evaluation(data, data.cfg.rl_runs[m]), _evaluation(data, baseline_name(m))) for m in materials}
    usable = [e for pair in evals.values() for e in pair if isinstance(e, Evaluation)]
    n_goals = max([len(e.final_shapes) for e in usable] or [1])
    n_cols = min(max_cols, n_goals)
    rows_per = math.ceil(n_goals / n_cols)
    points = [s for e in usable for f in e.final_shapes for s in (f.goal, f.reached)]
    if points:
        allp = np.concatenate(points)
        (x_lo, y_lo), (x_hi, y_hi) = allp.min(axis=0), allp.max(axis=0)
    else:
        x_lo, x_hi, y_lo, y_hi = 0.3, 0.6, -0.3, 0.3
    pad = 0.02
    x_lim, y_lim = (x_lo - pad, x_hi + pad), (y_hi + pad, y_lo - pad)  # y decreasing: left arm (+y) on the left
    panel_w = 3.3
    panel_h = max(0.9, panel_w * (x_lim[1] - x_lim[0]) / (y_lim[0] - y_lim[1])) + 0.75
    fig = _figure(panel_w * n_cols + 0.8, panel_h * rows_per * len(materials) + 1.0)
    axes = fig.subplots(rows_per * len(materials), n_cols, squeeze=False)
    for r, material in enumerate(materials):
        rl, base = evals[material]
        shapes = {
            "RL": rl.final_shapes if isinstance(rl, Evaluation) else (),
            "baseline": base.final_shapes if isinstance(base, Evaluation) else (),
        }
        for j in range(rows_per * n_cols):
            ax = axes[r * rows_per + j // n_cols, j % n_cols]
            if j >= n_goals:
                ax.set_axis_off()
                continue
            got = {k: v[j] for k, v in shapes.items() if j < len(v)}
            if not got:
                why = ", ".join(
                    f"{k} {'has no final shapes' if isinstance(e, Evaluation) else 'missing'}"
                    for k, e in (("RL", rl), ("baseline", base))
                )
                _placeholder(ax, f"{material} shape {j + 1}: missing\n({why})")
                continue
            ref = next(iter(got.values()))
            _draw_shape(ax, ref.goal, color="black", ls="--", marker="o", ms=2.5, lw=1.2, label="goal")
            if "RL" in got:
                _draw_shape(ax, got["RL"].reached, color="tab:blue", marker=".", ms=3, lw=1.5, label="RL policy")
            if "baseline" in got:
                _draw_shape(ax, got["baseline"].reached, color="tab:orange", marker=".", ms=3, lw=1.5, label="baseline")
            errs = []
            for key, ev in (("RL", rl), ("BL", base)):
                ok = isinstance(ev, Evaluation) and j < len(ev.rmse_per_shape)
                errs.append(f"{key} {ev.rmse_per_shape[j]:.3f} m" if ok else f"{key} missing")  # type: ignore[union-attr]
            ax.set_title(f"({chr(97 + r)}) {material}, shape {j + 1} ({ref.curvature}): {', '.join(errs)}", fontsize=8)
            ax.set_xlim(*y_lim)
            ax.set_ylim(*x_lim)
            ax.set_aspect("equal", adjustable="box")
            ax.tick_params(labelsize=6)
            ax.grid(alpha=0.3)
            if j % n_cols == 0:
                ax.set_ylabel("x (m)", fontsize=7)
            if j // n_cols == rows_per - 1:
                ax.set_xlabel("y (m)", fontsize=7)
    handles, labels = [], []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), frameon=False)
    fig.suptitle(f"Final vs goal shapes of the paper test sequence ({data.cfg.mode} evaluation; top view, robot at the bottom)")
    return _png(fig)


def plot_tracking(data: ReportData) -> bytes:
    """Tracking error per material: mean, p95 and max (mm) as grouped bars; frames/s under the name."""
    from matplotlib.patches import Patch

    fig = _figure(6.0, 3.8)
    ax = fig.add_subplot()
    materials = list(data.tracking)
    width = 0.25
    keys = (("mean_mm", "mean"), ("p95_mm", "p95"), ("max_mm", "max"))
    labels = []
    for i, material in enumerate(materials):
        m = data.tracking[material]
        if isinstance(m, Missing):
            ax.text(i, 0.5, "missing", ha="center", va="center", transform=ax.get_xaxis_transform(), color="tab:red")
            labels.append(material)
            continue
        for j, (key, _) in enumerate(keys):
            x = i + (j - 1) * width
            if m.get(key) is not None:
                bars = ax.bar(x, m[key], width, color=f"C{j}")
                ax.bar_label(bars, fmt="%.1f", fontsize=7)
            else:
                ax.text(x, 0.03, "n/a", ha="center", transform=ax.get_xaxis_transform(), fontsize=7)
        labels.append(material + (f"\n{m['fps']:.0f} frames/s" if m.get("fps") is not None else ""))
    ax.set_xticks(range(len(materials)), labels)
    ax.set_xlim(-0.6, len(materials) - 0.4)
    ax.set_ylabel("tracking error (mm)")
    ax.set_title("DLO tracking error vs ground truth (per point)")
    ax.legend([Patch(color=f"C{j}") for j in range(len(keys))], [k[1] for k in keys], frameon=False, loc="upper right")
    ax.set_ylim(bottom=0, top=ax.get_ylim()[1] * 1.15)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def plot_training_curves(data: ReportData) -> bytes:
    """One panel per loss, one line per run (losses per epoch against the gradient step)."""
    curves = {k: v for k, v in data.curves.items() if not isinstance(v, Missing)}
    names = sorted({name for h in curves.values() for name in h}, key=lambda n: (n != "critic_loss", n != "actor_loss", n))
    missing = [k for k, v in data.curves.items() if isinstance(v, Missing)]
    fig = _figure(4.2 * max(len(names), 1) + 0.5, 3.8)
    if not names:
        _placeholder(fig.add_subplot(), "no training curves")
    else:
        axes = fig.subplots(1, len(names), squeeze=False)[0]
        for ax, name in zip(axes, names, strict=True):
            for i, (run, history) in enumerate(curves.items()):
                if name in history:
                    steps, values = history[name]
                    ax.plot(steps, values, color=f"C{i % 10}", marker="." if len(steps) < 30 else None, label=run)
            ax.set_title(name)
            ax.set_xlabel("gradient step")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, frameon=False)
    if missing:
        fig.suptitle(f"missing curves: {', '.join(missing)}", fontsize=8, color="tab:red")
    return _png(fig)


# --------------------------------------------------------------------------- HTML


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]], cls: str = "") -> str:
    def cell(v: Any) -> str:
        text = html.escape(str(v))
        return f'<td class="missing">{text}</td>' if str(v).startswith("missing") else f"<td>{text}</td>"

    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "\n".join("<tr>" + "".join(cell(v) for v in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>\n{body}\n</tbody></table>'


def _run_table_rows(rows: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    out = []
    for r in rows:
        evaluated = r["rmse"] is not None
        if "training" not in r:  # a baseline: nothing trained
            train_cells = [""] * 6
        elif r["training"] != "ok":
            train_cells = [r["training"], *(["missing"] * 3), "", ""]
        else:
            losses = r["losses"] or {}
            train_cells = [
                "ok",
                *(_fmt(losses.get(k), 4) for k in ("critic_loss", "actor_loss", "bc_loss")),
                "" if r["total_steps"] is None else str(r["total_steps"]),
                "" if r["train_wall_s"] is None else f"{r['train_wall_s']:.0f}",
            ]
        out.append(
            [
                r["run"],
                r["study"],
                r["material"],
                "" if r["ratio"] is None else f"{r['ratio']:g}x",
                "" if r["alpha"] is None else f"{r['alpha']:g}",
                "" if r["seed"] is None else str(r["seed"]),
                r["evaluation"],
                _mean_std(r["rmse"], 4) if evaluated else "missing",
                _range(r["rmse"], 4) if evaluated else "missing",
                _mean_std(r["random"], 4) if evaluated else "missing",
                ("n/a" if r["inversion_success"] is None else f"{r['inversion_success']:.2f}") if evaluated else "missing",
                *train_cells,
            ]
        )
    return out


RUN_TABLE_HEADER = (
    "run",
    "study",
    "material",
    "ratio",
    "α",
    "seed",
    "evaluation",
    "RMSE mean ± σ (m)",
    "[min, max] (m)",
    "random mean ± σ (m)",
    "inversion success",
    "training",
    "critic loss",
    "actor loss",
    "bc loss",
    "steps",
    "train wall (s)",
)

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;max-width:1400px;padding:0 1em;color:#222}
h1{font-size:1.6em}h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:1em 0;font-size:.9em}th,td{border:1px solid #ccc;padding:.3em .6em;text-align:left}
th{background:#f3f3f3}td.missing{color:#b00020;font-style:italic}
table.runs td{white-space:nowrap}table.runs td:nth-child(7),table.runs td:nth-child(12){white-space:normal;max-width:22em}
img{max-width:100%;border:1px solid #eee;margin:.5em 0}
pre{background:#f7f7f7;padding:1em;overflow:auto;font-size:.8em;max-height:40em}
.prov{background:#f7f7f7;padding:.6em 1em;border-left:4px solid #888}
.warn{background:#fff4e5;border-left:4px solid #e69500;padding:.6em 1em}
code{background:#f3f3f3;padding:0 .2em}
"""


@dataclass(frozen=True)
class Provenance:
    git_commit: str | None
    git_dirty: bool | None
    generated_utc: str
    mlflow_run_id: str | None = None
    params_file: str = "params.yaml"

    def commit_text(self) -> str:
        if self.git_commit is None:
            return "unknown (not a git checkout)"
        return self.git_commit + (" (dirty working tree)" if self.git_dirty else " (clean)")


@dataclass(frozen=True)
class Figures:
    """The report's PNGs, by output file name."""

    png: dict[str, bytes] = field(default_factory=dict)


FIGURE_FILES = {
    "fig5_aug_sweep.png": "Fig. 5 (left): augmentation sweep",
    "fig5_alpha_sweep.png": "Fig. 5 (right): alpha sweep",
    "fig6_final_shapes.png": "Fig. 6: final shapes",
    "tracking_error.png": "Tracking error",
    "training_curves.png": "Training curves",
}


def make_figures(data: ReportData) -> Figures:
    cfg = data.cfg
    sweep_base = _evaluation(data, baseline_name(cfg.aug_sweep.material))
    alpha_base = _evaluation(data, baseline_name(cfg.alpha_sweep.material))
    aug = sweep_points(data, cfg.aug_sweep, "ratio")
    alpha = sweep_points(data, cfg.alpha_sweep, "alpha")
    return Figures(
        {
            "fig5_aug_sweep.png": plot_sweep(
                aug, sweep_base, "ratio", f"Augmentation ratio ({cfg.aug_sweep.material}, {cfg.mode})"
            ),
            "fig5_alpha_sweep.png": plot_sweep(
                alpha, alpha_base, "alpha", f"BC regularisation α ({cfg.alpha_sweep.material}, {cfg.mode})"
            ),
            "fig6_final_shapes.png": plot_final_shapes(data),
            "tracking_error.png": plot_tracking(data),
            "training_curves.png": plot_training_curves(data),
        }
    )


def render_html(data: ReportData, table: Mapping[str, Any], figures: Figures, prov: Provenance) -> str:
    """The self-contained report page (images inline as base64)."""
    cfg = data.cfg
    missing = data.missing()
    esc = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>Offline GCRL shape control of DLOs: results report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>Offline goal-conditioned RL for DLO shape control: results</h1>",
        '<div class="prov">',
        f"<div>git commit: <code>{esc(prov.commit_text())}</code></div>",
        f"<div>generated: {esc(prov.generated_utc)} · evaluation mode: <code>{esc(cfg.mode)}</code>"
        f" · params: <code>{esc(prov.params_file)}</code>"
        + (
            f" · MLflow run: <code>{esc(prov.mlflow_run_id)}</code> (experiment <code>{esc(cfg.experiment)}</code>)"
            if prov.mlflow_run_id
            else ""
        )
        + "</div></div>",
    ]
    if missing:
        items = "".join(f"<li>{esc(what)}: <code>{esc(str(m.path))}</code>: {esc(m.reason)}</li>" for what, m in missing)
        parts.append(
            f'<div class="warn"><b>{len(missing)} input(s) missing or unusable</b> (shown as "missing" below):<ul>{items}</ul></div>'
        )
    parts += [
        "<h2>Table I: baseline vs RL policy</h2>",
        "<p>RMSE (m) over the paper test sequence's shapes (mean ± population σ, [min, max]); "
        "random: over every goal of the random sequences (same sequences for every policy).</p>",
        _table(TABLE1_HEADER, table1_rows(table)),
        "<h2>Fig. 5: augmentation and BC regularisation</h2>",
        "<p>Boxes over the per-shape RMSEs of the paper sequence (seeds of a setting pooled); black dots: means.</p>",
        _img(figures.png["fig5_aug_sweep.png"], FIGURE_FILES["fig5_aug_sweep.png"]),
        _img(figures.png["fig5_alpha_sweep.png"], FIGURE_FILES["fig5_alpha_sweep.png"]),
        "<h2>Fig. 6: final shapes</h2>",
        _img(figures.png["fig6_final_shapes.png"], FIGURE_FILES["fig6_final_shapes.png"]),
        "<h2>Tracking error</h2>",
        _img(figures.png["tracking_error.png"], FIGURE_FILES["tracking_error.png"]),
        _table(
            ("material", "mean (mm)", "p95 (mm)", "max (mm)", "frames/s"),
            (
                [m, "missing", "missing", "missing", "missing"]
                if isinstance(v, Missing)
                else [m, *(_fmt(v.get(k), 2 if k != "fps" else 1) for k in TRACKING_KEYS)]
                for m, v in data.tracking.items()
            ),
        ),
        "<h2>Training curves</h2>",
        _img(figures.png["training_curves.png"], FIGURE_FILES["training_curves.png"]),
        "<h2>Per-run metrics</h2>",
        _table(RUN_TABLE_HEADER, _run_table_rows(run_rows(data)), "runs"),
        "<h2>Parameters</h2>",
        "<p>Resolved <code>report</code> config:</p>",
        f"<pre>{esc(yaml.safe_dump(to_dict(cfg), sort_keys=False))}</pre>",
        f"<p>The params file (<code>{esc(prov.params_file)}</code>) as parsed:</p>",
        f'<pre id="params">{esc(yaml.safe_dump(data.params.raw, sort_keys=False))}</pre>',
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------- writing


def _csv_bytes(rows: Sequence[Mapping[str, Any]], header: Sequence[str]) -> bytes:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(header), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue().encode()


def _curve_rows(history: LossHistory) -> tuple[list[str], list[dict[str, Any]]]:
    names = sorted(history)
    by_step: dict[float, dict[str, Any]] = {}
    for name in names:
        for s, v in zip(*history[name], strict=True):
            by_step.setdefault(float(s), {"step": int(s)})[name] = float(v)
    return ["step", *names], [by_step[s] for s in sorted(by_step)]


def plot_files(data: ReportData) -> dict[str, bytes]:
    """CSV files for ``dvc plots``, by path relative to ``plots/``."""
    cfg = data.cfg
    files: dict[str, bytes] = {}
    sweeps: tuple[tuple[str, SweepConfig, Literal["ratio", "alpha"]], ...] = (
        ("aug_sweep", cfg.aug_sweep, "ratio"),
        ("alpha_sweep", cfg.alpha_sweep, "alpha"),
    )
    for name, sweep, axis in sweeps:
        points = sweep_points(data, sweep, axis)
        base = _evaluation(data, baseline_name(sweep.material))
        header = [axis, "rmse_mean", "rmse_std", "rmse_min", "rmse_max", "n_shapes", "n_runs", "baseline_rmse_mean"]
        files[f"{name}.csv"] = _csv_bytes(sweep_summary_rows(points, axis, base), header)
        files[f"{name}_shapes.csv"] = _csv_bytes(sweep_shape_rows(points, axis), [axis, "rmse"])
    combined: list[dict[str, Any]] = []
    all_names: set[str] = set()
    for run, history in data.curves.items():
        if isinstance(history, Missing):
            continue
        header, rows = _curve_rows(history)
        files[f"training/{run}.csv"] = _csv_bytes(rows, header)
        all_names.update(header[1:])
        combined.extend({"run": run, **r} for r in rows)
    files["training_curves.csv"] = _csv_bytes(combined, ["run", "step", *sorted(all_names)])
    return files


def _replace_dir(target: Path, files: Mapping[str, bytes]) -> None:
    """Make ``target`` hold exactly ``files``: built aside, then swapped in."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}."))
    try:
        for rel, content in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(content)
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.old."))
            os.replace(target, old / target.name)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def manifest(data: ReportData, prov: Provenance) -> dict[str, Any]:
    """Resolved config, provenance and the status of every input (``reports/report_manifest.json``)."""
    inputs: dict[str, Any] = {}
    for kind, items in (
        ("evaluations", data.evaluations),
        ("training", data.train),
        ("curves", data.curves),
        ("tracking", data.tracking),
    ):
        inputs[kind] = {name: (f"{_missing_text(v)} ({v.path})" if isinstance(v, Missing) else "ok") for name, v in items.items()}
    return {
        "report": to_dict(data.cfg),
        "experiments": {k: to_dict(v) for k, v in data.params.experiments.items()},
        "materials": list(data.params.materials),
        "git_commit": prov.git_commit,
        "git_dirty": prov.git_dirty,
        "generated_utc": prov.generated_utc,
        "mlflow_run_id": prov.mlflow_run_id,
        "inputs": inputs,
        "n_missing": len(data.missing()),
    }


def write_report(data: ReportData, out_dir: Path, prov: Provenance) -> list[Path]:
    """Write every report output into ``out_dir``; returns their paths (plots/ as one folder)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = table1(data)
    figures = make_figures(data)
    written = []

    def put(name: str, content: bytes) -> None:
        atomic_write_bytes(out_dir / name, content)
        written.append(out_dir / name)

    put("table1.md", render_table1_md(table, data.cfg.mode).encode())
    atomic_write_json(out_dir / "table1.json", table)
    written.append(out_dir / "table1.json")
    atomic_write_json(out_dir / "tracking.json", tracking_summary(data))
    written.append(out_dir / "tracking.json")
    for name, png in figures.png.items():
        put(name, png)
    _replace_dir(out_dir / "plots", plot_files(data))
    written.append(out_dir / "plots")
    atomic_write_json(out_dir / "report_manifest.json", manifest(data, prov))
    written.append(out_dir / "report_manifest.json")
    put("index.html", render_html(data, table, figures, prov).encode())
    return written


def table1_metrics(table: Mapping[str, Any]) -> dict[str, float]:
    """Table I as flat MLflow metrics (``table1/soft/rl_mean``...), usable values only."""
    out = {}
    for material, e in table.items():
        for side in ("baseline", "rl"):
            for k in STAT_KEYS:
                if e[side][k] is not None:
                    out[f"table1/{material}/{side}_{k}"] = float(e[side][k])
            rand = e["random"].get(side) or {}
            if rand.get("mean") is not None:
                out[f"table1/{material}/{side}_random_mean"] = float(rand["mean"])
    return out


def now_utc() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
