#!/usr/bin/env bash
# Budget probe: the soft 8x alpha 3.0 run at 5x the default steps, same data and protocol.
set -e
cd /work/main
source .venv/bin/activate
export MUJOCO_GL=osmesa
python - <<'PY'
import yaml
p = yaml.safe_load(open("params.yaml"))
p["train"]["td3plusbc"].update(n_steps=15000, n_steps_per_epoch=1000, checkpoint_every_steps=5000)
yaml.safe_dump(p, open("/tmp/probe_params.yaml", "w"), sort_keys=False)
PY
RUN=soft-8x-a3p0-s0-15k
python -m stages.train --params /tmp/probe_params.yaml --run $RUN --study budget_probe --material soft --ratio 8 --alpha 3.0 --seed 0 --strategy intra --dataset processed/datasets/soft-8 --out processed/probe/models/$RUN --checkpoints processed/probe/checkpoints/$RUN
python -m stages.evaluate_sim --params /tmp/probe_params.yaml --run $RUN --model processed/probe/models/$RUN --tracked processed/soft/tracked --out processed/probe/eval/$RUN.json --rrd processed/probe/$RUN.rrd --log-dir processed/probe/eval_logs/$RUN
