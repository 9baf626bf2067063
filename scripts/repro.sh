#!/usr/bin/env bash
# Quick start 1/2: set up, then run the whole default pipeline (`dvc repro`).
# Extra arguments go to `dvc repro` (e.g. a stage name, or --force).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source .venv/bin/activate
export MUJOCO_GL=${MUJOCO_GL:-osmesa}
# DVC puts params.yaml's names into its shell commands and the output paths it deletes before
# any stage can refuse them: check the whole file first (one error line, exit 2).
python -m pipeline.tools.check_params --params params.yaml
dvc repro "$@"
# Table I (the full table); `dvc metrics show` lists the headline, reports/headline.json.
echo
cat reports/table1.md 2>/dev/null || true
echo "Report: reports/index.html"
