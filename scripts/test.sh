#!/usr/bin/env bash
# Run the test suite (unit + integration), bootstrapping the set-up on first use.
#   scripts/test.sh [pytest args...]     everything (what CI runs)
#   scripts/test.sh --fast [pytest args] the everyday tier: the unit tests that do not train
#                                        (-m "not slow") and one short run of the whole stack
# The tests run in two pytest-xdist workers where the machine has two cores or more
# (CDP_TEST_WORKERS=N sets another number, 0 runs them in this process). Each test claims ROS
# domains of its own, so workers never meet on one; the tests of one trained FetchReach
# (xdist_group "trained_reach") share a worker. docs/testing.md has the measured times.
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
# Two, not one per core: a third worker on 2 cores was no faster (docs/testing.md).
WORKERS="${CDP_TEST_WORKERS:-$(( $(nproc) >= 2 ? 2 : 0 ))}"
PARALLEL=()
if [[ "$WORKERS" != 0 ]]; then
  PARALLEL=(-n "$WORKERS" --dist loadgroup)
fi
if [[ "${1:-}" == "--fast" ]]; then
  shift
  exec python -m pytest "${PARALLEL[@]}" tests/unit -m "not slow" \
    "tests/integration/test_stack.py::test_fetch_reach_trains_to_90_percent_and_resumes" "$@"
fi
# The slowest tests are listed at the end: where the suite's time goes.
exec python -m pytest "${PARALLEL[@]}" --durations=25 "$@"
