stages:
  collect:
    foreach: ${materials}
    do:
      cmd: python -m stages.collect --material ${item} --out raw/sim/${item}
      deps:
        - stages/collect.py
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
        - pipeline/train.py
        - processed/datasets/${item.material}-${item.ratio}
      params:
        - train
        - rig.workspace
      outs:
        - processed/models/${key}
      metrics:
        - processed/models/${key}/metrics.json:
            cache: false
