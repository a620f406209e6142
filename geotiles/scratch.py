"""The leftovers of this project's writers, and how they are told from a user's files of
similar names (:func:`is_our_scratch`): only what is recognisably ours is ever removed
(:mod:`geotiles.ownership`, :mod:`geotiles.outputs`).
"""

from __future__ import annotations

import os
import re
import stat
import tempfile
from pathlib import Path
from typing import Any

from .locks import is_lock_file

# The marker inside every scratch folder this project makes (a staging folder, the folder a
# replaced output is moved into): only a folder that holds it is ours to remove.
SCRATCH_MARK = ".geotiles-g2cl.scratch"
_TOKEN = r"[a-z0-9_]{8}"  # tempfile's random part
_SCRATCH_NAME = re.compile(r"^\..*(\.lock|\.old|\.partial(\.[^/]*)?)$")
# mkstemp's names, and the image cache's (g2cl.train.cache: the builder's process id).
_SCRATCH_FILE = re.compile(rf"^\..+([.-]{_TOKEN}\.partial(\.[^/.]*)?|\.[0-9]{{1,10}}\.partial)$")
_SCRATCH_FOLDER = re.compile(rf"^\..+\.{_TOKEN}\.(partial|old)$")
_LOCK_FILE = re.compile(r"^\..+\.lock$")


def is_scratch(name: str) -> bool:
    """Whether ``name`` is of the form this project's writers give a lock or a temporary file or
    folder (whether such an entry is really one of theirs: :func:`is_our_scratch`)."""
    return bool(_SCRATCH_NAME.match(name))


def is_our_scratch(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a leftover of this project's writers, safe to remove: a temporary
    file named as :func:`tempfile.mkstemp` names ours (``.NAME.XXXXXXXX.partial[.EXT]``), a
    scratch folder (``.NAME.XXXXXXXX.partial`` or ``.old``) that holds :data:`SCRATCH_MARK`, or
    a lock file that is empty or holds the note of its holder. A user's ``.thesis.old`` is none
    of these."""
    path = Path(path)
    try:
        mode = path.lstat().st_mode
    except OSError:
        return False
    name = path.name
    if stat.S_ISDIR(mode):
        return bool(_SCRATCH_FOLDER.match(name)) and os.path.isfile(path / SCRATCH_MARK)
    if not stat.S_ISREG(mode):
        return False
    if _SCRATCH_FILE.match(name):
        return True
    return bool(_LOCK_FILE.match(name)) and is_lock_file(path)


def mark_scratch(folder: Path) -> Path:
    """Mark a scratch folder just made (:func:`tempfile.mkdtemp`) as this project's."""
    (folder / SCRATCH_MARK).touch()
    return folder


def unmark_scratch(folder: Path) -> None:
    """Remove the mark of a scratch folder that has become an output (its publish)."""
    try:
        (folder / SCRATCH_MARK).unlink()
    except FileNotFoundError:
        pass


class ScratchFile:
    """A new file beside ``path`` (a scratch name, the usual permissions), removed on failure."""

    def __init__(self, path: Path):
        fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".partial", dir=path.parent)
        os.fchmod(fd, 0o666 & ~_umask())
        self.stream, self.path = os.fdopen(fd, "wb"), Path(name)

    def __enter__(self) -> tuple[Any, Path]:
        return self.stream, self.path

    def __exit__(self, kind, *_) -> None:
        self.stream.close()
        if kind is not None:
            self.path.unlink(missing_ok=True)


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask
