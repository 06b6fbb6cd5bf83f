"""The one builder of a training run's command line (scripts/run.sh), for every bench, the
suite and the tests that start runs."""
from __future__ import annotations

import os
from typing import Mapping, Sequence


def run_command(root: str, configs: Sequence[str], run_dir: str,
                sets: Mapping[str, object] | Sequence[str] = (),
                args: Sequence[str] = ()) -> list[str]:
    """`root/scripts/run.sh CONFIG... --run-dir RUN_DIR [ARGS...] [--set N.P=V ...]`.

    configs: config files, relative to root unless absolute (the later wins, as run.sh
    layers them); sets: {"learner_node.n_epochs": 3} or ["learner_node.n_epochs=3"], each
    an override run.sh checks; args: other run.sh options (--workers, --record, ...)."""
    cmd = [os.path.join(root, "scripts", "run.sh"),
           *(c if os.path.isabs(c) else os.path.join(root, c) for c in configs),
           "--run-dir", run_dir, *args]
    items = ([f"{k}={v}" for k, v in sets.items()] if isinstance(sets, Mapping)
             else list(sets))
    for item in items:
        cmd += ["--set", item]
    return cmd
