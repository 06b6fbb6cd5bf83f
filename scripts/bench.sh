#!/usr/bin/env bash
# Run a benchmark in the stack's environment:  scripts/bench.sh NAME [args...]
# NAME: bench/bench_NAME.py (stack, replay, learners, policy_node, ...) or bench/NAME.py
# (suite); an unknown NAME lists them.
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
if [[ ! -f "$script" ]]; then
  names="$(cd "$ROOT/bench" && ls bench_*.py | sed 's/^bench_//; s/\.py$//' | tr '\n' ' ')"
  echo "scripts/bench.sh: no bench '$which'; the benches: ${names}suite" >&2
  exit 2
fi
exec python "$script" "$@"
