"""The one line a command prints for an expected failure: the place where errors become
messages (the CLIs and the pipeline scripts call :func:`failure_message` at their boundary).

A write that found no room is ``disk full writing OUT`` (or ``file too large writing OUT``),
whichever library reported it and however (an errno, numpy's "N requested and M written",
SQLite's "disk I/O error", the errno's words from a worker process), naming the file the
failing call named or else the output being written (:mod:`geotiles.journal`).
"""

from __future__ import annotations

import errno
import os
import re
from pathlib import Path

from . import journal
from .errors import describe_failure
from .locks import held
from .ownership import OutputExists, is_scratch


def failure_message(exc: BaseException) -> str | None:
    """The one line a command prints for an expected failure (None: a bug, keep the traceback).
    An output that exists is worded with the flag that replaces it."""
    message = describe_failure(exc)
    if message is None:
        return None
    if isinstance(exc, OutputExists):
        message += "; pass --overwrite to replace it"
    full = _out_of_space(exc, message)
    if full is not None:
        message = full
    return " ".join(message.split())


# What libraries say when a write finds no room, having dropped the errno (numpy's short write,
# SQLite's), or the errno's words once a worker process turned it into text.
_NO_ROOM = {"No space left on device": "disk full", "Disk quota exceeded": "disk full",
            "database or disk is full": "disk full", "File too large": "file too large"}
_SHORT_WRITE = re.compile(r"\d+ requested and \d+ written|disk I/O error")


def _out_of_space(exc: BaseException, message: str) -> str | None:
    """``disk full writing OUT`` (or ``file too large writing OUT``) when ``exc`` is a write that
    found no room; the file is the one the failing call named, else the output being written
    (never a temporary name, which is gone by now)."""
    kind, cause, where = None, exc, None
    while cause is not None and kind is None:
        if isinstance(cause, OSError) and cause.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            kind = "file too large" if cause.errno == errno.EFBIG else "disk full"
            where = cause.filename
        cause = cause.__cause__ or cause.__context__
    kind = kind or next((words for text, words in _NO_ROOM.items() if text in message), None)
    limit = _file_size_limit()
    if kind is None and _SHORT_WRITE.search(message):
        kind = "file too large" if limit else "disk full"
    if kind is None:
        return None
    if where is None or any(is_scratch(part) for part in Path(os.fspath(where)).parts):
        where = journal.being_written(held())
    words = f"{kind} writing {where}" if where is not None else f"{kind} while writing"
    if kind == "file too large" and limit:
        words += f" (files may hold at most {limit:,} bytes here: see ulimit -f)"
    return words


def _file_size_limit() -> int | None:
    """The largest file this process may write (RLIMIT_FSIZE, ``ulimit -f``), None: no limit."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return None if soft == resource.RLIM_INFINITY else soft
