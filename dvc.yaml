stages:
  collect:
    foreach: ${materials}
    do:
      cmd: python -m stages.collect --material ${item} --out raw/sim/${item}
      deps:
        - stages/collect.py
        - pipeline/shape.py
        - pipeline/workspace.py
        - pipeline/sim.py
        - pipeline/control.py
        - pipeline/rig.py
        - pipeline/collect.py
        - pipeline/logs.py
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
      cmd: python -m stages.ingest --material ${item} --source raw/sim/${item} --out processed/${item}
      deps:
        - stages/ingest.py
        - pipeline/ingest.py
        - pipeline/logs.py
        - pipeline/episodes.py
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
      cmd: python -m stages.track --material ${item} --episodes processed/${item}/episodes --out processed/${item}/tracked --metrics processed/${item}/tracking_metrics.json
      deps:
        - stages/track.py
        - pipeline/track_episodes.py
        - pipeline/shape.py
        - pipeline/tracking.py
        - pipeline/episodes.py
        - processed/${item}/episodes
        - processed/${item}/meta
      params:
        - track
        - tracker
      outs:
        - processed/${item}/tracked
      metrics:
        - processed/${item}/tracking_metrics.json:
            cache: false

  augment:
    matrix:
      material: ${materials}
      ratio: ${ratios}
    cmd: python -m stages.augment --material ${item.material} --ratio ${item.ratio} --tracked processed/${item.material}/tracked --out processed/datasets/${item.material}-${item.ratio}
    deps:
      - stages/augment.py
      - pipeline/augment.py
      - pipeline/episodes.py
      - pipeline/shape.py
      - processed/${item.material}/tracked
    params:
      - augment
    outs:
      - processed/datasets/${item.material}-${item.ratio}

  train:
    foreach: ${experiments}
    do:
      cmd: >-
        python -m stages.train --run ${key} --study ${item.study} --material ${item.material}
        --ratio ${item.ratio} --alpha ${item.alpha} --seed ${item.seed} --strategy ${item.strategy}
        --dataset processed/datasets/${item.material}-${item.ratio}
        --out processed/models/${key} --checkpoints processed/checkpoints/${key}
      deps:
        - stages/train.py
        - pipeline/augment.py
        - pipeline/workspace.py
        - pipeline/train.py
        - processed/datasets/${item.material}-${item.ratio}
      params:
        - train
        - rig.workspace
      outs:
        - processed/models/${key}

  baseline:
    foreach: ${materials}
    do:
      cmd: >-
        python -m stages.baseline --material ${item} --mode sim --tracked processed/${item}/tracked
        --out reports/eval/sim/baseline-${item}.json --rrd reports/rerun/sim/baseline-${item}.rrd
        --log-dir processed/eval_logs/sim/baseline-${item} &&
        python -m stages.baseline --material ${item} --mode robot --tracked processed/${item}/tracked
        --out reports/eval/robot/baseline-${item}.json --rrd reports/rerun/robot/baseline-${item}.rrd
        --log-dir processed/eval_logs/robot/baseline-${item}
      deps:
        - stages/baseline.py
        - pipeline/viz.py
        - pipeline/sim.py
        - pipeline/rig.py
        - pipeline/control.py
        - pipeline/shape.py
        - pipeline/logs.py
        - pipeline/workspace.py
        - pipeline/baseline.py
        - pipeline/evaluate.py
        - pipeline/tracking.py
        - processed/${item}/tracked
      params:
        - sim
        - rig
        - logs
        - evaluate
        - baseline
        - tracker
      outs:
        - processed/eval_logs/sim/baseline-${item}
        - processed/eval_logs/robot/baseline-${item}
        - reports/rerun/sim/baseline-${item}.rrd
        - reports/rerun/robot/baseline-${item}.rrd
      metrics:
        - reports/eval/sim/baseline-${item}.json:
            cache: false
        - reports/eval/robot/baseline-${item}.json:
            cache: false

  evaluate_sim:
    foreach: ${experiments}
    do:
      cmd: >-
        python -m stages.evaluate_sim --run ${key} --model processed/models/${key}
        --tracked processed/${item.material}/tracked --out reports/eval/sim/${key}.json
        --rrd reports/rerun/sim/${key}.rrd --log-dir processed/eval_logs/sim/${key}
      deps:
        - stages/evaluate_sim.py
        - pipeline/viz.py
        - pipeline/sim.py
        - pipeline/rig.py
        - pipeline/control.py
        - pipeline/shape.py
        - pipeline/logs.py
        - pipeline/workspace.py
        - pipeline/evaluate.py
        - processed/models/${key}
        - processed/${item.material}/tracked
      params:
        - sim
        - rig
        - logs
        - evaluate
      outs:
        - processed/eval_logs/sim/${key}
        - reports/rerun/sim/${key}.rrd
      metrics:
        - reports/eval/sim/${key}.json:
            cache: false

  evaluate_robot:
    foreach: ${robot_runs}
    do:
      cmd: >-
        python -m stages.evaluate_robot --run ${key} --model processed/models/${key}
        --tracked processed/${item}/tracked --out reports/eval/robot/${key}.json
        --rrd reports/rerun/robot/${key}.rrd --log-dir processed/eval_logs/robot/${key}
      deps:
        - stages/evaluate_robot.py
        - pipeline/viz.py
        - pipeline/sim.py
        - pipeline/rig.py
        - pipeline/control.py
        - pipeline/shape.py
        - pipeline/logs.py
        - pipeline/workspace.py
        - pipeline/evaluate.py
        - pipeline/tracking.py
        - processed/models/${key}
        - processed/${item}/tracked
      params:
        - sim
        - rig
        - logs
        - evaluate
        - tracker
      outs:
        - processed/eval_logs/robot/${key}
        - reports/rerun/robot/${key}.rrd
      metrics:
        - reports/eval/robot/${key}.json:
            cache: false

  report:
    cmd: >-
      python -m stages.report --params params.yaml --eval reports/eval --tracking processed
      --models processed/models --out reports
    deps:
      - stages/report.py
      - pipeline/report.py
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
      - reports/index.html: {cache: false}
      - reports/table1.md: {cache: false}
      - reports/fig5_aug_sweep.png: {cache: false}
      - reports/fig5_alpha_sweep.png: {cache: false}
      - reports/fig6_final_shapes.png: {cache: false}
      - reports/tracking_error.png: {cache: false}
      - reports/training_curves.png: {cache: false}
      - reports/report_manifest.json: {cache: false}
      - reports/plots: {cache: false}
    metrics:
      - reports/table1.json: {cache: false}
      - reports/tracking.json: {cache: false}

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
