#!/usr/bin/env bash
# A two-node Ray cluster on this machine's loopback, for a one-machine sweep trial:
# a head node and one worker node, each its own raylet with its own CPUs.
#
#   bash scripts/ray_local_cluster.sh start              # head + worker, 1 CPU each
#   bash scripts/ray_local_cluster.sh start --num-cpus 2 --port 6390 --dir /tmp/myray
#   bash scripts/ray_local_cluster.sh add-worker --slot 2   # one more worker node (slots 2-4)
#   bash scripts/ray_local_cluster.sh status
#   bash scripts/ray_local_cluster.sh stop
#
# `start` prints `export RAY_ADDRESS=<ip>:<port> RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=<dir>/auth_token`
# (python -m pipeline.tools.sweep submit reads all three) and writes <dir>/cluster.env
# with them and each node's node-manager port (the raylet's --node_manager_port).
#
# Token: Ray's gRPC servers listen on every interface whatever --ip says (Ray
# has no bind option), so `start` turns on Ray's token authentication: a new
# random token per cluster (256 bits) in <dir>/auth_token, mode 0600 in a
# 0700 folder, and RAY_AUTH_MODE=token with RAY_AUTH_TOKEN_PATH on every node
# it starts. A client without that token (a `ray.init`, a driver, a `ray start
# --address` joining as a node) is refused. `stop` deletes the token.
#
# Address: 127.0.0.2 by default, not 127.0.0.1. On Linux Ray rewrites the
# literal 127.0.0.1/localhost to the machine's routable address
# (ray/_private/services.py resolve_ip_for_localhost), so a "127.0.0.1"
# cluster would talk over the network interface; any other 127.x address
# stays on loopback.
#
# Every port is pinned (head from --port up, worker slot n from --port+20n up,
# worker processes in --port+100..149 and --port+200+25(n-1)..+24), and each node has its
# own temp dir under --dir (keep it short: Ray's sockets live there and
# AF_UNIX paths end at 107 bytes), so two trials with different --port/--dir
# do not collide. `stop` ends exactly the process groups `start` made (recorded in
# <dir>/*.pgid): unlike `ray stop`, it never touches another Ray on the machine.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)

usage() { sed -n '2,33p' "$0" | sed 's/^# \{0,1\}//'; }

CMD=${1:-}; shift || true
IP=127.0.0.2
PORT=6380
NUM_CPUS=1
SLOT=2
OBJECT_STORE_BYTES=200000000   # a trial moves no large objects; Ray's default is 30% of RAM per node
DIR=${TMPDIR:-/tmp}/dlo-ray-$(id -u)
while (($#)); do
  case "$1" in
    --ip) IP=$2; shift 2 ;;
    --port) PORT=$2; shift 2 ;;
    --num-cpus) NUM_CPUS=$2; shift 2 ;;
    --object-store-bytes) OBJECT_STORE_BYTES=$2; shift 2 ;;
    --dir) DIR=$2; shift 2 ;;
    --slot) SLOT=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "ray_local_cluster: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[[ $PORT =~ ^[0-9]+$ ]] && ((PORT >= 1024 && PORT + 300 < 65536)) || { echo "ray_local_cluster: --port must be 1024-65235, got $PORT" >&2; exit 2; }
[[ $DIR == /* ]] || DIR=$PWD/$DIR  # the nodes read the token from it, whatever their working directory

RAY=$REPO/.venv/bin/ray
[[ -x $RAY ]] || RAY=$(command -v ray || true)
[[ -n $RAY ]] || { echo "ray_local_cluster: ray is not installed; run: bash scripts/setup.sh (or pip install -e '.[cluster]')" >&2; exit 2; }
export RAY_USAGE_STATS_ENABLED=0
# Every node and client this script starts uses the cluster's token file; a RAY_AUTH_TOKEN
# from the calling shell would take precedence over it (Ray's order), so it goes.
TOKEN=$DIR/auth_token
export RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=$TOKEN
unset RAY_AUTH_TOKEN

new_token() {  # a fresh 256-bit token, readable by this user only; never written through an existing file or link
  rm -f "$TOKEN"
  (umask 077; set -o noclobber; head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$TOKEN")
}

node_ports() {  # $1: first port of the node -> its pinned ports
  local p=$1
  echo "--node-manager-port $((p + 1)) --object-manager-port $((p + 2)) --dashboard-agent-listen-port $((p + 3))" \
       "--dashboard-agent-grpc-port $((p + 4)) --runtime-env-agent-port $((p + 5)) --metrics-export-port $((p + 6))"
}

start_node() {  # $1: name, rest: ray start arguments; the node's processes form one process group
  local name=$1; shift
  mkdir -p "$DIR/$name"
  # setsid: `ray start` leads a new process group that its raylet, GCS and agents stay in.
  setsid -w bash -c 'echo $$ > "$0"; exec "$@"' "$DIR/$name.pgid" "$RAY" start --disable-usage-stats --temp-dir "$DIR/$name" \
    --num-cpus "$NUM_CPUS" --object-store-memory "$OBJECT_STORE_BYTES" --node-ip-address "$IP" "$@" >"$DIR/$name.log" 2>&1 \
    || { echo "ray_local_cluster: $name failed to start:" >&2; tail -20 "$DIR/$name.log" >&2; return 1; }
}

start_worker() {  # $1: name, $2: slot (1-4): its node ports from PORT+20*slot, its worker ports 25 from PORT+200+25*(slot-1)
  local first=$((PORT + 200 + 25 * ($2 - 1)))
  # shellcheck disable=SC2046
  start_node "$1" --address "$IP:$PORT" --min-worker-port "$first" --max-worker-port $((first + 24)) $(node_ports $((PORT + 20 * $2)))
}

stop_all() {
  local files=("$DIR"/*.pgid) f pgid
  [[ -e ${files[0]} ]] || { echo "ray_local_cluster: nothing started in $DIR"; return 0; }
  for sig in TERM KILL; do
    for f in "${files[@]}"; do
      pgid=$(cat "$f" 2>/dev/null || true)
      [[ $pgid =~ ^[0-9]+$ ]] && kill -"$sig" -- "-$pgid" 2>/dev/null || true
    done
    [[ $sig == TERM ]] && sleep 3
  done
  rm -f "${files[@]}" "$TOKEN"
  echo "ray_local_cluster: stopped the nodes in $DIR"
}

case "$CMD" in
  start)
    if compgen -G "$DIR/*.pgid" >/dev/null; then
      echo "ray_local_cluster: $DIR already has a cluster (stop it first: $0 stop --dir $DIR)" >&2; exit 2
    fi
    mkdir -p "$DIR"
    [[ -O $DIR && ! -L $DIR ]] || { echo "ray_local_cluster: $DIR is not a folder of this user's" >&2; exit 2; }
    chmod 700 "$DIR"  # the token and Ray's sockets
    new_token
    # shellcheck disable=SC2046
    start_node head --head --port "$PORT" --include-dashboard false \
      --min-worker-port $((PORT + 100)) --max-worker-port $((PORT + 149)) $(node_ports "$PORT") || { stop_all; exit 1; }
    start_worker worker 1 || { stop_all; exit 1; }
    cat >"$DIR/cluster.env" <<EOF
RAY_ADDRESS=$IP:$PORT
HEAD_NODE_MANAGER_PORT=$((PORT + 1))
WORKER_NODE_MANAGER_PORT=$((PORT + 21))
RAY_AUTH_MODE=token
RAY_AUTH_TOKEN_PATH=$TOKEN
EOF
    echo "ray_local_cluster: head + worker on $IP ($NUM_CPUS CPU each), token auth ($TOKEN), logs in $DIR"
    echo "export RAY_ADDRESS=$IP:$PORT RAY_AUTH_MODE=token RAY_AUTH_TOKEN_PATH=$TOKEN"
    ;;
  add-worker)
    [[ -f $DIR/cluster.env && -s $TOKEN ]] || { echo "ray_local_cluster: no cluster in $DIR (start one first)" >&2; exit 1; }
    [[ $SLOT =~ ^[2-4]$ ]] || { echo "ray_local_cluster: --slot must be 2, 3 or 4, got $SLOT" >&2; exit 2; }
    [[ -e $DIR/worker$SLOT.pgid ]] && { echo "ray_local_cluster: slot $SLOT is taken in $DIR" >&2; exit 2; }
    start_worker "worker$SLOT" "$SLOT"
    echo "WORKER${SLOT}_NODE_MANAGER_PORT=$((PORT + 20 * SLOT + 1))" >>"$DIR/cluster.env"
    echo "ray_local_cluster: worker$SLOT joined $IP:$PORT ($NUM_CPUS CPU, node manager port $((PORT + 20 * SLOT + 1)))"
    ;;
  stop) stop_all ;;
  status)
    [[ -f $DIR/cluster.env ]] || { echo "ray_local_cluster: no cluster in $DIR" >&2; exit 1; }
    # One line per node, from the GCS (`ray status` needs the autoscaler, which a manual cluster has not).
    RAY_ADDRESS=$(sed -n 's/^RAY_ADDRESS=//p' "$DIR/cluster.env") "$(dirname "$RAY")/python" -c '
import logging, ray
ray.init(logging_level=logging.WARNING, log_to_driver=False)
for n in ray.nodes():
    print(n["NodeID"], n["NodeManagerAddress"], n["NodeManagerPort"], "alive" if n["Alive"] else "dead", n["Resources"].get("CPU", 0), "CPU")
' ;;
  *) usage; exit 2 ;;
esac
