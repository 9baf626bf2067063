"""The side effects at the stages' edges: the command line, MLflow and Rerun.

Module map
----------
* :mod:`~pipeline.edges.cli`: the shared parser and :func:`~pipeline.edges.cli.run_stage` (one-line
  errors, exit codes) of the thin scripts in ``stages/``;
* :mod:`~pipeline.edges.mlflow_runs`: one MLflow run per stage invocation, with retries and input digests;
* :mod:`~pipeline.edges.evaluation_stage`: the command line and MLflow edge of the evaluation stages;
* :mod:`~pipeline.edges.rerun_viz`: Rerun recordings of evaluations and dataset episodes.

The library below takes what these make as arguments, so it is tested without them.
"""
