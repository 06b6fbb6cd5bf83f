#!/usr/bin/env bash
# Run the test suite (unit + integration), bootstrapping the set-up on first use.
#   scripts/test.sh [pytest args...]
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
exec python -m pytest "$@"
