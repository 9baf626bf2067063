stages:
  collect:
    foreach: ${materials}
    do:
      cmd: python -m stages.collect --material '${item}' --out 'raw/sim/${item}'
      deps:
      - stages/__init__.py
      - stages/collect.py
      - pipeline/__init__.py
      - pipeline/collect/__init__.py
      - pipeline/collect/collection.py
      - pipeline/collect/sessions.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/names.py
      - pipeline/core/progress.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/rawlog/__init__.py
      - pipeline/rawlog/contract.py
      - pipeline/rawlog/ros2_msgdefs.json
      - pipeline/rig/__init__.py
      - pipeline/rig/command.py
      - pipeline/rig/control.py
      - pipeline/rig/robot.py
      - pipeline/rig/sim.py
      - pipeline/train/__init__.py
      - pipeline/train/runs.py
      params:
      - sim
      - rig
      - logs
      - collect
      outs:
      - raw/sim/${item}:
          persist: true

  ingest:
    foreach: ${materials}
    do:
      cmd: python -m stages.ingest --material '${item}' --source 'raw/sim/${item}' --out 'processed/${item}'
      deps:
      - stages/__init__.py
      - stages/ingest.py
      - pipeline/__init__.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/mdp.py
      - pipeline/core/names.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/dataset/__init__.py
      - pipeline/dataset/episodes.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/ingest/__init__.py
      - pipeline/ingest/align.py
      - pipeline/ingest/config.py
      - pipeline/ingest/ingestion.py
      - pipeline/ingest/output.py
      - pipeline/ingest/quality.py
      - pipeline/ingest/sources.py
      - pipeline/rawlog/__init__.py
      - pipeline/rawlog/contract.py
      - pipeline/rawlog/ros2_msgdefs.json
      - pipeline/train/__init__.py
      - pipeline/train/runs.py
      - raw/sim/${item}
      params:
      - logs
      - ingest
      outs:
      - processed/${item}/episodes
      - processed/${item}/meta
      - processed/${item}/quality.json

  track:
    foreach: ${materials}
    do:
      cmd: python -m stages.track --material '${item}' --episodes 'processed/${item}/episodes' --out 'processed/${item}/tracked' --metrics 'processed/${item}/tracking_metrics.json'
      deps:
      - stages/__init__.py
      - stages/track.py
      - pipeline/__init__.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/mdp.py
      - pipeline/core/names.py
      - pipeline/core/progress.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/dataset/__init__.py
      - pipeline/dataset/episodes.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/tracking/__init__.py
      - pipeline/tracking/config.py
      - pipeline/tracking/episodes.py
      - pipeline/tracking/lattice.py
      - pipeline/tracking/perception.py
      - pipeline/tracking/postprocess.py
      - pipeline/tracking/tracker.py
      - pipeline/train/__init__.py
      - pipeline/train/runs.py
      - processed/${item}/episodes
      - processed/${item}/meta
      params:
      - track
      - tracker
      outs:
      - processed/${item}/tracked
      - processed/${item}/tracking_metrics.json

  augment:
    matrix:
      material: ${materials}
      ratio: ${ratios}
    cmd: python -m stages.augment --material '${item.material}' --ratio '${item.ratio}' --tracked 'processed/${item.material}/tracked' --out 'processed/datasets/${item.material}-${item.ratio}'
    deps:
    - stages/__init__.py
    - stages/augment.py
    - pipeline/__init__.py
    - pipeline/core/__init__.py
    - pipeline/core/config.py
    - pipeline/core/digests.py
    - pipeline/core/errors.py
    - pipeline/core/files.py
    - pipeline/core/mdp.py
    - pipeline/core/names.py
    - pipeline/core/progress.py
    - pipeline/core/provenance.py
    - pipeline/core/shape.py
    - pipeline/core/workspace.py
    - pipeline/dataset/__init__.py
    - pipeline/dataset/episodes.py
    - pipeline/dataset/relabel.py
    - pipeline/edges/__init__.py
    - pipeline/edges/cli.py
    - pipeline/edges/mlflow_runs.py
    - pipeline/train/__init__.py
    - pipeline/train/runs.py
    - processed/${item.material}/tracked
    params:
    - augment
    outs:
    - processed/datasets/${item.material}-${item.ratio}

  export_minari:
    foreach: ${report.rl_groups}   # material -> Table I's train group (its dataset)
    do:
      cmd: python -m stages.export_minari --material '${key}' --dataset 'processed/datasets/${item}' --tracked 'processed/${key}/tracked' --out 'processed/minari/${key}'
      deps:
      - stages/__init__.py
      - stages/export_minari.py
      - pipeline/__init__.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/mdp.py
      - pipeline/core/names.py
      - pipeline/core/progress.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/dataset/__init__.py
      - pipeline/dataset/episodes.py
      - pipeline/dataset/relabel.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/interop/__init__.py
      - pipeline/interop/minari.py
      - pipeline/interop/registration.py
      - pipeline/train/__init__.py
      - pipeline/train/runs.py
      - processed/datasets/${item}
      - processed/${key}/tracked
      outs:
      - processed/minari/${key}

  train:
    foreach: ${train_groups}
    do:
      cmd: >-
        python -m stages.train --group '${key}'
        --dataset 'processed/datasets/${key}' --tracked 'processed/${item.material}/tracked'
        --out 'processed/models/${key}' --checkpoints 'processed/checkpoints/${key}'
      deps:
      - stages/__init__.py
      - stages/train.py
      - pipeline/__init__.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/mdp.py
      - pipeline/core/names.py
      - pipeline/core/progress.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/dataset/__init__.py
      - pipeline/dataset/episodes.py
      - pipeline/dataset/relabel.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/evaluation/__init__.py
      - pipeline/evaluation/config.py
      - pipeline/evaluation/evaluate.py
      - pipeline/evaluation/metrics.py
      - pipeline/evaluation/parallel.py
      - pipeline/evaluation/policies.py
      - pipeline/evaluation/protocol.py
      - pipeline/evaluation/rollout.py
      - pipeline/evaluation/scoring.py
      - pipeline/evaluation/servo.py
      - pipeline/evaluation/tuning.py
      - pipeline/rawlog/__init__.py
      - pipeline/rawlog/contract.py
      - pipeline/rawlog/ros2_msgdefs.json
      - pipeline/rig/__init__.py
      - pipeline/rig/command.py
      - pipeline/rig/control.py
      - pipeline/rig/robot.py
      - pipeline/rig/sim.py
      - pipeline/tracking/__init__.py
      - pipeline/tracking/config.py
      - pipeline/tracking/episodes.py
      - pipeline/tracking/lattice.py
      - pipeline/tracking/perception.py
      - pipeline/tracking/postprocess.py
      - pipeline/tracking/tracker.py
      - pipeline/train/__init__.py
      - pipeline/train/actor.py
      - pipeline/train/checkpoints.py
      - pipeline/train/config.py
      - pipeline/train/d3rlpy_backend.py
      - pipeline/train/export.py
      - pipeline/train/groups.py
      - pipeline/train/networks.py
      - pipeline/train/runs.py
      - pipeline/train/selection.py
      - pipeline/train/stacked/__init__.py
      - pipeline/train/stacked/bridge.py
      - pipeline/train/stacked/group.py
      - pipeline/train/stacked/nets.py
      - pipeline/train/stacked/options.py
      - pipeline/train/stacked/parallel.py
      - pipeline/train/stacked/trainer.py
      - processed/datasets/${key}
      - processed/${item.material}/tracked
      params:
      - train
      - rig
      - sim
      - logs
      - evaluate
      - experiments
      - train_groups
      outs:
      - processed/models/${key}:
          persist: true
  tune_baseline:
    foreach: ${materials}
    do:
      cmd: python -m stages.tune_baseline --material '${item}' --tracked 'processed/${item}/tracked' --out 'reports/selection/${item}.json'
      deps:
      - stages/__init__.py
      - stages/tune_baseline.py
      - pipeline/__init__.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/mdp.py
      - pipeline/core/names.py
      - pipeline/core/progress.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/dataset/__init__.py
      - pipeline/dataset/episodes.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/evaluation/__init__.py
      - pipeline/evaluation/config.py
      - pipeline/evaluation/evaluate.py
      - pipeline/evaluation/metrics.py
      - pipeline/evaluation/parallel.py
      - pipeline/evaluation/policies.py
      - pipeline/evaluation/protocol.py
      - pipeline/evaluation/rollout.py
      - pipeline/evaluation/scoring.py
      - pipeline/evaluation/servo.py
      - pipeline/evaluation/tuning.py
      - pipeline/rawlog/__init__.py
      - pipeline/rawlog/contract.py
      - pipeline/rawlog/ros2_msgdefs.json
      - pipeline/rig/__init__.py
      - pipeline/rig/command.py
      - pipeline/rig/control.py
      - pipeline/rig/robot.py
      - pipeline/rig/sim.py
      - pipeline/tracking/__init__.py
      - pipeline/tracking/config.py
      - pipeline/tracking/episodes.py
      - pipeline/tracking/lattice.py
      - pipeline/tracking/perception.py
      - pipeline/tracking/postprocess.py
      - pipeline/tracking/tracker.py
      - pipeline/train/__init__.py
      - pipeline/train/actor.py
      - pipeline/train/runs.py
      - processed/${item}/tracked
      params:
      - sim
      - rig
      - logs
      - evaluate
      - baseline
      outs:
      - reports/selection/${item}.json
  baseline:
    foreach: ${materials}
    do:
      cmd: >-
        python -m stages.baseline --material '${item}' --mode sim --tracked 'processed/${item}/tracked' --raw 'raw/sim/${item}'
        --policy baseline,do_nothing,end_pose_replay,replay,sim_planner --selection 'reports/selection/${item}.json' --out 'reports/eval/sim/{policy}-${item}.json' --rrd 'reports/rerun/sim/{policy}-${item}.rrd'
        --log-dir 'processed/eval_logs/sim/{policy}-${item}'
        && python -m stages.baseline --material '${item}' --mode robot --tracked 'processed/${item}/tracked' --policy baseline,do_nothing,end_pose_replay --selection 'reports/selection/${item}.json' --out
        'reports/eval/robot/{policy}-${item}.json'
        --rrd 'reports/rerun/robot/{policy}-${item}.rrd' --log-dir 'processed/eval_logs/robot/{policy}-${item}'
      deps:
      - stages/__init__.py
      - stages/baseline.py
      - pipeline/__init__.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/mdp.py
      - pipeline/core/names.py
      - pipeline/core/progress.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/dataset/__init__.py
      - pipeline/dataset/episodes.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/evaluation_stage.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/edges/rerun_viz.py
      - pipeline/evaluation/__init__.py
      - pipeline/evaluation/config.py
      - pipeline/evaluation/evaluate.py
      - pipeline/evaluation/metrics.py
      - pipeline/evaluation/parallel.py
      - pipeline/evaluation/planner.py
      - pipeline/evaluation/policies.py
      - pipeline/evaluation/protocol.py
      - pipeline/evaluation/rollout.py
      - pipeline/evaluation/scoring.py
      - pipeline/evaluation/servo.py
      - pipeline/evaluation/tuning.py
      - pipeline/rawlog/__init__.py
      - pipeline/rawlog/contract.py
      - pipeline/rawlog/ros2_msgdefs.json
      - pipeline/rig/__init__.py
      - pipeline/rig/command.py
      - pipeline/rig/control.py
      - pipeline/rig/robot.py
      - pipeline/rig/sim.py
      - pipeline/tracking/__init__.py
      - pipeline/tracking/config.py
      - pipeline/tracking/episodes.py
      - pipeline/tracking/lattice.py
      - pipeline/tracking/perception.py
      - pipeline/tracking/postprocess.py
      - pipeline/tracking/tracker.py
      - pipeline/train/__init__.py
      - pipeline/train/actor.py
      - pipeline/train/runs.py
      - processed/${item}/tracked
      - reports/selection/${item}.json
      params:
      - sim
      - rig
      - logs
      - evaluate
      - baseline
      - planner
      - tracker
      outs:
      - processed/eval_logs/sim/baseline-${item}
      - processed/eval_logs/sim/do_nothing-${item}
      - processed/eval_logs/sim/end_pose_replay-${item}
      - processed/eval_logs/sim/replay-${item}
      - processed/eval_logs/sim/sim_planner-${item}
      - processed/eval_logs/robot/baseline-${item}
      - processed/eval_logs/robot/do_nothing-${item}
      - processed/eval_logs/robot/end_pose_replay-${item}
      - reports/rerun/sim/baseline-${item}.rrd
      - reports/rerun/sim/do_nothing-${item}.rrd
      - reports/rerun/sim/end_pose_replay-${item}.rrd
      - reports/rerun/sim/replay-${item}.rrd
      - reports/rerun/sim/sim_planner-${item}.rrd
      - reports/rerun/robot/baseline-${item}.rrd
      - reports/rerun/robot/do_nothing-${item}.rrd
      - reports/rerun/robot/end_pose_replay-${item}.rrd
      - reports/eval/sim/baseline-${item}.json
      - reports/eval/sim/do_nothing-${item}.json
      - reports/eval/sim/end_pose_replay-${item}.json
      - reports/eval/sim/replay-${item}.json
      - reports/eval/sim/sim_planner-${item}.json
      - reports/eval/robot/baseline-${item}.json
      - reports/eval/robot/do_nothing-${item}.json
      - reports/eval/robot/end_pose_replay-${item}.json
  evaluate_sim:
    foreach: ${experiments}
    do:
      cmd: >-
        python -m stages.evaluate_sim --run '${key}' --model 'processed/models/${item.material}-${item.ratio}/${key}' --tracked 'processed/${item.material}/tracked' --raw 'raw/sim/${item.material}' --out
        'reports/eval/sim/${key}.json'
        --rrd 'reports/rerun/sim/${key}.rrd'
        --log-dir 'processed/eval_logs/sim/${key}'
      deps:
      - stages/__init__.py
      - stages/evaluate_sim.py
      - pipeline/__init__.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/mdp.py
      - pipeline/core/names.py
      - pipeline/core/progress.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/dataset/__init__.py
      - pipeline/dataset/episodes.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/evaluation_stage.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/edges/rerun_viz.py
      - pipeline/evaluation/__init__.py
      - pipeline/evaluation/config.py
      - pipeline/evaluation/evaluate.py
      - pipeline/evaluation/metrics.py
      - pipeline/evaluation/parallel.py
      - pipeline/evaluation/policies.py
      - pipeline/evaluation/protocol.py
      - pipeline/evaluation/rollout.py
      - pipeline/evaluation/scoring.py
      - pipeline/evaluation/servo.py
      - pipeline/rawlog/__init__.py
      - pipeline/rawlog/contract.py
      - pipeline/rawlog/ros2_msgdefs.json
      - pipeline/rig/__init__.py
      - pipeline/rig/command.py
      - pipeline/rig/control.py
      - pipeline/rig/robot.py
      - pipeline/rig/sim.py
      - pipeline/tracking/__init__.py
      - pipeline/tracking/config.py
      - pipeline/tracking/episodes.py
      - pipeline/tracking/lattice.py
      - pipeline/tracking/perception.py
      - pipeline/tracking/postprocess.py
      - pipeline/tracking/tracker.py
      - pipeline/train/__init__.py
      - pipeline/train/actor.py
      - pipeline/train/runs.py
      - processed/models/${item.material}-${item.ratio}/${key}
      - processed/${item.material}/tracked
      - raw/sim/${item.material}
      - processed/models/${item.material}-${item.ratio}/table_runs.json
      params:
      - sim
      - rig
      - logs
      - evaluate
      outs:
      - processed/eval_logs/sim/${key}
      - reports/rerun/sim/${key}.rrd
      - reports/eval/sim/${key}.json

  evaluate_robot:
    foreach: ${robot_runs}
    do:
      cmd: >-
        python -m stages.evaluate_robot --run '${key}' --model 'processed/models/${item.material}-${item.ratio}/${key}' --tracked 'processed/${item.material}/tracked' --out 'reports/eval/robot/${key}.json'
        --rrd
        'reports/rerun/robot/${key}.rrd' --log-dir 'processed/eval_logs/robot/${key}'
      deps:
      - stages/__init__.py
      - stages/evaluate_robot.py
      - pipeline/__init__.py
      - pipeline/core/__init__.py
      - pipeline/core/config.py
      - pipeline/core/digests.py
      - pipeline/core/errors.py
      - pipeline/core/files.py
      - pipeline/core/mdp.py
      - pipeline/core/names.py
      - pipeline/core/progress.py
      - pipeline/core/provenance.py
      - pipeline/core/shape.py
      - pipeline/core/workspace.py
      - pipeline/dataset/__init__.py
      - pipeline/dataset/episodes.py
      - pipeline/edges/__init__.py
      - pipeline/edges/cli.py
      - pipeline/edges/evaluation_stage.py
      - pipeline/edges/mlflow_runs.py
      - pipeline/edges/rerun_viz.py
      - pipeline/evaluation/__init__.py
      - pipeline/evaluation/config.py
      - pipeline/evaluation/evaluate.py
      - pipeline/evaluation/metrics.py
      - pipeline/evaluation/parallel.py
      - pipeline/evaluation/policies.py
      - pipeline/evaluation/protocol.py
      - pipeline/evaluation/rollout.py
      - pipeline/evaluation/scoring.py
      - pipeline/evaluation/servo.py
      - pipeline/rawlog/__init__.py
      - pipeline/rawlog/contract.py
      - pipeline/rawlog/ros2_msgdefs.json
      - pipeline/rig/__init__.py
      - pipeline/rig/command.py
      - pipeline/rig/control.py
      - pipeline/rig/robot.py
      - pipeline/rig/sim.py
      - pipeline/tracking/__init__.py
      - pipeline/tracking/config.py
      - pipeline/tracking/episodes.py
      - pipeline/tracking/lattice.py
      - pipeline/tracking/perception.py
      - pipeline/tracking/postprocess.py
      - pipeline/tracking/tracker.py
      - pipeline/train/__init__.py
      - pipeline/train/actor.py
      - pipeline/train/runs.py
      - processed/models/${item.material}-${item.ratio}/${key}
      - processed/${item.material}/tracked
      params:
      - sim
      - rig
      - logs
      - evaluate
      - tracker
      outs:
      - processed/eval_logs/robot/${key}
      - reports/rerun/robot/${key}.rrd
      - reports/eval/robot/${key}.json

  report:
    cmd: >-
      python -m stages.report --params params.yaml --eval reports/eval --tracking processed
      --models processed/models --out reports
    deps:
    - stages/__init__.py
    - stages/report.py
    - pipeline/__init__.py
    - pipeline/core/__init__.py
    - pipeline/core/config.py
    - pipeline/core/digests.py
    - pipeline/core/errors.py
    - pipeline/core/files.py
    - pipeline/core/names.py
    - pipeline/core/provenance.py
    - pipeline/core/shape.py
    - pipeline/edges/__init__.py
    - pipeline/edges/cli.py
    - pipeline/edges/mlflow_runs.py
    - pipeline/evaluation/__init__.py
    - pipeline/evaluation/config.py
    - pipeline/report/__init__.py
    - pipeline/report/config.py
    - pipeline/report/figures.py
    - pipeline/report/headline.py
    - pipeline/report/html.py
    - pipeline/report/inputs.py
    - pipeline/report/outputs.py
    - pipeline/report/rliable_view.py
    - pipeline/report/selection.py
    - pipeline/report/stats.py
    - pipeline/report/table1.py
    - pipeline/report/tables.py
    - pipeline/train/__init__.py
    - pipeline/train/runs.py
    - reports/eval/sim
    - reports/eval/robot
    - processed/models
    - processed/soft/tracking_metrics.json
    - processed/elastic/tracking_metrics.json
    params:
    - report
    - experiments
    - materials
    outs:
    - reports/index.html
    - reports/table1.md
    - reports/fig5_aug_sweep.png
    - reports/fig5_alpha_sweep.png
    - reports/fig6_final_shapes.png
    - reports/tracking_error.png
    - reports/training_curves.png
    - reports/rmse_vs_steps.png
    - reports/per_goal.png
    - reports/performance_profile.png
    - reports/report_manifest.json
    - reports/plots
    - reports/table1.json
    - reports/tracking.json
    metrics:
    - reports/headline.json   # the one metric: what dvc exp show / dvc metrics show list (pipeline/report/headline.py)

plots:
- Fig. 5 augmentation sweep (mean RMSE):
    template: linear
    x: ratio
    y: {reports/plots/aug_sweep.csv: [rmse_mean, baseline_rmse_mean]}
    y_label: RMSE (m)
- Fig. 5 augmentation sweep (per shape):
    template: scatter
    x: ratio
    y: {reports/plots/aug_sweep_shapes.csv: rmse}
- Fig. 5 alpha sweep (mean RMSE):
    template: linear
    x: alpha
    y: {reports/plots/alpha_sweep.csv: [rmse_mean, baseline_rmse_mean]}
- Fig. 5 alpha sweep (per shape):
    template: scatter
    x: alpha
    y: {reports/plots/alpha_sweep_shapes.csv: rmse}
- reports/plots/training:
    template: linear
    x: step
    y: critic_loss
- Per-goal RMSE soft, RL (seed mean) vs baseline:
    template: bar_horizontal
    x: {reports/plots/per_goal/soft/rl.csv: rmse, reports/plots/per_goal/soft/baseline.csv: rmse}
    y: {reports/plots/per_goal/soft/rl.csv: goal, reports/plots/per_goal/soft/baseline.csv: goal}
    x_label: RMSE (m)
- Per-goal RMSE elastic, RL (seed mean) vs baseline:
    template: bar_horizontal
    x: {reports/plots/per_goal/elastic/rl.csv: rmse, reports/plots/per_goal/elastic/baseline.csv: rmse}
    y: {reports/plots/per_goal/elastic/rl.csv: goal, reports/plots/per_goal/elastic/baseline.csv: goal}
    x_label: RMSE (m)
- Performance profile soft (share of goals with RMSE <= tau):
    template: linear
    x: tau
    y: {reports/plots/profile/soft.csv: [rl, baseline, do_nothing, end_pose_replay]}
    y_label: share of goals
- Performance profile elastic (share of goals with RMSE <= tau):
    template: linear
    x: tau
    y: {reports/plots/profile/elastic.csv: [rl, baseline, do_nothing, end_pose_replay]}
    y_label: share of goals
- RMSE at the last gradient step soft, against the baseline:
    template: scatter
    x: step
    y: {reports/plots/rmse_vs_steps/soft.csv: [rmse_mean, baseline_rmse_mean]}
    y_label: RMSE (m)
- RMSE at the last gradient step elastic, against the baseline:
    template: scatter
    x: step
    y: {reports/plots/rmse_vs_steps/elastic.csv: [rmse_mean, baseline_rmse_mean]}
    y_label: RMSE (m)
