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
