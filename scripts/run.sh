#!/usr/bin/env bash
# Train: the replay node, the learner and K env nodes of one run, supervised (usage below).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
usage() {
  cat <<'USAGE'
Usage: scripts/run.sh [CONFIG ...] [--workers K] [--run-dir DIR] [--resume]
                      [--set NODE.PARAM=VALUE ...] [--max-restarts N] [--hang-timeout-s S]
                      [--nodes NAME,NAME,...] [--record]

Starts the replay node, the learner and K env nodes (env_node_0 ...) of one training run,
restarts a node that dies or hangs (at most N times per node in 10 minutes, default 3), and
stops all of them on Ctrl-C, when a node keeps failing, or when training ends.

  CONFIG ...        layered config files, the later wins (default config/FetchPush-v4.yaml),
                    e.g. config/FetchPush-v4.yaml config/methods/cdp.yaml
  --set N.P=V       override one parameter: N is env_node, replay_node, learner_node, all
                    (the values every node shares) or run; a key that names no parameter,
                    a wrong type or a value out of range refuses the run before it starts
  --workers K       env nodes (overrides the config's run.workers)
  --run-dir DIR     results folder (default runs/<configs>-<date-time>)
  --resume          continue DIR from its checkpoints (an error if it has none)
  --nodes A,B       start only these nodes of the run, for a run over several hosts
                    (docs/networking.md); give every host the same configs and --workers,
                    and the run's DIR/run.key (copied owner-only)
  --record          record every episode the replay node accepts to DIR/bag (rosbag2,
                    MCAP; `ros2 bag info DIR/bag`; a restarted replay node goes on in DIR/bag_1);
                    `--set all.preload=BAG[,BAG]` starts a run from bags' episodes (README)
  --max-restarts N, --hang-timeout-s S   the supervisor's limits

Results: DIR/progress.csv, checkpoints/, logs/, config.yaml and params/ (README, Running).
The run's nodes, topics and services live in its namespace /cdp_<run id> (printed at the
start), and its messages are signed with DIR/run.key, made at its first start: other runs and
other processes on the ROS domain cannot feed it (docs/robustness.md).
USAGE
}
CONFIGS=()
SUPERVISE=()
RUN_DIR=""
EXTRA=()
RESUME=0
RECORD=0
ONLY=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    --workers) EXTRA+=(--workers "$2"); shift 2 ;;
    --run-dir) RUN_DIR="$2"; shift 2 ;;
    --set) EXTRA+=(--set "$2"); shift 2 ;;
    --max-restarts) SUPERVISE+=(--max-restarts "$2"); shift 2 ;;
    --hang-timeout-s) SUPERVISE+=(--hang-timeout-s "$2"); shift 2 ;;
    --nodes) ONLY="$2"; shift 2 ;;
    --resume) RESUME=1; shift ;;
    --record) RECORD=1; shift ;;
    -h|--help) usage; exit 0 ;;
    -*) echo "unknown option $1 (scripts/run.sh --help)" >&2; exit 2 ;;
    *) CONFIGS+=("$1"); shift ;;
  esac
done
[[ ${#CONFIGS[@]} -gt 0 ]] || CONFIGS=("$ROOT/config/FetchPush-v4.yaml")
for i in "${!CONFIGS[@]}"; do
  c="${CONFIGS[$i]}"
  [[ -f "$c" ]] || { echo "no config file $c" >&2; exit 2; }
  CONFIGS[$i]="$(cd "$(dirname "$c")" && pwd)/$(basename "$c")"
done
if [[ $RESUME == 1 && -z "$RUN_DIR" ]]; then
  echo "--resume needs the --run-dir of the run to continue" >&2
  exit 2
fi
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
export ROS_LOG_DIR="$RUN_DIR/logs/ros"
# Other runs on this domain are isolated (their own namespace and key) and named; this run's
# own nodes live already (its folder started twice) would feed it twice: refused, before
# anything in the folder is written.
python -m cdp_tools.domain_check "$RUN_DIR" ${ONLY:+--part "$ONLY"} || exit 2
# A resumed run's buffer holds its random start already: no second one (initial_random_steps).
[[ $RESUME == 1 ]] && EXTRA+=(--set learner_node.resume=true --set replay_node.resume=true
                              --set env_node.initial_random_steps=0)
[[ $RECORD == 1 ]] && EXTRA+=(--set "replay_node.record_path=$RUN_DIR/bag")
NODES_TEXT="$(python -m cdp_tools.run_params "${CONFIGS[@]}" "$RUN_DIR" "${EXTRA[@]}")" || exit 2
mapfile -t NODES <<< "$NODES_TEXT"
if [[ -n "$ONLY" ]]; then
  IFS=',' read -r -a WANTED <<< "$ONLY"
  for n in "${WANTED[@]}"; do
    [[ " ${NODES[*]} " == *" $n "* ]] || {
      echo "--nodes: this run has no node '$n' (its nodes: ${NODES[*]}; env nodes follow --workers)" >&2
      exit 2; }
  done
  NODES=("${WANTED[@]}")
fi
# The learner's host holds the run's checkpoints: resuming there without one is a mistake.
if [[ $RESUME == 1 && " ${NODES[*]} " == *" learner_node "* && ! -f "$RUN_DIR/checkpoints/latest.pt" ]]; then
  echo "--resume: $RUN_DIR has no checkpoint to resume (checkpoints/latest.pt);" \
       "drop --resume to start a fresh run there" >&2
  exit 2
fi
# Which code each start of this run used (a resumed run adds a line): results name their commit.
if commit="$(git -C "$ROOT" rev-parse --short=12 HEAD 2>/dev/null)"; then
  git -C "$ROOT" diff --quiet HEAD -- 2>/dev/null || commit="$commit+uncommitted-changes"
else
  commit="unknown (not a git checkout)"
fi
echo "$(date -u +%Y-%m-%dT%H:%M:%SZ) $([[ $RESUME == 1 ]] && echo resume || echo start) $commit" \
  >> "$RUN_DIR/code_version"

echo "[run] config ${CONFIGS[*]}"
echo "[run] results in $RUN_DIR (progress.csv, checkpoints/, logs/)"
echo "[run] ROS_DOMAIN_ID=$ROS_DOMAIN_ID, discovery $ROS_AUTOMATIC_DISCOVERY_RANGE"
echo "[run] namespace $(python -c 'import sys; from cdp_core.auth import load_run_key, namespace_of; print(namespace_of(load_run_key(sys.argv[1])))' "$RUN_DIR/run.key") (its topics and services; RUN_DIR/run.key signs its messages)"
# Console: the learner's progress lines (every node's full output is in logs/).
touch "$RUN_DIR/logs/learner_node.log"
# --pid: tail ends with this script however it ends (a SIGKILL included); grep then sees EOF.
tail --pid=$$ -n 0 -F "$RUN_DIR/logs/learner_node.log" 2>/dev/null \
  | grep --line-buffered -E "epoch|finished|failed|waiting|resumed|Error" &
TAIL=$!
# The supervisor starts every node and restarts one that dies (cdp_tools/supervise.py).
python -m cdp_tools.supervise "$RUN_DIR" "${NODES[@]}" "${SUPERVISE[@]}" &
SUPERVISOR=$!
trap 'kill -TERM "$SUPERVISOR" 2>/dev/null' INT TERM
status=0
while kill -0 "$SUPERVISOR" 2>/dev/null; do
  wait "$SUPERVISOR" && status=0 || status=$?
done
kill "$TAIL" 2>/dev/null || true
echo "[run] results in $RUN_DIR"
exit "$status"
