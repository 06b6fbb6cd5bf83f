#!/usr/bin/env bash
# Run the test suite (unit + integration), bootstrapping the set-up on first use.
#   scripts/test.sh [pytest args...]     everything (what CI runs)
#   scripts/test.sh --fast [pytest args] the everyday tier: the unit tests that do not train
#                                        (-m "not slow") and one short run of the whole stack
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$ROOT/scripts/setup.sh"
set +u
# shellcheck disable=SC1091
source "$ROOT/scripts/env.sh"
set -u
cd "$ROOT"
# tests/conftest.py: fail at once, rather than skip, when the ROS environment is missing.
export CDP_REQUIRE_ROS=1
if [[ "${1:-}" == "--fast" ]]; then
  shift
  exec python -m pytest tests/unit -m "not slow" \
    "tests/integration/test_stack.py::test_fetch_reach_trains_to_90_percent_and_resumes" "$@"
fi
# The slowest tests are listed at the end: where the suite's time goes.
exec python -m pytest --durations=25 "$@"
