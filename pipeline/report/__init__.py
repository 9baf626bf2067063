"""The paper's results, regenerated from the stages' metric files (paper §IV, Fig. 5, Fig. 6, Table I).

Contract
--------
Inputs (paths from ``dvc.yaml``, all of them files DVC tracks; nothing here
is tuned or re-run):

* ``<eval>/<mode>/<run>.json`` for every training run in params.yaml
  ``experiments`` and ``<eval>/<mode>/<policy>-<material>.json`` for
  ``baseline``, ``do_nothing`` and ``end_pose_replay``: the metric files of the
  evaluation stages (``rmse_per_shape`` over the paper protocol, its
  ``rmse_mean/std/min/max``, ``random`` statistics, ``inversion_success``,
  ``final_shapes`` with goal and reached 18x2 shapes, ``protocols`` with
  every protocol's per-goal RMSE, the end-pose replay's ``reachability``);
* ``<tracking>/<material>/tracking_metrics.json`` (``mean_mm``, ``p95_mm``,
  ``max_mm``) of the track stage (its speed is in MLflow);
* ``<models>/<group>/<run>/metrics.json`` (final losses, steps, wall time)
  and ``<models>/<group>/<run>/losses.csv`` (``step`` + one column per loss,
  per epoch) of the train stage, ``<group>`` the run's train group
  (``<material>-<ratio>``; file names from :mod:`pipeline.train.runs`);
* ``<models>/<group>/selection.json`` of every train group: the α that
  ``train@<group>`` chose on selection goals (validation where the tracked
  folder has a validation split, else training; never test) and the runs, one per seed, it
  names for it (:mod:`~pipeline.report.selection`). Table I's RL for a
  material pools exactly the runs of its ``report.rl_groups`` group's file.
  The report chooses nothing itself: it reads no selection-goal metric and no
  test metric to choose.

Outputs (:func:`write_report`, every file written atomically) under ``<out>``:
``headline.json`` (:mod:`~pipeline.report.headline`: per material RL, baseline
and do-nothing on each protocol, RL - baseline with its CI, the tracking
error; ``dvc.yaml``'s only metric, what ``dvc exp show`` lists), ``table1.md`` / ``table1.json`` (Table I, :mod:`~pipeline.report.table1`:
per material the methods ``rl`` (the selected runs' seeds pooled),
``baseline``, ``do_nothing`` and ``end_pose_replay`` on the protocols
``paper``, ``inversion``, ``random`` and ``single``: mean, std, 95%
bootstrap CI over seeds x goals, the share of the do-nothing error removed,
and ``rl_minus_baseline`` paired per goal, in metres),
``fig5_aug_sweep.png`` / ``fig5_alpha_sweep.png`` (Fig. 5: boxes over the
per-shape RMSEs, seeds of a setting pooled, means as black dots, the
baseline and the reference policies first), ``fig6_final_shapes.png`` (Fig. 6: goal, RL and
baseline final shapes of every paper-sequence goal, both materials),
``tracking_error.png`` / ``tracking.json``, ``training_curves.png``,
``plots/`` (CSV files for ``dvc plots``), ``index.html`` (all of it, images
inline, with the per-run metrics, the resolved params and the git commit) and
``report_manifest.json`` (resolved config, provenance, status of every input).

Bad input never stops the report: a file that is absent, unreadable, not
JSON or missing keys becomes a :class:`~pipeline.report.inputs.Missing`
entry, shown as "missing" (with the reason) in the tables, figures and HTML.
Only when not one input is usable does :func:`check_reportable` raise a
:class:`~pipeline.core.errors.DataError`.

Params: the ``report`` section (:class:`~pipeline.report.config.ReportConfig`),
plus ``experiments`` (:func:`pipeline.train.runs.load_experiments`) and
``materials``, all from the stage's one :class:`~pipeline.core.config.Params`.

Modules, in import order (each imports only those above it):

* :mod:`~pipeline.report.config`: ReportConfig, SweepConfig, the params loader, Provenance;
* :mod:`~pipeline.report.selection`: a train group's ``selection.json`` checked into an RlChoice;
* :mod:`~pipeline.report.inputs`: reading the metric files, Missing markers, ReportData;
* :mod:`~pipeline.report.stats`: seeds x goals matrices, bootstrap intervals, paired differences;
* :mod:`~pipeline.report.table1`: Table I as JSON and Markdown;
* :mod:`~pipeline.report.headline`: the few numbers of Table I and tracking that ``dvc exp show`` lists;
* :mod:`~pipeline.report.tables`: the Fig. 5 sweep points, tracking summary, per-run rows;
* :mod:`~pipeline.report.figures`: the matplotlib figures as PNG bytes;
* :mod:`~pipeline.report.html`: the self-contained HTML page;
* :mod:`~pipeline.report.outputs`: writing every file, the manifest, Table I as MLflow metrics.

Light on purpose: no torch, MuJoCo, OpenCV or d3rlpy (matplotlib is
imported only when a figure is drawn).
"""

from pipeline.report.config import Provenance, load_report_params
from pipeline.report.figures import FIGURE_FILES
from pipeline.report.inputs import TRACKING_FILE, InputPaths, check_reportable, collect_inputs
from pipeline.report.outputs import table1_metrics, write_report
from pipeline.report.table1 import table1

__all__ = [
    "FIGURE_FILES",
    "InputPaths",
    "Provenance",
    "TRACKING_FILE",
    "check_reportable",
    "collect_inputs",
    "load_report_params",
    "table1",
    "table1_metrics",
    "write_report",
]
