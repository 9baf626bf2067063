#!/usr/bin/env bash
# The MLflow tracking server of a sweep: one store that every node logs to.
#
#   bash scripts/mlflow_server.sh                               # http://127.0.0.1:5000, store in ./mlflow-server/
#   bash scripts/mlflow_server.sh --dir /nfs/mlflow --host 0.0.0.0 --allowed-hosts head:5000 --auth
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
# Authentication: anyone who reaches the server can read, create and delete
# experiments, so a --host other than loopback needs --auth (or an explicit
# --no-auth, e.g. behind a reverse proxy that authenticates). --auth runs
# MLflow's basic-auth app (`mlflow server --app-name basic-auth`; it needs
# Flask-WTF: pip install 'mlflow[auth]'): every request needs a user and
# password. Its users live in <dir>/auth/basic_auth.db; the admin's
# credentials are generated on the first start (or taken from
# $MLFLOW_AUTH_ADMIN_PASSWORD) into <dir>/auth/credentials.env, mode 0600, as
# MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD, the variables MLflow's
# clients read: copy it to every node (mode 0600) and load it (set -a; .
# credentials.env; set +a) where the nodes and the driver start. Basic auth
# sends the password in clear text: across an untrusted network, put TLS in
# front (a reverse proxy).
#
# The server is exec'd: this script's PID is the server's; stop it by
# signalling that PID's process group. Extra arguments after `--` go to
# `mlflow server` unchanged.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)

usage() { sed -n '2,34p' "$0" | sed 's/^# \{0,1\}//'; }

HOST=127.0.0.1
PORT=5000
DIR=$PWD/mlflow-server
ARTIFACT_ROOT=""
ALLOWED_HOSTS=""
WORKERS=2
AUTH=""
EXTRA=()
while (($#)); do
  case "$1" in
    --host) HOST=$2; shift 2 ;;
    --port) PORT=$2; shift 2 ;;
    --dir) DIR=$2; shift 2 ;;
    --artifact-root) ARTIFACT_ROOT=$2; shift 2 ;;
    --allowed-hosts) ALLOWED_HOSTS=$2; shift 2 ;;
    --workers) WORKERS=$2; shift 2 ;;
    --auth) AUTH=basic; shift ;;
    --no-auth) AUTH=none; shift ;;
    -h|--help) usage; exit 0 ;;
    --) shift; EXTRA=("$@"); break ;;
    *) echo "mlflow_server: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[[ $PORT =~ ^[0-9]+$ ]] && ((PORT > 0 && PORT < 65536)) || { echo "mlflow_server: --port must be 1-65535, got $PORT" >&2; exit 2; }
case "$HOST" in
  127.*|localhost|::1) ;;
  *) [[ -n $AUTH ]] || { echo "mlflow_server: --host $HOST is reachable from other machines: give --auth (MLflow's basic-auth app), or --no-auth behind an authenticating proxy" >&2; exit 2; } ;;
esac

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

if [[ $AUTH == basic ]]; then
  "$(dirname "$MLFLOW")/python" -c 'import flask_wtf' 2>/dev/null \
    || { echo "mlflow_server: --auth needs Flask-WTF for MLflow's basic-auth app: pip install 'mlflow[auth]'" >&2; exit 2; }
  AUTH_DIR=$DIR/auth
  mkdir -p "$AUTH_DIR"
  chmod 700 "$AUTH_DIR"
  CREDENTIALS=$AUTH_DIR/credentials.env
  if [[ ! -s $CREDENTIALS ]]; then
    password=${MLFLOW_AUTH_ADMIN_PASSWORD:-$(head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n')}
    rm -f "$CREDENTIALS"
    (umask 077; set -o noclobber; printf 'MLFLOW_TRACKING_USERNAME=admin\nMLFLOW_TRACKING_PASSWORD=%s\n' "$password" >"$CREDENTIALS")
    echo "mlflow_server: admin credentials in $CREDENTIALS (mode 0600)" >&2
  fi
  # The CSRF key of the auth app's forms: one per store, kept across restarts (and across workers).
  if [[ ! -s $AUTH_DIR/flask_secret ]]; then
    rm -f "$AUTH_DIR/flask_secret"
    (umask 077; set -o noclobber; head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$AUTH_DIR/flask_secret")
  fi
  MLFLOW_FLASK_SERVER_SECRET_KEY=$(cat "$AUTH_DIR/flask_secret")
  export MLFLOW_FLASK_SERVER_SECRET_KEY
  # Read by MLflow only while the user store is empty (its first start); later changes go through its API.
  MLFLOW_AUTH_ADMIN_PASSWORD=$(sed -n 's/^MLFLOW_TRACKING_PASSWORD=//p' "$CREDENTIALS")
  export MLFLOW_AUTH_ADMIN_PASSWORD
  (umask 077; cat >"$AUTH_DIR/basic_auth.ini" <<EOF
[mlflow]
default_permission = READ
database_uri = sqlite:///$AUTH_DIR/basic_auth.db
admin_username = admin
authorization_function = mlflow.server.auth:authenticate_request_basic_auth
grant_default_workspace_access = false
EOF
  )
  export MLFLOW_AUTH_CONFIG_PATH=$AUTH_DIR/basic_auth.ini
  ARGS+=(--app-name basic-auth)
fi
echo "mlflow_server: store $DIR/mlflow.db, artifacts ${ARTIFACT_ROOT:-$DIR/artifacts (proxied)}, auth ${AUTH:-none} -> http://$HOST:$PORT" >&2
exec "$MLFLOW" server "${ARGS[@]}" "${EXTRA[@]}"
