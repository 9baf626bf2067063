# Paper-scale preset (Laezza et al., §IV-A): 1000 training episodes per material,
# 1e6 TD3+BC gradient steps per run, the full alpha sweep. Apply with
#   python -m pipeline.tools.preset paper --repro      # in .presets/paper/
# and train on a GPU machine (set train.execution.device: cuda, train.execution.torch_threads: 0).
# The held-out pool is 40 episodes rather than the paper's 10, so that balanced
# straight/convex/concave sequences can be drawn from it (random sequences).
# As in the default (not in the paper), 40 validation episodes before the test
# pool are held out of training for choosing alpha and the baseline's (k, gain).
collect:
  n_episodes: 1080
ratios: [1, 2, 4, 6, 8]
ingest:
  n_test_episodes: 40
  n_val_episodes: 40
train:
  td3plusbc:
    n_steps: 1000000
    n_steps_per_epoch: 10000
    checkpoint_every_steps: 50000
  execution:
    device: cpu
    torch_threads: 0
evaluate:
  n_random_sequences: 20
  n_random_sequences_robot: 2
  n_single_goals: 0
experiments:
  soft-1x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 1, alpha: 2.5, seed: 0, strategy: intra}
  soft-2x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 2, alpha: 2.5, seed: 0, strategy: intra}
  soft-4x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 4, alpha: 2.5, seed: 0, strategy: intra}
  soft-6x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 6, alpha: 2.5, seed: 0, strategy: intra}
  soft-8x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 8, alpha: 2.5, seed: 0, strategy: intra}
  soft-8x-a0p1-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 0.1, seed: 0, strategy: intra}
  soft-8x-a0p3-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 0.3, seed: 0, strategy: intra}
  soft-8x-a1p0-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 1.0, seed: 0, strategy: intra}
  soft-8x-a1p5-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 1.5, seed: 0, strategy: intra}
  soft-8x-a2p0-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 2.0, seed: 0, strategy: intra}
  soft-8x-a3p0-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 3.0, seed: 0, strategy: intra}
  soft-8x-a3p5-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 3.5, seed: 0, strategy: intra}
  soft-8x-sel-s1: {study: table1, material: soft, ratio: 8, alpha: select, seed: 1, strategy: intra}
  soft-8x-sel-s2: {study: table1, material: soft, ratio: 8, alpha: select, seed: 2, strategy: intra}
  elastic-8x-a0p3-s0: {study: elastic, material: elastic, ratio: 8, alpha: 0.3, seed: 0, strategy: intra}
  elastic-8x-a1p0-s0: {study: elastic, material: elastic, ratio: 8, alpha: 1.0, seed: 0, strategy: intra}
  elastic-8x-a2p5-s0: {study: elastic, material: elastic, ratio: 8, alpha: 2.5, seed: 0, strategy: intra}
  elastic-8x-a3p0-s0: {study: elastic, material: elastic, ratio: 8, alpha: 3.0, seed: 0, strategy: intra}
  elastic-8x-sel-s1: {study: table1, material: elastic, ratio: 8, alpha: select, seed: 1, strategy: intra}
  elastic-8x-sel-s2: {study: table1, material: elastic, ratio: 8, alpha: select, seed: 2, strategy: intra}
train_groups:
  soft-1: {material: soft, ratio: 1}
  soft-2: {material: soft, ratio: 2}
  soft-4: {material: soft, ratio: 4}
  soft-6: {material: soft, ratio: 6}
  soft-8: {material: soft, ratio: 8}
  elastic-8: {material: elastic, ratio: 8}
robot_runs:
  soft-8x-sel-s1: {material: soft, ratio: 8}
  elastic-8x-sel-s1: {material: elastic, ratio: 8}
