#!/usr/bin/env bash
# Run a benchmark in the stack's environment:  scripts/bench.sh [stack|replay|suite] [args...]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$ROOT/scripts/setup.sh"
set +u
# shellcheck disable=SC1091
source "$ROOT/scripts/env.sh"
set -u
which="${1:-stack}"
[[ $# -gt 0 ]] && shift
export ROS_DOMAIN_ID="${BENCH_ROS_DOMAIN_ID:-61}"
script="$ROOT/bench/bench_$which.py"
[[ -f "$script" ]] || script="$ROOT/bench/$which.py"
exec python "$script" "$@"
