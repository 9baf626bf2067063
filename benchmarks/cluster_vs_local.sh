#!/usr/bin/env bash
# Issue 14's default-profile check: the same α experiments run on a local 2-node Ray
# cluster and with plain `dvc exp run` here must give the same metrics (timings aside).
#
#   bash benchmarks/cluster_vs_local.sh REPO [OVERRIDE]
#
# REPO: a reproduced default pipeline that is a git repository with an `origin` remote
# (a bare repository) and a default DVC remote, both on this machine. Its HEAD (with
# dvc.lock) is committed and pushed here first. OVERRIDE (default
# experiments.soft-8x-a2p5-s0.alpha=2.0,3.0) is a `-S` sweep. Started here and stopped at
# the end: a 2-node cluster on 127.0.0.2 (scripts/ray_local_cluster.sh, 1 CPU per node)
# and an MLflow server (scripts/mlflow_server.sh). Prints each experiment's node, wall time
# and whether its metrics equal the local run's.
set -euo pipefail
REPO=$(cd "$1" && pwd)
SWEEP=${2:-experiments.soft-8x-a2p5-s0.alpha=2.0,3.0}
HERE=$(cd "$(dirname "$0")/.." && pwd)
W=$(mktemp -d /tmp/cluster-check.XXXX)
RAY_DIR=$(mktemp -d /tmp/dlo-ray-chk.XXXX)
PORT=6480
MLFLOW_PORT=5099
export PATH="$HERE/.venv/bin:$PATH" MUJOCO_GL=osmesa RAY_USAGE_STATS_ENABLED=0
export GIT_AUTHOR_NAME=${GIT_AUTHOR_NAME:-check} GIT_AUTHOR_EMAIL=${GIT_AUTHOR_EMAIL:-check@localhost}
export GIT_COMMITTER_NAME=$GIT_AUTHOR_NAME GIT_COMMITTER_EMAIL=$GIT_AUTHOR_EMAIL

cleanup() {
  bash "$HERE/scripts/ray_local_cluster.sh" stop --dir "$RAY_DIR" >/dev/null 2>&1 || true
  [[ -n ${MLFLOW_PID:-} ]] && kill -- -"$MLFLOW_PID" 2>/dev/null || true
}
trap cleanup EXIT

cd "$REPO"
git add -A && git commit -qm "default baseline" || true
git push -q -- origin HEAD:main
dvc push -q
COMMIT=$(git rev-parse HEAD)

setsid bash "$HERE/scripts/mlflow_server.sh" --dir "$W/mlflow" --port "$MLFLOW_PORT" --workers 1 >"$W/mlflow.log" 2>&1 &
MLFLOW_PID=$!
eval "$(bash "$HERE/scripts/ray_local_cluster.sh" start --dir "$RAY_DIR" --port "$PORT" | grep '^export RAY_ADDRESS=')"
for _ in $(seq 60); do curl -sf "http://127.0.0.1:$MLFLOW_PORT/health" >/dev/null && break; sleep 2; done
export MLFLOW_TRACKING_URI=http://127.0.0.1:$MLFLOW_PORT

t0=$(date +%s)
python -m pipeline.tools.sweep submit --address "$RAY_ADDRESS" --workdir "$W/work" -S "$SWEEP" | tee "$W/sweep.log"
echo "cluster sweep: $(( $(date +%s) - t0 )) s"

# The same experiments with plain dvc exp run, one after the other, each in a fresh clone, on
# the one CPU each had on its node (the thread count changes the training's reduction order).
values=${SWEEP#*=}; key=${SWEEP%%=*}
for v in ${values//,/ }; do
  clone="$W/local-$v"
  git clone -q -- "$(git remote get-url -- origin)" "$clone"
  (cd "$clone" && git checkout -q --detach "$COMMIT" -- && dvc pull -q \
    && OMP_NUM_THREADS=1 MLFLOW_TRACKING_URI="sqlite:///$W/local.db" dvc exp run -q -S "$key=$v" >/dev/null \
    && dvc metrics show --json >metrics.json)
done
echo "local runs: $(( $(date +%s) - t0 )) s since the sweep started"

python - "$REPO" "$COMMIT" "$W" "$key" "$values" <<'EOF'
import json, re, subprocess, sys
repo, commit, w, key, values = sys.argv[1:]
timing = re.compile(r"wall|^fps")
def untimed(o):
    if isinstance(o, dict):
        return {k: untimed(v) for k, v in o.items() if not timing.search(k)}
    return [untimed(v) for v in o] if isinstance(o, list) else o
rows = json.loads(subprocess.run(["dvc", "exp", "show", "--json"], cwd=repo, capture_output=True, text=True, check=True).stdout)
base = next(r for r in rows if r["rev"] == commit)
shown = {}
for e in base.get("experiments") or []:
    data = e["revs"][0]["data"]
    run, field = key.split(".")[1], key.split(".")[2]
    shown[data["params"]["params.yaml"]["data"]["experiments"][run][field]] = (e["name"], data)
ok = True
for v in values.split(","):
    name, data = shown[float(v)]
    cluster = {p: m["data"] for p, m in data["metrics"].items()}
    (ws,) = json.load(open(f"{w}/local-{v}/metrics.json")).values()
    local = {p: m["data"] for p, m in ws["data"].items()}
    same = untimed(cluster) == untimed(local)
    ok &= same
    node = data["params"]["params.yaml"]["data"].get("cluster", {}).get("node_id", "?")[:8]
    t1 = cluster["reports/table1.json"]
    print(f"{name}: node {node}, {len(cluster)} metric files, equal to the local dvc exp run: {same}; "
          f"Table I soft RL paper {t1['soft']['rl']['paper']['mean']:.4f}")
print("ALL EQUAL" if ok else "DIFFERENT")
EOF
