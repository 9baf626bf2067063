# Tiny end-to-end profile: every stage on a few minutes of CPU. Run it with
# `python -m pipeline.tools.preset tiny --repro` (in .presets/tiny/); the end-to-end tests
# apply it with --in-place to a copy of the repo (tests/tiny_repo.py).
ratios: [1, 2]
collect:
  n_episodes: 12
  # One chain: the 6 held-out goals must share a curvature class for the tiny
  # 3-goal sequence (below); two sessions would end the test pool's chain
  # elsewhere. Sessions are tested in tests/test_collect.py, test_track_stage.py
  # and test_augment.py.
  sessions: 1
  progress: false
ingest:
  n_test_episodes: 6
  n_val_episodes: 0   # 12 episodes: tiny selections run on training goals (validation splits: tests/test_train_group.py)
track:
  workers: 1
train:
  td3plusbc:
    n_steps: 40
    n_steps_per_epoch: 20
    checkpoint_every_steps: 20
    hidden_units: 32
  execution:
    workers: 1   # a worker process starts slower (torch, d3rlpy) than 40 tiny steps take
experiments:
  soft-2x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 2, alpha: 2.5, seed: 0, strategy: intra}
  soft-2x-a3p0-s0: {study: alpha_sweep, material: soft, ratio: 2, alpha: 3.0, seed: 0, strategy: intra}
  soft-2x-sel-s1: {study: table1, material: soft, ratio: 2, alpha: select, seed: 1, strategy: intra}
  elastic-2x-a3p0-s0: {study: elastic, material: elastic, ratio: 2, alpha: 3.0, seed: 0, strategy: intra}
  elastic-2x-sel-s1: {study: table1, material: elastic, ratio: 2, alpha: select, seed: 1, strategy: intra}
train_groups:
  soft-2: {material: soft, ratio: 2}
  elastic-2: {material: elastic, ratio: 2}
evaluate:
  workers: 1   # tiny sequences end before a worker process has started (tests/test_evaluate.py runs 2)
  hold_s: 1.0
  n_shapes: 3
  # Six test goals per material cannot hold every class, and which ones they hold moves with any
  # change to the rig: the tiny profile calls every goal straight (within 20 cm of its chord) and
  # runs straight sequences. Classes are tested in tests/test_evaluation_protocol.py.
  sequence_pattern: [straight, straight, straight]
  straight_tol_m: 0.2
  n_random_sequences: 2
  n_random_sequences_robot: 0
  n_single_goals: 2
  n_single_goals_robot: 1
  single_hold_s: 2.0
  n_from_source_goals: 2
  rollout_seeds: 2      # the mechanism at the least cost (the default runs 3)
baseline:
  tuning: {k_per_m: [1.0, 10.0], gain: [1.0]}
planner:
  n_random: 1
  n_via: 1
robot_runs:
  soft-2x-sel-s1: {material: soft, ratio: 2}
report:
  rl_groups:
    soft: soft-2
    elastic: elastic-2
  alpha_sweep: {studies: [alpha_sweep, aug_sweep], material: soft, ratio: 2}
