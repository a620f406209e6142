"""Outputs and inputs that are neither a regular file nor a folder (devices, FIFOs, sockets, or
links to one): refused by name before anything opens them (opening a FIFO waits forever;
writing in a device's place, run as root, would replace it).
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable

from .errors import InputError

_SPECIAL = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
            (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"))


def special_kind(path: str | os.PathLike) -> str | None:
    """What ``path`` is if it is neither a regular file nor a folder (``a FIFO (named pipe)``,
    ``a link to a character device (/dev/null)``); None for those and for nothing at all."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return None
    kind = next((name for test, name in _SPECIAL if test(mode)), None)
    if kind is not None and os.path.islink(path):
        return f"a link to {kind} ({os.path.realpath(path)})"
    return kind


def refuse_special_arguments(arguments: Iterable[str]) -> None:
    """Refuse a command line that names a device, FIFO or socket (``--out /dev/null``, a FIFO as
    an input), before anything opens it: reading a FIFO would wait forever, writing a device
    would replace it."""
    previous = ""
    for argument in map(os.fspath, arguments):
        flag, value = previous, argument
        if argument.startswith("--") and "=" in argument:
            flag, value = argument.split("=", 1)
        kind = special_kind(value)
        if kind is not None:
            name = f"{flag} {value}" if flag.startswith("-") else value
            raise InputError(name, f"is {kind}, not a file or folder")
        previous = argument
