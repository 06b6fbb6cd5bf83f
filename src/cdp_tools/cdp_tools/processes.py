"""Stopping a process started in its own group (start_new_session=True) with all it started."""
from __future__ import annotations

import os
import signal
import subprocess


def stop_group(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """SIGINT to the process's whole group (what Ctrl-C in a terminal does), then SIGKILL to
    the group after `timeout` s, so that no child outlives it; returns the exit status."""
    try:
        pgid = os.getpgid(proc.pid)
    except ProcessLookupError:
        pgid = None
    if proc.poll() is None and pgid is not None:
        os.killpg(pgid, signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
    if pgid is not None:
        try:
            os.killpg(pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()
    return proc.returncode
