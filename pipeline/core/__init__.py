"""What every other package builds on: config, errors, files, the MDP's layout and shapes.

Module map
----------
* :mod:`~pipeline.core.config`: typed ``params.yaml`` sections (:class:`~pipeline.core.config.Params`,
  :class:`~pipeline.core.config.ConfigError` naming the dotted key);
* :mod:`~pipeline.core.names`: the one rule for material, run, group, study and experiment names;
* :mod:`~pipeline.core.errors`: the errors a stage reports as one line;
* :mod:`~pipeline.core.files`: atomic writes and content digests;
* :mod:`~pipeline.core.provenance`: the git commit and the digests of a stage's inputs;
* :mod:`~pipeline.core.mdp`: the observation and action layout (paper eq. 3);
* :mod:`~pipeline.core.workspace`: the safe workspace W_k and the pose bounds;
* :mod:`~pipeline.core.shape`: the 18x2 DLO shape, its bow and its class;
* :mod:`~pipeline.core.progress`: progress bars for a person at a terminal.

Light (no torch, MuJoCo or MLflow): every stage and the report import it.
"""
