#!/usr/bin/env bash
# Run the test suite (unit + integration), bootstrapping the set-up on first use.
#   scripts/test.sh [pytest args...]     everything (what CI runs)
#   scripts/test.sh --fast [pytest args] the everyday tier: the unit tests that do not train
#                                        (-m "not slow") and one short run of the whole stack
# CDP_TEST_WORKERS=N runs the tests in N parallel pytest-xdist workers (default 0: in this
# process, what CI runs). Two take the suite from 32 to 18 minutes on 2 cores, but under that
# load the flood and recording-kill tests have failed (docs/testing.md). Each test claims ROS
# domains of its own, so workers never meet on one; the tests of one trained FetchReach
# (xdist_group "trained_reach") share a worker.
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
PARALLEL=()
if [[ "${CDP_TEST_WORKERS:-0}" != 0 ]]; then
  PARALLEL=(-n "$CDP_TEST_WORKERS" --dist loadgroup)
fi
if [[ "${1:-}" == "--fast" ]]; then
  shift
  exec python -m pytest "${PARALLEL[@]}" tests/unit -m "not slow" \
    "tests/integration/test_stack.py::test_fetch_reach_trains_to_90_percent_and_resumes" "$@"
fi
# The slowest tests are listed at the end: where the suite's time goes.
exec python -m pytest "${PARALLEL[@]}" --durations=25 "$@"
