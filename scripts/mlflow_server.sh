#!/usr/bin/env bash
# The MLflow tracking server of a sweep: one store that every node logs to.
#
#   bash scripts/mlflow_server.sh                               # http://127.0.0.1:5000, store in ./mlflow-server/
#   bash scripts/mlflow_server.sh --dir /nfs/mlflow --host 0.0.0.0 --allowed-hosts head:5000
#   bash scripts/mlflow_server.sh --artifact-root s3://bucket/mlflow   # nodes write artifacts there themselves
#
# then, on the submitting machine:  export MLFLOW_TRACKING_URI=http://<host>:<port>
#
# Backend: SQLite at <dir>/mlflow.db (one server process writes it; the nodes
# only talk HTTP). Artifacts: by default the server proxies them
# (--serve-artifacts, stored under <dir>/artifacts), so a node needs nothing
# but HTTP access to this server; --artifact-root <uri> instead makes the
# nodes write to a store they all reach (an NFS path, s3://…) directly.
# Bound to 127.0.0.1 unless --host says otherwise; MLflow 3 also checks the
# Host header, so a server reached by name needs --allowed-hosts.
#
# The server is exec'd: this script's PID is the server's; stop it by
# signalling that PID's process group. Extra arguments after `--` go to
# `mlflow server` unchanged.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)

usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; }

HOST=127.0.0.1
PORT=5000
DIR=$PWD/mlflow-server
ARTIFACT_ROOT=""
ALLOWED_HOSTS=""
WORKERS=2
EXTRA=()
while (($#)); do
  case "$1" in
    --host) HOST=$2; shift 2 ;;
    --port) PORT=$2; shift 2 ;;
    --dir) DIR=$2; shift 2 ;;
    --artifact-root) ARTIFACT_ROOT=$2; shift 2 ;;
    --allowed-hosts) ALLOWED_HOSTS=$2; shift 2 ;;
    --workers) WORKERS=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    --) shift; EXTRA=("$@"); break ;;
    *) echo "mlflow_server: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[[ $PORT =~ ^[0-9]+$ ]] && ((PORT > 0 && PORT < 65536)) || { echo "mlflow_server: --port must be 1-65535, got $PORT" >&2; exit 2; }

MLFLOW=$REPO/.venv/bin/mlflow
[[ -x $MLFLOW ]] || MLFLOW=$(command -v mlflow || true)
[[ -n $MLFLOW ]] || { echo "mlflow_server: mlflow is not installed; run: bash scripts/setup.sh" >&2; exit 2; }
mkdir -p "$DIR/artifacts"
DIR=$(cd "$DIR" && pwd)
export MLFLOW_DISABLE_TELEMETRY=true
# The GenAI job runner (a pool of huey workers) has no use here.
export MLFLOW_SERVER_ENABLE_JOB_EXECUTION=${MLFLOW_SERVER_ENABLE_JOB_EXECUTION:-false}

ARGS=(--backend-store-uri "sqlite:///$DIR/mlflow.db" --host "$HOST" --port "$PORT" --workers "$WORKERS")
if [[ -n $ARTIFACT_ROOT ]]; then
  ARGS+=(--default-artifact-root "$ARTIFACT_ROOT" --no-serve-artifacts)
else
  ARGS+=(--serve-artifacts --artifacts-destination "file://$DIR/artifacts" --default-artifact-root "mlflow-artifacts:/")
fi
[[ -n $ALLOWED_HOSTS ]] && ARGS+=(--allowed-hosts "$ALLOWED_HOSTS")
echo "mlflow_server: store $DIR/mlflow.db, artifacts ${ARTIFACT_ROOT:-$DIR/artifacts (proxied)} -> http://$HOST:$PORT" >&2
exec "$MLFLOW" server "${ARGS[@]}" "${EXTRA[@]}"
