"""One writer at a time: the lock of an output folder or dataset, a hidden file beside it
(``.NAME.lock``). A second writer fails at once with a message that names the holder (its
command, process and start time) instead of waiting or mixing outputs. The rules of the outputs
that the locks guard are in :mod:`geotiles.outputs`, which re-exports these names.
"""

from __future__ import annotations

import datetime
import functools
import inspect
import json
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from . import journal
from .errors import InputError

_held: dict[Path, int] = {}  # the targets whose lock this process holds, with its depth


class OutputBusy(InputError):
    """Another process holds the output's lock."""


def check_writable_place(out: Path) -> None:
    """Refuse an output whose nearest existing ancestor is a file or cannot be written."""
    ancestor = out.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(out, f"cannot be made: {ancestor} is a file, not a folder")
    try:  # a real probe: permissions, read-only mounts and /proc all answer it truthfully
        with tempfile.TemporaryFile(dir=ancestor):
            pass
    except OSError as exc:
        raise InputError(out, f"cannot be written: {ancestor} refuses new files "
                              f"({exc.strerror or exc})") from None


def lock_path(target: str | os.PathLike) -> Path:
    target = Path(os.path.abspath(target))
    return target.parent / f".{target.name}.lock"


def _holder_note(fd: int) -> None:
    note = {"pid": os.getpid(), "host": socket.gethostname(),
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:300],
            "since": datetime.datetime.now().isoformat(timespec="seconds")}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(note).encode(), 0)


def is_lock_file(path: Path) -> bool:
    """Whether an existing ``.NAME.lock`` is one of this project's: empty, or the JSON note of
    the process that holds it (:func:`_holder_note`); a user's file of that name is neither."""
    try:
        if not path.is_file() or path.stat().st_size > 4096:
            return False
        text = path.read_bytes()
    except OSError:
        return False
    if not text.strip():
        return True
    try:
        note = json.loads(text)
    except ValueError:
        return False
    return isinstance(note, dict) and set(note) == {"pid", "host", "command", "since"}


def _holder(lock_file: Path) -> str:
    try:
        note = json.loads(lock_file.read_text())
        return (f"process {note['pid']} on {note['host']} ({note['command']}), "
                f"running since {note['since']}")
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


@contextmanager
def locked(target: str | os.PathLike) -> Iterator[None]:
    """Hold the lock of an output folder or dataset for the block; fail at once when it is held.

    Re-entrant within a process: a function that holds a dataset's lock may call another that
    takes it again (an update inside a read-modify-replace).
    """
    from filelock import FileLock, Timeout

    target = Path(os.path.abspath(target))
    check_writable_place(target)
    lock_file = lock_path(target)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    if os.path.lexists(lock_file) and not is_lock_file(lock_file):
        raise InputError(lock_file, f"is the lock of {target.name} but not a lock file of "
                                    "geotiles/g2cl (it holds other data); move it away")
    lock = FileLock(lock_file, timeout=0, is_singleton=True, on_acquired=_holder_note)
    try:
        lock.acquire()
    except Timeout:
        raise OutputBusy(target, f"is in use by {_holder(lock_file)}; wait for it to finish") from None
    _held[target] = _held.get(target, 0) + 1
    try:
        yield
    finally:
        _held[target] -= 1
        if not _held[target]:
            del _held[target]
        if lock.lock_counter == 1:
            # Unlinked while still held, so nothing is left behind and no later process can
            # lock the old file (filelock retries when it finds its lock file unlinked).
            lock_file.unlink(missing_ok=True)
        lock.release()


def held() -> set[Path]:
    """The (absolute) targets whose lock this process holds now."""
    return set(_held)


def refuse_if_busy(target: Path) -> None:
    """OutputBusy when another process holds ``target``'s lock now: the lock taken and let go at
    once (a lock file left by a killed process is not held; this process's own hold is
    re-entrant)."""
    if lock_path(target).exists():
        with locked(target):
            pass


def holds_lock(argument: str) -> Callable[[Callable], Callable]:
    """Decorate a function that reads, changes and replaces a dataset: it runs holding the lock
    of the folder given as its parameter ``argument``, so no concurrent update is lost. Once it
    returns, the update is whole (:func:`geotiles.journal.published`)."""

    def decorate(function):
        signature = inspect.signature(function)

        @functools.wraps(function)
        def wrapper(*args, **kwargs):
            folder = signature.bind(*args, **kwargs).arguments[argument]
            with locked(folder):
                result = function(*args, **kwargs)
                journal.published(folder)
                return result

        return wrapper

    return decorate
