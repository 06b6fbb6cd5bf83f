"""ros2 run: find a package's executable in the ament index and exec it."""
from __future__ import annotations

import errno
import os
import shlex
import sys

from .common import CliError


def _ament_prefixes() -> list[str]:
    return [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]


def _executables(directory: str) -> list[str]:
    if not os.path.isdir(directory):
        return []
    return sorted(f for f in os.listdir(directory)
                  if os.path.isfile(os.path.join(directory, f))
                  and os.access(os.path.join(directory, f), os.X_OK))


def find_executable(package: str, executable: str) -> str:
    """``<prefix>/lib/<package>/<executable>`` from the first prefix that has it."""
    found_package = False
    available: list[str] = []
    for prefix in _ament_prefixes():
        marker = os.path.join(prefix, "share", "ament_index", "resource_index", "packages",
                              package)
        lib = os.path.join(prefix, "lib", package)
        if os.path.exists(marker) or os.path.isdir(lib):
            found_package = True
        path = os.path.join(lib, executable)
        if os.path.isfile(path) and os.access(path, os.X_OK):
            return path
        available += [e for e in _executables(lib) if e not in available]
    if not found_package:
        raise CliError(f"Package '{package}' not found (searched AMENT_PREFIX_PATH; did you "
                       f"source scripts/env.sh after building?)")
    listing = ", ".join(available) if available else "none"
    raise CliError(f"No executable '{executable}' found in package '{package}'; its "
                   f"executables: {listing}")


def cmd_run(args) -> int:
    path = find_executable(args.package, args.executable)
    command = shlex.split(args.prefix) if args.prefix else []
    command += [path] + list(args.argv)
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        if args.prefix:
            os.execvp(command[0], command)
        os.execv(path, command)
    except OSError as exc:
        if exc.errno == errno.ENOEXEC and not args.prefix:  # a script without a shebang
            os.execv(sys.executable, [sys.executable] + command)
        raise CliError(f"Could not run '{command[0]}': {exc.strerror}") from None
    return 1  # not reached
