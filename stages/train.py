"""DVC stage ``train@<group>``: one goal-relabelled dataset -> the TD3+BC policies of every run on it.

``python -m stages.train --params params.yaml --group soft-8
--dataset processed/datasets/soft-8 --tracked processed/soft/tracked
--out processed/models/soft-8 --checkpoints processed/checkpoints/soft-8``

The group's runs are the ``experiments`` entries on this dataset
(:mod:`pipeline.train.groups`). Shared hyperparameters come from
``train.td3plusbc``, how they run from ``train.execution``
(:class:`pipeline.train.config.TrainConfig`; ``train.execution.backend``
``stacked`` trains a phase's runs in one process, ``d3rlpy`` one after
another), the workspace bounds from ``rig.workspace``, each run's own values
from its ``experiments.<run>`` entry. Runs with ``alpha: select`` are
trained after the others, at the α chosen on the selection goals of
``--tracked`` (``selection.json``): its ``split.val`` episodes where it has a
validation split, else its ``split.train`` ones; never a test goal.
``--tracked`` is read only then, and only those episodes.

Outputs: ``<out>/<run>/`` per run (policy_weights.npz, policy.pt, model.d3, config.json,
metrics.json, losses.csv; selection_goals.json for a selection candidate) and
``<out>/selection.json``. A run whose folder already holds its fingerprint
is kept (the folder is a persistent DVC output), so an edit retrains only
the runs it changes; files an older version wrote there are removed
(:data:`pipeline.train.runs.RETIRED_RUN_FILES`). Checkpoints go to ``--checkpoints`` (outside the
outputs, so a killed ``dvc repro`` resumes). MLflow: one run per trained
policy, named after it, in its study's experiment, with its per-epoch
losses and timings. No timing or MLflow id goes into a model folder (a DVC
output must be a function of its inputs): evaluations find their training
run by study and name.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.core.config import Params
from pipeline.core.errors import DataError
from pipeline.core.files import atomic_write_json
from pipeline.dataset.episodes import SchemaError
from pipeline.dataset.relabel import read_dataset
from pipeline.edges.cli import make_parser, run_stage
from pipeline.train.groups import (
    GroupTrainer,
    check_dataset_matches,
    check_train_params,
    group_runs,
    load_groups,
    remove_strays,
    resolve,
)
from pipeline.train.runs import SELECTION_FILE, TABLE_RUNS_FILE
from pipeline.train.selection import choose_alpha, selection_configs, selection_goal_scores, selection_record

log = logging.getLogger("stages.train")


def main(argv: Sequence[str] | None = None) -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--group", required=True, help="train group: its train_groups.<group> entry in params.yaml")
    parser.add_argument("--dataset", type=Path, required=True, help="processed/datasets/<group>")
    parser.add_argument(
        "--tracked",
        type=Path,
        help="processed/<material>/tracked: selection goals (split.val, else split.train) for alpha selection",
    )
    parser.add_argument("--out", type=Path, required=True, help="processed/models/<group>")
    parser.add_argument("--checkpoints", type=Path, default=None, help="default: <out>.checkpoints, next to the group folder")
    args = parser.parse_args(argv)
    params = Params.read(args.params)
    fixed, select = group_runs(params, args.group)  # refuses a group not in train_groups
    group_cfg = load_groups(params)[args.group]
    check_train_params(params)  # every train.* value, before any data is read
    checkpoints = args.checkpoints or args.out.with_name(f"{args.out.name}.checkpoints")
    if select:
        selection_configs(params, args.tracked)  # fail now, not after the fixed runs have trained
    try:
        dataset = read_dataset(args.dataset)
    except SchemaError as exc:
        raise DataError(str(exc)) from exc
    for spec in (*fixed, *select):
        check_dataset_matches(spec, args.dataset)
    trainer = GroupTrainer(params, dataset, args.dataset, args.out, checkpoints)
    trainer.train(fixed, "fixed")
    remove_strays(args.out, [r.run for r in (*fixed, *select)])
    choice = None
    episodes: list[int] = []
    protocols: tuple[str, ...] = ()
    split = "train"
    if select:
        scores, episodes, protocols, split = selection_goal_scores(params, fixed, args.out, args.tracked)
        choice = choose_alpha(fixed, scores)
        alpha = choice[0]
        print(f"{args.group}: alpha {alpha:g} chosen on {split} goals ({', '.join(f'{r.run}: {scores[r.run]}' for r in fixed)})")
        trainer.train([resolve(s, alpha) for s in select], "select")
    record: Mapping[str, Any] = selection_record(args.group, group_cfg, fixed, select, protocols, choice, episodes, split)
    atomic_write_json(args.out / SELECTION_FILE, record)
    # Which runs are Table I's, alone: evaluate_sim@<run> depends on it (a full or a sweep-point evaluation),
    # and it changes only when the membership does, not with every candidate's score.
    atomic_write_json(args.out / TABLE_RUNS_FILE, {"runs": record["runs"]})


if __name__ == "__main__":
    sys.exit(run_stage(main))
