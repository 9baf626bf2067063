"""TD3+BC training of the shape-control policies (paper §IV-A, "Training Procedure").

Module map
----------
* :mod:`~pipeline.train.config`: the ``train`` section: the algorithm's hyperparameters and how a run executes;
* :mod:`~pipeline.train.runs`: a run's spec (:class:`~pipeline.train.runs.RunSpec`, α a number or
  ``select``) and its model folder's file names;
* :mod:`~pipeline.train.groups`: train groups (the runs on one dataset) and
  :class:`~pipeline.train.groups.GroupTrainer`;
* :mod:`~pipeline.train.selection`: α chosen on selection goals (validation, else training; never test);
* :mod:`~pipeline.train.d3rlpy_backend` and :mod:`~pipeline.train.networks`: one run with d3rlpy, D2RL networks;
* :mod:`~pipeline.train.stacked`: K runs of a group trained together in one process;
* :mod:`~pipeline.train.checkpoints` and :mod:`~pipeline.train.export`: resumable checkpoints, the model folder;
* :mod:`~pipeline.train.actor`: the exported actor as data (weights file and spec), rebuilt for evaluation.

:mod:`~pipeline.train.runs` is light (no torch): the report imports it.
"""
