# Data-scale profile (issue 11, item 6: a learning curve over the number of
# training episodes). Soft only, 1040 episodes (1000 train + the same 40
# held-out test episodes at the end), collected without rendering and
# tracked from the sim's ground truth, so that 1000 episodes fit the CPU:
#
#   python -m pipeline.tools.preset data_curve --repro -- track@soft     # in .presets/data_curve/
#   python benchmarks/data_curve.py --root .presets/data_curve --counts 90 250 1000
#
# The curve trains on the first N training episodes of this one collection,
# so every point has the same test goals, protocol, seeds and step budget.
collect:
  n_episodes: 1040
  camera: false
  progress: false
ingest:
  n_test_episodes: 40
  n_val_episodes: 0       # benchmarks/data_curve.py and selection_goals.py split the training episodes themselves
  require_camera: false
track:
  source: ground_truth
