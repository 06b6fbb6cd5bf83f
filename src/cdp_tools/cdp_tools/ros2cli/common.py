"""Constants and errors shared by every verb."""
from __future__ import annotations

#: Seconds a graph snapshot (``topic list``, ``node list``...) waits for discovery.
DEFAULT_SPIN_TIME = 1.0
#: Seconds a command waits for the one topic, service or node it is about.
DEFAULT_TIMEOUT = 5.0
POLL_PERIOD = 0.05

INTEGER_RANGES = {
    "int8": (-(2**7), 2**7 - 1),
    "uint8": (0, 2**8 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
    "char": (0, 2**8 - 1),
    "octet": (0, 2**8 - 1),
}
FLOAT_TYPES = ("float", "double", "long double")
STRING_TYPES = ("string", "wstring")


class CliError(Exception):
    """An error reported to the user as one message on stderr (exit status 1)."""


class FieldError(CliError):
    """A YAML value that does not fit the message (unknown field, wrong type or size)."""
