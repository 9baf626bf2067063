"""Sweeps of DVC experiments on a Ray cluster (issue 14; docs/cluster.md).

One module per concept, the submitting side first:

* ``spec``: ``-S`` overrides and sweep files -> named experiments with resources;
* ``remotes``: the git and DVC remotes as every node sees them, experiment refs;
* ``driver``: plan (checks, no Ray), submit and wait, collect (``dvc exp pull``);
* ``board``: progress shared by the tasks (a Ray actor) and shown by the driver;
* ``task``: one experiment on a node: clone, pull, ``dvc exp run``, push data then ref;
* ``procs`` and ``watchdog``: running git/DVC, and taking an attempt's processes
  down with the Ray worker that started them.

Only ``driver`` imports Ray, and only when it connects: the rest (and the
tests of it) need no cluster. Nothing here is imported by a DVC stage.
"""
