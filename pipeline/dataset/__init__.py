"""Episodes on disk and the goal-relabelled offline dataset built from them.

Module map
----------
* :mod:`~pipeline.dataset.episodes`: the Parquet episode schemas (raw and tracked), ``meta/info.json``
  and its train/val/test split, checked at every stage boundary;
* :mod:`~pipeline.dataset.relabel`: goal relabelling (paper §III-C, the ``augment`` section) into
  :class:`~pipeline.dataset.relabel.GoalDataset`, written and read by the augment and train stages.
"""
