#!/usr/bin/env bash
# The MLflow UI on the project's store, local-only by default.
#
#   bash scripts/mlflow_ui.sh                    # http://127.0.0.1:5000
#   bash scripts/mlflow_ui.sh --port 5001
#   bash scripts/mlflow_ui.sh --store sqlite:////tmp/x/mlflow.db
#   bash scripts/mlflow_ui.sh --host 0.0.0.0 --allowed-hosts myhost:5000   # expose it, deliberately
#
# Store: --store, else MLFLOW_TRACKING_URI when it names a local store (the
# pipeline's rule, pipeline/edges/mlflow_runs.py), else sqlite:///<repo>/mlflow.db.
# Artifacts: --artifacts, else mlartifacts/ next to a SQLite file (where
# pipeline/edges/mlflow_runs.py puts each experiment's artifacts). The pipeline's
# experiments carry their own file:// artifact location, so the UI reads
# their artifacts straight from disk; the root here only serves experiments
# created from the UI.
#
# The server is exec'd: this script's PID is the server's (stop it with
# Ctrl-C or by signalling that PID's process group). Extra arguments after
# `--` go to `mlflow server` unchanged.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)

usage() { sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; }

HOST=127.0.0.1
PORT=5000
STORE=""
ARTIFACTS=""
ALLOWED_HOSTS=""
WORKERS=1   # the project's machines have 2 cores; one worker serves one user
EXTRA=()
while (($#)); do
  case "$1" in
    --host) HOST=$2; shift 2 ;;
    --port) PORT=$2; shift 2 ;;
    --store) STORE=$2; shift 2 ;;
    --artifacts) ARTIFACTS=$2; shift 2 ;;
    --allowed-hosts) ALLOWED_HOSTS=$2; shift 2 ;;
    --workers) WORKERS=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    --) shift; EXTRA=("$@"); break ;;
    *) echo "mlflow_ui: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[[ $PORT =~ ^[0-9]+$ ]] && ((PORT > 0 && PORT < 65536)) || { echo "mlflow_ui: --port must be 1-65535, got $PORT" >&2; exit 2; }

if [[ -z $STORE ]]; then
  case "${MLFLOW_TRACKING_URI:-}" in
    sqlite:///*|file:*|/*) STORE=$MLFLOW_TRACKING_URI ;;
    "") STORE="sqlite:///$REPO/mlflow.db" ;;
    *) echo "mlflow_ui: MLFLOW_TRACKING_URI=$MLFLOW_TRACKING_URI is a server, not a local store; open it directly or pass --store" >&2; exit 2 ;;
  esac
fi
if [[ -z $ARTIFACTS ]]; then
  if [[ $STORE == sqlite:///* ]]; then
    db=${STORE#sqlite:///}; db=${db%%\?*}
    ARTIFACTS="$(dirname "$db")/mlartifacts"
  else
    ARTIFACTS="$REPO/mlartifacts"
  fi
fi
if [[ $STORE == sqlite:///* ]]; then
  db=${STORE#sqlite:///}; db=${db%%\?*}
  [[ -f $db ]] || echo "mlflow_ui: $db does not exist yet; MLflow creates an empty store (run a stage first)" >&2
  mkdir -p "$(dirname "$db")"
fi
mkdir -p "$ARTIFACTS"
ARTIFACTS=$(cd "$ARTIFACTS" && pwd)

if [[ ! -x $REPO/.venv/bin/mlflow ]]; then
  echo "mlflow_ui: $REPO/.venv has no mlflow; run: bash scripts/setup.sh" >&2
  exit 2
fi
# shellcheck disable=SC1091
source "$REPO/.venv/bin/activate"
export MLFLOW_DISABLE_TELEMETRY=true   # no network in the project's machines
# The job runner (GenAI scorer jobs, ~8 huey worker processes) has no use
# here and would compete for the 2 cores; MLFLOW_SERVER_ENABLE_JOB_EXECUTION=true brings it back.
export MLFLOW_SERVER_ENABLE_JOB_EXECUTION=${MLFLOW_SERVER_ENABLE_JOB_EXECUTION:-false}

ARGS=(
  --backend-store-uri "$STORE"
  --default-artifact-root "file://$ARTIFACTS"
  --artifacts-destination "file://$ARTIFACTS"
  --host "$HOST"
  --port "$PORT"
  --workers "$WORKERS"
)
# MLflow 3's security middleware already allows localhost Host headers only;
# exposing the UI needs the names it is reached by.
[[ -n $ALLOWED_HOSTS ]] && ARGS+=(--allowed-hosts "$ALLOWED_HOSTS")
if [[ $HOST != 127.0.0.1 && $HOST != localhost && $HOST != ::1 && -z $ALLOWED_HOSTS ]]; then
  echo "mlflow_ui: warning: binding $HOST; MLflow still rejects non-local Host headers unless --allowed-hosts is given" >&2
fi
echo "mlflow_ui: store $STORE, artifacts $ARTIFACTS -> http://$HOST:$PORT" >&2
echo "mlflow_ui: open http://$HOST:$PORT/#/experiments?workflowType=machine_learning (the model-training view)" >&2
exec mlflow server "${ARGS[@]}" "${EXTRA[@]}"
