"""What this process has been asked to write and what it has put in place, so that the command
line's boundary words an interruption or a failure truthfully.

- A signal (Ctrl-C, SIGTERM) that lands after the command's output is in place does not report
  a failure: :func:`complete` names the finished output.
- A full disk names the output being written (:func:`being_written`) when the failing call
  named no file, or only a temporary one.

The destinations come from :func:`geotiles.outputs.check_destination`, the outputs in place
from the renames of :mod:`geotiles.outputs`, the folders written in place (a training run, a
pipeline run) from their owners, the held locks from :mod:`geotiles.locks`.
"""

from __future__ import annotations

import os
from pathlib import Path

_declared: list[Path] = []  # the outputs the command checked before writing them
_published: set[Path] = set()  # outputs renamed into place, or folders finished in place
_last: list[Path] = []  # the latest of those, for the message
_open: list[Path] = []  # folders written in place and not yet finished
_at_signal: list[set[Path]] = []  # the locks held when a signal came


def _absolute(path: str | os.PathLike) -> Path:
    return Path(os.path.abspath(path))


def begin() -> None:
    """A command starts: forget what an earlier command of this process wrote."""
    _declared.clear()
    _published.clear()
    _last.clear()
    _open.clear()
    _at_signal.clear()


def declare(out: str | os.PathLike) -> None:
    """``out`` is an output of this command (its ownership rules were checked)."""
    out = _absolute(out)
    if out not in _declared:
        _declared.append(out)


def published(out: str | os.PathLike) -> None:
    """``out`` is in place and whole (a rename finished, an update returned)."""
    out = _absolute(out)
    _published.add(out)
    _last[:] = [out]


def opened(folder: str | os.PathLike) -> None:
    """A folder is being written in place: nothing is complete before :func:`closed`."""
    _open.append(_absolute(folder))


def closed(folder: str | os.PathLike, finished: bool) -> None:
    folder = _absolute(folder)
    if folder in _open:
        _open.remove(folder)
    if finished:
        published(folder)


def signalled(held: set[Path]) -> None:
    """A signal came (the handler calls this before unwinding) while these locks were held."""
    _at_signal[:] = [set(held)]


def complete() -> Path | None:
    """The output this command had finished when the signal came, if it had finished all it set
    out to write: every declared output in place, no folder still written in place, and every
    lock held then one of an output in place (the signal came between the last rename and the
    lock's release); None otherwise, or if no signal came (:func:`signalled`)."""
    if not _at_signal or _open or not _last or any(out not in _published for out in _declared):
        return None
    if any(target not in _published for target in _at_signal[0]):
        return None
    return _declared[-1] if _declared else _last[0]


def being_written(held: set[Path]) -> Path | None:
    """The output this command is writing now: a declared one not yet in place, else the
    innermost folder whose lock is ``held``."""
    pending = [out for out in _declared if out not in _published]
    if pending:
        return pending[-1]
    if held:
        return max(held, key=lambda target: len(target.parts))
    return None
