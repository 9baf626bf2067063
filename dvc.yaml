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
