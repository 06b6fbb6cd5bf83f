#!/usr/bin/env bash
# Train: start the replay node, the learner and K env nodes for a config, and stop every one of
# them on Ctrl-C, when any node dies, or when training ends.
#
#   scripts/run.sh [CONFIG [CONFIG ...]] [--workers K] [--run-dir DIR] [--resume]
#                  [--set NODE.PARAM=VALUE ...]
#
# CONFIGs are layered, the later wins: a task's base file and a method's on top, e.g.
#   scripts/run.sh config/FetchPush-v4.yaml config/methods/cdp.yaml
# Default: config/FetchPush-v4.yaml (uniform HER). Results (CSV, checkpoints, logs, the
# merged config and per-node params) go to DIR, default runs/<config names>-<date-time>.
# Bootstraps the set-up on first use (scripts/setup.sh).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CONFIGS=()
RUN_DIR=""
EXTRA=()
RESUME=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --workers) EXTRA+=(--workers "$2"); shift 2 ;;
    --run-dir) RUN_DIR="$2"; shift 2 ;;
    --set) EXTRA+=(--set "$2"); shift 2 ;;
    --resume) RESUME=1; shift ;;
    -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
    -*) echo "unknown option $1" >&2; exit 2 ;;
    *) CONFIGS+=("$1"); shift ;;
  esac
done
[[ ${#CONFIGS[@]} -gt 0 ]] || CONFIGS=("$ROOT/config/FetchPush-v4.yaml")
for i in "${!CONFIGS[@]}"; do
  c="${CONFIGS[$i]}"
  [[ -f "$c" ]] || { echo "no config file $c" >&2; exit 2; }
  CONFIGS[$i]="$(cd "$(dirname "$c")" && pwd)/$(basename "$c")"
done
if [[ $RESUME == 0 && -n "$RUN_DIR" && -f "$RUN_DIR/progress.csv" && $(wc -l < "$RUN_DIR/progress.csv") -gt 1 ]]; then
  echo "$RUN_DIR already holds a run's epochs: add --resume to continue it, or choose another --run-dir" >&2
  exit 2
fi
"$ROOT/scripts/setup.sh"
# shellcheck disable=SC1091
set +u; source "$ROOT/scripts/env.sh"; set -u

name="$(for c in "${CONFIGS[@]}"; do basename "$c" .yaml; done | paste -sd_)"
RUN_DIR="${RUN_DIR:-$ROOT/runs/$name-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$RUN_DIR/logs"
RUN_DIR="$(cd "$RUN_DIR" && pwd)"
[[ $RESUME == 1 ]] && EXTRA+=(--set learner_node.resume=true --set replay_node.resume=true)
NODES_TEXT="$(python -m cdp_tools.run_params "${CONFIGS[@]}" "$RUN_DIR" "${EXTRA[@]}")" || exit 2
mapfile -t NODES <<< "$NODES_TEXT"
export ROS_LOG_DIR="$RUN_DIR/logs/ros"

declare -A PIDS=()
stop_all() {
  local pid
  for pid in "${PIDS[@]}"; do kill -INT "$pid" 2>/dev/null || true; done
  for _ in $(seq 50); do
    local alive=0
    for pid in "${PIDS[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
    [[ $alive == 0 ]] && return 0
    sleep 0.1
  done
  for pid in "${PIDS[@]}"; do kill -KILL "$pid" 2>/dev/null || true; done
}
trap 'echo "[run] interrupted; stopping all nodes" >&2; stop_all; [[ -n "${TAIL:-}" ]] && kill "$TAIL" 2>/dev/null; exit 130' INT TERM

start_node() {  # node name
  local node="$1" pkg exe
  case "$node" in
    replay_node) pkg=cdp_replay_node; exe=replay_node ;;
    learner_node) pkg=cdp_learner_node; exe=learner_node ;;
    env_node_*) pkg=cdp_env_node; exe=env_node ;;
  esac
  ros2 run "$pkg" "$exe" --ros-args -r "__node:=$node" \
    --params-file "$RUN_DIR/params/$node.yaml" > "$RUN_DIR/logs/$node.log" 2>&1 &
  PIDS[$node]=$!
  echo "$node $!" >> "$RUN_DIR/pids"
}

echo "[run] config ${CONFIGS[*]}"
echo "[run] results in $RUN_DIR (progress.csv, checkpoints/, logs/)"
echo "[run] ROS_DOMAIN_ID=$ROS_DOMAIN_ID, discovery $ROS_AUTOMATIC_DISCOVERY_RANGE"
: > "$RUN_DIR/pids"
for node in "${NODES[@]}"; do start_node "$node"; done
echo "[run] started ${NODES[*]}; following logs/learner_node.log"
tail -n +1 -F "$RUN_DIR/logs/learner_node.log" 2>/dev/null | grep --line-buffered -E "epoch|finished|failed|waiting|resumed|Error" &
TAIL=$!

status=0
while true; do
  for node in "${!PIDS[@]}"; do
    pid="${PIDS[$node]}"
    if ! kill -0 "$pid" 2>/dev/null; then
      wait "$pid" && code=0 || code=$?
      unset "PIDS[$node]"
      if [[ $node == learner_node && $code == 0 ]]; then
        echo "[run] training finished"
      else
        echo "[run] $node exited with code $code; see $RUN_DIR/logs/$node.log" >&2
        tail -n 15 "$RUN_DIR/logs/$node.log" >&2 || true
        status=1
      fi
      stop_all
      kill "$TAIL" 2>/dev/null || true
      echo "[run] results in $RUN_DIR"
      exit $status
    fi
  done
  sleep 0.5
done
