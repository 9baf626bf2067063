# Parameters of every DVC stage, one section per stage (DVC tracks each section
# a stage lists under `params:` in dvc.yaml). Typed and range-checked by the
# dataclasses in pipeline/ before any work starts; an unknown key is an error.

materials: [soft, elastic]
ratios: [1, 4, 8]             # augmentation ratios: dvc.yaml matrix augment@<material>-<ratio> (paper: 1 2 4 6 8, profiles/paper.yaml)

sim:                          # pipeline/rig/sim.py SimConfig
  length_m: 0.55
  diameter_m: 0.01
  n_segments: 18              # cable bodies; 18 keeps the sim ~25x real time per core
  timestep_s: 0.005
  table_friction: 0.6
  weld_solref_s: 0.01
  grip_mass_kg: 0.2
  materials:
    soft:                     # red rope
      bend_pa: 1.0e+6
      twist_pa: 4.0e+5
      damping: 0.005
      rgba: [0.8, 0.08, 0.08, 1.0]
      density_kg_m3: 1100.0
    elastic:                  # yellow cord: 10x stiffer in bending, more damped
      bend_pa: 1.0e+7
      twist_pa: 4.0e+6
      damping: 0.02
      rgba: [0.95, 0.85, 0.1, 1.0]
      density_kg_m3: 1100.0
  camera:                     # top-down RGB-D, RealSense D435 424x240 mode
    width: 424
    height: 240
    fovy_deg: 43.6
    position: [0.45, 0.0, 0.75]
    depth_noise_m: 0.0
    jpeg_quality: 90

rig:                          # pipeline/rig/robot.py RigConfig
  max_gripper_distance_m: 0.545  # the command layer's stretch limit (pipeline/rig/command.py), < the 0.55 m DLO: for every policy and collection
  start_x_m: 0.5              # the start of every session and sequence: the DLO straight along x = 0.5 m,
  start_settle_s: 3.0         # the grippers moved to the stretch limit and held this long: the rope buckles ~3 cm, then rests
  workspace:                  # paper §IV-A safe workspace W_k
    x: [0.3, 0.6]
    y_left: [0.1, 0.3]
    y_right: [-0.3, -0.1]
    yaw: [-0.7853981634, 0.7853981634]
  control:                    # motion law (rate-limited reference, keeps its speed when retargeted) + 50 Hz PD velocity controller
    rate_hz: 50.0
    kp: 4.0
    kd: 0.2
    max_speed_mps: 0.15
    max_yaw_rate_rps: 0.8
    nominal_speed_mps: 0.02   # the reference's speed: a target arrives at distance / this, sent once or in steps
    nominal_yaw_rate_rps: 0.12

logs:                         # pipeline/rawlog/contract.py LogConfig: the MCAP topic contract
  rate_hz: 20.0
  camera_rate_hz: 10.0
  chunk_size_bytes: 4194304
  topics:
    left_pose: /yumi/left/pose
    right_pose: /yumi/right/pose
    left_cmd: /yumi/left/pose_desired
    right_cmd: /yumi/right/pose_desired
    color: /camera/color/image_raw/compressed
    depth: /camera/aligned_depth_to_color/image_raw
    camera_info: /camera/color/camera_info
    tf_static: /tf_static
    ground_truth: /dlo/centreline_gt
    events: /episode/event

collect:                      # pipeline/collect/collection.py CollectConfig (paper §III-C)
  n_episodes: 170             # 90 train + 40 validation + 40 held-out test; paper preset: 1080
  seed: 0
  sessions: 2                 # independent chains, each from a fresh (straight) rig: episodes in contiguous blocks
  workers: 2                  # processes recording sessions in parallel; the output does not depend on it
  p_left: 0.25
  p_right: 0.25
  p_both: 0.15
  p_inversion: 0.2            # more inversions than the paper's 0.1: test pools with both bow signs (docs/rig.md)
  p_stretch: 0.15             # both grippers to the stretch limit, small yaws: the straight goals of the balanced classes
  settle_s: 1.0               # after the last motion, to the next point of the target_period_s grid
  target_period_s: 0.5        # an episode's later targets and its end lie on this grid: evaluate.policy_rate_hz's period, so `replay` reproduces it
  max_motion_s: 30.0
  min_gripper_distance_m: 0.25     # the maximum is rig.max_gripper_distance_m (the command layer's)
  fov_margin_m: 0.03
  camera: true                # false: no camera topics, ~4x faster (for track.source: ground_truth; profiles/data_curve.yaml)
  progress: true

ingest:                       # pipeline/ingest/config.py IngestConfig
  fps: 10.0                   # the paper down-samples 20 Hz to 10 Hz
  n_test_episodes: 40         # held-out test pool: the last episodes (paper: last 10), large enough
                              # for balanced straight/convex/concave sequences
  n_val_episodes: 40          # validation pool just before the test pool: when > 0, alpha and the baseline's
                              # (k, gain) are chosen on its goals, not on training goals (docs/results.md)
  min_train_episodes: 2       # refuse a split that leaves fewer episodes than this to train on
  max_state_gap_s: 0.5
  min_episode_frames: 10
  max_camera_age_s: 0.15
  interp_tol_s: 0.01
  require_camera: true

track:                        # pipeline/tracking/config.py TrackConfig
  source: camera              # camera | ground_truth (the sim's centreline, for ablations)
  workers: 2                  # processes; contiguous episode blocks, later blocks re-initialise
  max_lost_fraction: 0.5      # skip an episode whose DLO is not found in more frames than this

tracker:                      # pipeline/tracking/config.py TrackerConfig (paper §III-A: M = 30, N = 18)
  hsv:
    soft:
      hue: [170, 10]
      sat: [120, 255]
      val: [50, 255]
    elastic:
      hue: [15, 40]
      sat: [120, 255]
      val: [80, 255]
  length_m: 0.55
  radius_m: 0.005
  n_sections: 30
  n_points: 18
  lattice_half_width_m: 0.006
  ref_spacing_m: 0.005
  ref_arc_samples: 5
  voxel_m: 0.003
  depth_range_m: [0.1, 3.0]
  z_range_m: [-0.01, 0.03]
  iterations: 6
  converge_m: 0.0002
  data_weight: 0.5
  gripper_weight: 50.0
  plane_weight: 0.05
  match_max_m: 0.006
  min_points: 40
  residual_quantile: 0.95
  reinit_residual_m: 0.005
  residual_max_m: 0.008
  reinit_link_m: 0.01
  jump_max_m: 0.02
  jump_window: 5
  max_gap_frames: 5
  smoothing_frames: 1

augment:                      # pipeline/dataset/relabel.py AugmentConfig (paper §III-C)
  strategy: intra             # intra | inter | mixed
  seed: 0
  min_cut_frames: 3
  max_future_episodes: 3
  relabel_actions: recorded   # recorded (paper, HER: goals and rewards only) | cut_pose (actions of a cut episode = pose at the cut)

train:                        # pipeline/train/config.py TrainConfig, shared by every train@<group>
  td3plusbc:                  # TD3PlusBCHyperparams: what a run learns (its fingerprint); d3rlpy TD3PlusBCConfig names
    n_steps: 6000             # paper: 1e6 (profiles/paper.yaml); 8000 before issue 25 (rollout seeds, planner: the 60 min budget; 3k-20k steps learn alike, docs/benchmarks.md)
    n_steps_per_epoch: 500
    checkpoint_every_steps: 1000  # a multiple of n_steps_per_epoch (a resume then logs the same epoch means)
    batch_size: 256
    gamma: 0.95
    actor_learning_rate: 1.0e-4
    critic_learning_rate: 1.0e-4
    adam_betas: [0.9, 0.999]
    adam_eps: 1.0e-8
    hidden_units: 256         # D2RL: 4 x 256, ReLU, batch norm, dropout 0.5
    n_layers: 4
    batch_norm: true
    dropout: 0.5
    tau: 0.005
    n_critics: 2
    target_smoothing_sigma: 0.2
    target_smoothing_clip: 0.5
    update_actor_interval: 2
  execution:                  # RunExecution: how the runs are computed (not in the learning config)
    backend: stacked          # stacked: a group's runs in one process (pipeline/train/stacked); d3rlpy: one by one
    precision: auto           # stacked: auto = bf16 where the CPU/GPU multiplies bf16 natively (AMX here), else fp32
    device: cpu
    torch_threads: 0          # 0: every core (shared by the workers below); d3rlpy is fastest at 1
    workers: 2                # stacked on CPU: a group's runs split over this many processes (same bits as 1; an odd group on 2 hands one run over half way)
    keep_checkpoints: false

# The runs, one evaluate_sim@<key> stage each, trained by train@<material>-<ratio>
# (train_groups). Keys are free-form run names without dots (DVC's `-S` splits
# keys on dots: `p` stands for the decimal point). `alpha: select`: the alpha
# its group chooses on selection goals (validation; training goals where
# ingest.n_val_episodes is 0, never test) among the group's numeric-alpha runs
# (processed/models/<group>/selection.json); Table I pools, per material, the
# runs at that alpha, one per seed (seed 0 from the sweep, seeds 1-2 here).
# 1. augmentation sweep on soft at alpha 2.5 (Fig. 5 left); 2. alpha sweep on
# soft 8x (Fig. 5 right; its 2.5 point is soft-8x-a2p5-s0), with the low
# values the short default budget favours; 3. the same alpha grid on elastic 8x.
experiments:
  soft-1x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 1, alpha: 2.5, seed: 0, strategy: intra}
  soft-4x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 4, alpha: 2.5, seed: 0, strategy: intra}
  soft-8x-a2p5-s0: {study: aug_sweep, material: soft, ratio: 8, alpha: 2.5, seed: 0, strategy: intra}
  soft-8x-a0p1-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 0.1, seed: 0, strategy: intra}
  soft-8x-a0p3-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 0.3, seed: 0, strategy: intra}
  soft-8x-a1p0-s0: {study: alpha_sweep, material: soft, ratio: 8, alpha: 1.0, seed: 0, strategy: intra}
  soft-8x-sel-s1: {study: table1, material: soft, ratio: 8, alpha: select, seed: 1, strategy: intra}
  soft-8x-sel-s2: {study: table1, material: soft, ratio: 8, alpha: select, seed: 2, strategy: intra}
  elastic-8x-a0p1-s0: {study: elastic, material: elastic, ratio: 8, alpha: 0.1, seed: 0, strategy: intra}
  elastic-8x-a0p3-s0: {study: elastic, material: elastic, ratio: 8, alpha: 0.3, seed: 0, strategy: intra}
  elastic-8x-a1p0-s0: {study: elastic, material: elastic, ratio: 8, alpha: 1.0, seed: 0, strategy: intra}
  elastic-8x-a2p5-s0: {study: elastic, material: elastic, ratio: 8, alpha: 2.5, seed: 0, strategy: intra}
  elastic-8x-sel-s1: {study: table1, material: elastic, ratio: 8, alpha: select, seed: 1, strategy: intra}
  elastic-8x-sel-s2: {study: table1, material: elastic, ratio: 8, alpha: select, seed: 2, strategy: intra}

# train@<group>: every run on one dataset, in one process (pipeline/train/groups.py).
# The key must be the dataset's name, <material>-<ratio>.
train_groups:
  soft-1: {material: soft, ratio: 1}
  soft-4: {material: soft, ratio: 4}
  soft-8: {material: soft, ratio: 8}
  elastic-8: {material: elastic, ratio: 8}

evaluate:                     # pipeline/evaluation/config.py EvaluateConfig (paper §IV-A testing procedure)
  hold_s: 5.0                 # each goal held 5 s; 8 goals = 40 s without reset
  n_shapes: 8                 # 2 straight, 3 convex, 3 concave
  sequence_pattern: [convex, concave, straight, convex, concave, straight, convex, concave]
  policy_rate_hz: 2.0         # policy queried at 2 Hz; the controller runs at 50 Hz
  n_random_sequences: 2       # sim mode, beyond the paper: random balanced sequences and orders (6 before rollout seeds)
  n_random_sequences_robot: 0 # robot mode renders and tracks online: paper, inversion and single only
  orders_per_set: 2           # each random goal set is run in this many random orders
  seed: 0
  straight_tol_m: 0.01        # "straight": every point within straight_sag_m + this of the chord (pipeline/core/shape.py shape_class)
  straight_sag_m: 0.03        # the sag the stretch limit leaves a 0.55 m rope at 0.545 m (docs/evaluation.md): straight is relative to it
  s_shape_ratio: 0.25         # both excursions >= straight_tol_m, the smaller >= this share of the larger: "s_shape"
  class_shortfall: error      # a balanced class short of goals: error (s_shape_stand_in: nearest S-shapes stand in)
  protocols: [paper, inversion, random, single, from_source]   # test-goal evaluations of Table I's policies
  selection_protocols: [paper, inversion]         # selection-goal evaluations that tune k/gain and choose alpha
  sweep_protocols: [paper, inversion]             # trained runs outside Table I (the Fig. 5 sweeps)
  single_hold_s: 15.0         # single protocol: each goal alone from the rig's start, long enough to arrive at 0.02 m/s
  n_single_goals: 6           # single protocol in sim mode: the first N test goals in collection order (0: all 40)
  n_single_goals_robot: 2
  n_from_source_goals: 8      # from_source (sim only): the first N test goals, each from its source episode's recorded start
  from_source_margin_s: 0.0   # a from_source goal is held its source episode's duration + this (0: the time its recorded commands took)
  rollout_seeds: 3            # every sequence of every policy, K times: seed 0 as is, r > 0 with the start perturbed
  rollout_seeds_robot: 1
  selection_rollout_seeds: 1  # on selection goals (every candidate alike)
  sweep_rollout_seeds: 1
  perturb_qvel: 0.05          # rollout seed r > 0: N(0, 0.05) on every DLO velocity DOF at the start (m/s, rad/s)
  reachable_tol_m: 0.03       # a goal the end-pose replay ends farther from than this is flagged unreachable
  sim_log_camera: false
  workers: 2                  # processes the sequences are spread over; wall time only (logs are byte-identical)

baseline:                     # pipeline/evaluation/servo.py BaselineConfig (Berenson 2013 diminishing rigidity)
  k: 1.0                      # per metre (paper: 1); baseline@<material> uses the (k, gain) tuned below
  gain: 1.0                   # 1/s
  tuning:                     # grid tuned on selection goals by baseline@<material> (reports/selection/<material>.json)
    k_per_m: [1.0, 3.0, 10.0, 30.0]
    gain: [0.5, 1.0, 2.0]
  damping: 0.05
  max_speed_mps: 0.05
  max_yaw_rate_rps: 0.3

planner:                      # pipeline/evaluation/planner.py PlannerConfig: sim_planner, the upper reference (baseline@<material>)
  n_random: 2                 # best of 8 candidates per goal: the source's recorded commands, its end poses, poses read off the
  n_via: 2                    # goal shape, hold, 2 perturbations, 2 via-then-final (stretch, yawed to the goal's side)
  pos_noise_m: 0.01
  yaw_noise_rad: 0.1
  via_share: 0.5
  via_yaw_rad: 0.6
  hold: true
  seed: 0
  protocols: [from_source]    # each candidate simulates a whole window: the planner runs from_source only (docs/evaluation.md)

# evaluate_robot@<run>: the full Fig. 2 loop (camera -> tracker -> policy) for these runs.
robot_runs:
  soft-8x-sel-s1: {material: soft, ratio: 8}
  elastic-8x-sel-s1: {material: elastic, ratio: 8}

report:                       # pipeline/report/config.py ReportConfig (Table I, Fig. 5, Fig. 6)
  mode: sim                   # evaluations from reports/eval/<mode>/
  rl_groups:                  # Table I's RL per material: the runs its train group selected (paper: 8x, alpha 3.0)
    soft: soft-8
    elastic: elastic-8
  aug_sweep: {studies: [aug_sweep], material: soft, ratio: null, alpha: 2.5}    # Fig. 5 left, by ratio (null: every ratio)
  alpha_sweep: {studies: [alpha_sweep, aug_sweep], material: soft, ratio: 8, alpha: null}  # Fig. 5 right, by alpha (null: every alpha)
  experiment: report          # MLflow experiment of the report run
  n_bootstrap: 2000           # bootstrap replicates of every Table I interval (seeds x goals)
  bootstrap_seed: 0
