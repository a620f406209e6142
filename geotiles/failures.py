"""The one line a command prints for an expected failure: the place where errors become
messages (the CLIs and the pipeline scripts call :func:`failure_message` at their boundary).

A write that found no room is ``disk full writing OUT`` (or ``file too large writing OUT``),
whichever library reported it and however (an errno, numpy's "N requested and M written",
SQLite's "disk I/O error", the errno's words from a worker process), naming the file the
failing call named or else the output being written (:mod:`geotiles.journal`).

Some libraries drop every trace of the cause: GDAL's GeoPackage driver reports a table that its
failed write never made (``no such table: gpkg_contents``), its GeoTIFF driver a "write error at
scanline 0". Two checks find the cause regardless:

- :func:`watch_file_size_limit` (a command's start): the kernel signals a write past the file
  size limit (SIGXFSZ, which Python ignores; caught instead, the write still fails with EFBIG),
  so any failure after one is ``file too large``;
- :func:`out_of_room` (a writer's failure, while its file is still there): the file reached the
  limit, or its file system has no room left.
"""

from __future__ import annotations

import errno
import os
import re
import signal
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
# A library's words for a failed write that give no cause (GDAL: "Error while writing batch to
# OGR layer", "Write error at scanline 0"); a read's are never worded so.
_WRITE_FAILED = re.compile(r"\bwrit(e|ing)\b", re.IGNORECASE)
_LIBRARIES = ("rasterio", "pyogrio", "fiona", "sqlite3")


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
    if kind is None and limit and _past_limit:  # a write of this command went past it
        kind = "file too large"
    if kind is None and _SHORT_WRITE.search(message):
        kind = "file too large" if limit else "disk full"
    if where is None or any(is_scratch(part) for part in Path(os.fspath(where)).parts):
        where = journal.being_written(held())
    if (kind is None and where is not None and _WRITE_FAILED.search(message)
            and _from_library(exc) and _no_room(where)):
        kind = "disk full"  # the write's file is gone by now: its file system's room is not
    if kind is None:
        return None
    words = f"{kind} writing {where}" if where is not None else f"{kind} while writing"
    if kind == "file too large" and limit:
        words += f" (files may hold at most {limit:,} bytes here: see ulimit -f)"
    return words


def _file_size_limit() -> int | None:
    """The largest file this process may write (RLIMIT_FSIZE, ``ulimit -f``), None: no limit."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return None if soft == resource.RLIM_INFINITY else soft


# --- the causes a library did not report -------------------------------------------------------

_past_limit = False  # a write of this command went past the file size limit (SIGXFSZ came)
# Free space below this, after a write failed, is a full file system (one tile, one block more).
NO_ROOM_BYTES = 1 << 20


def _note_past_limit(signum, frame) -> None:
    global _past_limit
    _past_limit = True


def watch_file_size_limit() -> None:
    """A command starts: forget an earlier one's writes, and under a file size limit note every
    write that goes past it. Python ignores SIGXFSZ, so such a write fails with EFBIG; caught,
    it fails alike and the signal says so, whichever library made it and whatever it reports."""
    global _past_limit
    _past_limit = False
    if _file_size_limit() is None or not hasattr(signal, "SIGXFSZ"):
        return
    try:
        if signal.getsignal(signal.SIGXFSZ) in (signal.SIG_IGN, _note_past_limit):
            signal.signal(signal.SIGXFSZ, _note_past_limit)
    except ValueError:  # not the main thread: no handler can be set
        pass


def out_of_room(written: str | os.PathLike, out: str | os.PathLike) -> OSError | None:
    """Why a write to ``written`` (a temporary file of the output ``out``, still there) failed
    when the library said nothing of it: an EFBIG when the file reached the file size limit (or
    a write went past it), an ENOSPC when its file system has no room left, naming ``out``;
    None when neither is so."""
    limit = _file_size_limit()
    try:
        size = os.stat(written).st_size
    except OSError:
        size = None
    if limit is not None and (_past_limit or (size is not None and size >= limit)):
        return OSError(errno.EFBIG, os.strerror(errno.EFBIG), os.fspath(out))
    if _no_room(written):
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), os.fspath(out))
    return None


def _no_room(path: str | os.PathLike) -> bool:
    """Whether the file system that holds ``path`` (or would: its nearest folder that exists)
    has less than :data:`NO_ROOM_BYTES` free for this process."""
    folder = Path(os.path.abspath(path))
    while not folder.is_dir() and folder != folder.parent:
        folder = folder.parent
    try:
        room = os.statvfs(folder)
        # root may write into the blocks kept for it
        free = (room.f_bfree if os.geteuid() == 0 else room.f_bavail) * room.f_frsize
    except (OSError, AttributeError):  # no statvfs here (Windows)
        return False
    return free < NO_ROOM_BYTES


def _from_library(exc: BaseException) -> bool:
    """Whether ``exc`` or one of its causes was raised by GDAL (rasterio, pyogrio) or SQLite."""
    cause, seen = exc, 0
    while cause is not None and seen < 16:
        if type(cause).__module__.split(".")[0] in _LIBRARIES:
            return True
        cause, seen = cause.__cause__ or cause.__context__, seen + 1
    return False
