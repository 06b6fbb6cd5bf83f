"""Experiment suites through the real stack: `scripts/bench.sh suite run|report|all|list`.
The runner is cdp_tools.suite, the page cdp_tools.suite_report, the statistics
cdp_tools.results."""
import os
import sys

from cdp_tools.suite import main

if __name__ == "__main__":
    sys.exit(main(root=os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
