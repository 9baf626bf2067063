"""Commands that are not DVC stages (``python -m pipeline.tools.<name>``).

Module map
----------
* :mod:`~pipeline.tools.preset`: parameter profiles, ``profiles/<name>.yaml`` merged over ``params.yaml``, run in ``.presets/<name>/``;
* :mod:`~pipeline.tools.check_params`: the whole ``params.yaml`` checked before ``dvc repro`` (scripts/repro.sh, the sweep);
* :mod:`~pipeline.tools.sweep`: a sweep of DVC experiments on a Ray cluster (:mod:`pipeline.cluster`);
* :mod:`~pipeline.tools.export_minari`: datasets exported as Minari datasets;
* :mod:`~pipeline.tools.view_episode`: one dataset episode opened in Rerun;
* :mod:`~pipeline.tools.import_graph`: the import graph of ``pipeline/`` and ``stages/``: each stage's
  code deps (``scripts/dvc_deps.py``) and the no-cycle check (tests/test_structure.py).
"""
