"""The rules that keep a user's data safe, in one place: what an output may replace, one writer
at a time, and files and folders that appear whole or not at all.

- **Ownership** (:mod:`geotiles.ownership`). Every folder a command of this project makes
  carries a manifest (:data:`MANIFEST`) naming that command and listing the files written into
  it; every rename below records what it put in place on that list. ``--overwrite`` replaces
  only a folder made by the same command that holds nothing else, never one that is, or holds,
  an input of the command, and no output that is a device, FIFO or socket.
- **Locks.** One lock per output folder or dataset, a hidden file beside it
  (``.NAME.lock``, :func:`locked`, from :mod:`geotiles.locks`). A second writer fails at once
  with a message that names the holder (its command, process and start time) instead of
  waiting or mixing outputs. The lock is held for a whole read-modify-replace of an index, so
  concurrent updates never lose one.
- **Atomic files and staged folders.** A file is written under a unique temporary name and
  renamed into place (:func:`atomic_file`), several files together by :func:`staged_files`; a
  folder is built in a staging folder unique to the run and swapped into place when complete
  (:func:`staged_folder`), and so is a new subtree of a dataset together with the index update
  that names its files (:func:`staged_subtree`). Stale staging folders of interrupted runs are
  cleared by the next run, under the lock.
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from . import journal
from .failures import failure_message
from .locks import OutputBusy, check_writable_place, holds_lock, lock_path, locked
from .ownership import (
    MANIFEST,
    TOOL,
    OutputExists,
    check_destination,
    check_owned,
    is_our_scratch,
    is_scratch,
    mark_scratch,
    read_manifest,
    record,
    unmark_scratch,
    write_manifest,
)

__all__ = [  # the locks are part of these rules: geotiles.locks holds them, here they are named
    "MANIFEST", "TOOL", "OutputBusy", "OutputExists", "StagedSubtree", "atomic_file",
    "atomic_leftovers", "check_destination", "check_writable_place", "failure_message",
    "file_mode", "folder_mode", "free_disk_bytes", "holds_lock", "lock_path", "locked",
    "owned_folder", "process_alive", "publish", "read_manifest", "recover", "staged_files",
    "staged_folder", "staged_subtree", "write_manifest", "write_text_atomic", "check_owned",
    "is_scratch", "record",
]


def _umask() -> int:
    umask = os.umask(0)  # the only way to read it is to set it
    os.umask(umask)
    return umask


def file_mode() -> int:
    """The mode a plain ``open(path, 'w')`` would give: 0666 less the umask (mkstemp uses 0600)."""
    return 0o666 & ~_umask()


def folder_mode() -> int:
    """The mode of a plain ``mkdir`` (mkdtemp uses 0700)."""
    return 0o777 & ~_umask()


@contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a unique temporary path beside ``path``; on success it replaces ``path`` in one rename.

    On any failure (an exception, Ctrl-C) the temporary file is removed and ``path`` is untouched.
    The file gets the usual permissions, not mkstemp's 0600.
    """
    path = Path(path)
    fd, temporary = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".partial{path.suffix}",
                                     dir=path.parent)
    os.close(fd)
    temporary = Path(temporary)
    try:
        yield temporary
        if temporary.exists():
            os.chmod(temporary, file_mode())
            _rename_into_place([(temporary, path)])
    finally:
        if temporary.exists():
            temporary.unlink()


def atomic_leftovers(path: str | os.PathLike) -> list[Path]:
    """The temporary files that :func:`atomic_file` of ``path`` left behind, its writer killed
    before it could remove them (a caller holding the lock of their folder may delete them)."""
    path = Path(path)
    pattern = f"{glob.escape('.' + path.stem)}.*.partial{glob.escape(path.suffix)}"
    return [p for p in sorted(path.parent.glob(pattern)) if is_our_scratch(p)]


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_file(path) as temporary:
        temporary.write_text(text)


@contextmanager
def staged_files(directory: str | os.PathLike) -> Iterator[Callable[[str], Path]]:
    """Yield ``stage(name) -> Path``: a temporary path in ``directory`` for the output ``name``.

    On a clean exit the staged files are renamed to their names in the order they were staged
    (so the file that marks a complete run, staged last, appears last); on an exception they
    are deleted and no target is touched.
    """
    directory = Path(directory)
    staged: list[tuple[Path, Path]] = []

    def stage(name: str) -> Path:
        target = directory / name
        fd, temporary = tempfile.mkstemp(prefix=f".{target.stem}-",
                                         suffix=f".partial{target.suffix}", dir=directory)
        os.close(fd)
        # Some writers (GDAL's GeoPackage driver) refuse to open an existing empty file.
        os.unlink(temporary)
        staged.append((Path(temporary), target))
        return Path(temporary)

    try:
        yield stage
        for temporary, _ in staged:
            os.chmod(temporary, file_mode())  # mkstemp's 0600 is not what the user expects
        _rename_into_place(staged)
    finally:
        for temporary, _ in staged:
            if temporary.exists():
                temporary.unlink()


def process_alive(pid: int) -> bool:
    """Whether a process of this machine has that id (a stale marker's writer, say)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        return True
    return True


def free_disk_bytes(out: str | os.PathLike) -> int:
    """Free bytes on the file system that ``out`` (or its nearest existing ancestor) is on."""
    place = Path(os.path.abspath(out))
    while not place.exists():
        place = place.parent
    return shutil.disk_usage(place).free


# --- staged folders -----------------------------------------------------------------------------


def _stale_staging(out: Path) -> list[Path]:
    """The staging folders of ``out`` that an interrupted run left (marked as ours: a user's
    ``.NAME.v1.partial`` is not one)."""
    return [p for p in sorted(out.parent.glob(f"{glob.escape('.' + out.name)}.*.partial"))
            if is_our_scratch(p)]


@contextmanager
def staged_folder(out: str | os.PathLike, command: str, inputs: Iterable[str | os.PathLike] = (), *,
                  overwrite: bool = False, **facts: Any) -> Iterator[Path]:
    """Build a folder in a staging folder unique to this run; publish it whole when the block ends.

    Checks the ownership rules first and holds ``out``'s lock throughout, so a concurrent run
    stops at once instead of sharing the staging folder. On success the staging folder gets the
    manifest and replaces ``out`` (a replaced folder is removed only after the swap). On failure
    it is removed and ``out`` stays as it was.
    """
    with locked(out):
        recover(Path(os.path.abspath(out)))  # before the rules look at it
    out = check_destination(out, inputs, overwrite=overwrite, command=command)
    with locked(out):
        for stale in _stale_staging(out):  # left by an interrupted run: never resumed half-made
            shutil.rmtree(stale, ignore_errors=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = mark_scratch(Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial",
                                                     dir=out.parent)))
        os.chmod(staging, folder_mode())
        try:
            yield staging
            write_manifest(staging, command, **facts)
            if out.is_dir() and any(out.iterdir()):
                check_owned(out, command)  # again: a file saved into it while this run worked
            publish(staging, out)
        finally:
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)


def publish(staging: Path, out: Path, then: Callable[[], object] | None = None) -> None:
    """Swap a finished staging folder into place (the caller holds ``out``'s lock).

    ``then`` (e.g. writing the index that names the new files) runs after the swap; if it fails,
    the new folder goes back to ``staging`` and the old one back to ``out``, so the folder and
    what describes it never disagree. The replaced folder is removed only at the end.
    """
    recover(out)
    old, old_spent, placed = None, False, False  # old_spent: nothing in it is needed any more
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with _signals_deferred():  # the two renames, and the output known to be in place, as one
            if out.exists():
                old = mark_scratch(Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old",
                                                         dir=out.parent)))
                os.replace(out, old / out.name)
            os.replace(staging, out)
            unmark_scratch(out)
            old_spent = True
            if then is None:
                journal.published(out)
                placed = True
        if then is not None:
            try:
                then()
            except BaseException:
                old_spent = False  # until the old folder is back in place
                os.replace(out, staging)
                if old is not None:
                    os.replace(old / out.name, out)
                old_spent = True
                raise
            journal.published(out)
            placed = True
    finally:  # even when a signal came once the output was in place
        if placed:
            record([out])
        if old is not None and old_spent:  # the old folder, or once put back its empty shell
            _remove_whole(old)


def _rename_into_place(renames: list[tuple[Path, Path]]) -> None:
    """Rename each temporary file to its target, then put the targets on the list of the folder
    they were written into (:func:`geotiles.ownership.record`)."""
    placed = []
    try:
        with _signals_deferred():  # the renames, and the files known to be in place, as one
            for temporary, target in renames:
                os.replace(temporary, target)
                journal.published(target)
                placed.append(target)
    finally:  # even when a signal came once they were in place
        record(placed)


@contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM wait for the end of the block (a few renames), so a signal never finds
    an output in place that the messages do not know of."""
    deferred = {signal.SIGINT, signal.SIGTERM}
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, deferred)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def _remove_whole(folder: Path) -> None:
    """Remove ``folder`` even if a signal comes meanwhile (the output is in place already: it
    must not leave the old one behind); the signal is let through afterwards."""
    interrupted = None
    while True:
        try:
            shutil.rmtree(folder, ignore_errors=True)
            break
        except KeyboardInterrupt as exc:
            interrupted = exc
    if interrupted is not None:
        raise interrupted


class StagedSubtree:
    """A new subtree of a dataset while :func:`staged_subtree` builds it: the block fills
    ``folder``, which replaces ``target`` when the block ends."""

    def __init__(self, folder: Path, target: Path):
        self.folder = folder
        self.target = target
        self.update: Callable[[], object] | None = None

    def then(self, update: Callable[[], object]) -> None:
        """Run ``update`` (the index update that names the subtree's files) right after the
        subtree is in place; if it fails, the swap is undone, so the two never disagree."""
        self.update = update


@contextmanager
def staged_subtree(root: str | os.PathLike, relative: str) -> Iterator[StagedSubtree]:
    """Build the subtree ``root/relative`` of the dataset in ``root`` in a staging folder beside
    its index, unique to the run; publish it whole when the block ends.

    Holds the dataset's lock throughout (a caller that holds it keeps it). The staging folders
    of this subtree that a killed run left are removed first. On success the staging folder
    replaces ``root/relative`` (a replaced subtree is removed only after the swap, see
    :func:`publish`) and then runs the update given to :meth:`StagedSubtree.then`; on failure it
    is removed, and the subtree and the index stay as they were.
    """
    root = Path(os.path.abspath(root))
    prefix = "." + relative.replace("/", "-") + "."
    with locked(root):
        for stale in root.glob(f"{glob.escape(prefix)}*.partial"):
            if is_our_scratch(stale):
                shutil.rmtree(stale, ignore_errors=True)
        staging = mark_scratch(Path(tempfile.mkdtemp(prefix=prefix, suffix=".partial", dir=root)))
        os.chmod(staging, folder_mode())
        try:
            staged = StagedSubtree(staging, root / relative)
            yield staged
            publish(staging, staged.target, then=staged.update)
        finally:
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)


def recover(out: Path) -> None:
    """Put back a folder that a publish killed between its two renames had moved aside."""
    olds = [old for old in sorted(out.parent.glob(f"{glob.escape('.' + out.name)}.*.old"))
            if is_our_scratch(old)]  # a user's .NAME.backup.old is left alone
    if out.exists():
        for old in olds:  # the swap had finished
            shutil.rmtree(old, ignore_errors=True)
        return
    for old in olds:
        if (old / out.name).exists():
            os.replace(old / out.name, out)
            shutil.rmtree(old, ignore_errors=True)
            return


@contextmanager
def owned_folder(out: str | os.PathLike, command: str, inputs: Iterable[str | os.PathLike] = (), *,
                 overwrite: bool = False, keep: bool = False,
                 worth_keeping: Callable[[Path], bool] | None = None, **facts: Any) -> Iterator[Path]:
    """A folder written in place (a training run, a pipeline run), with its manifest and lock.

    ``keep``: the existing folder is continued (a resume), not checked or replaced.
    With ``overwrite`` an owned folder is emptied first. If the block fails, a folder that did
    not exist before is removed unless ``worth_keeping(folder)`` says it holds results (a
    checkpoint to resume from): a failed start leaves nothing behind.
    """
    out = Path(os.path.abspath(out))
    with locked(out):
        # The rules are checked under the lock: a run holding it may have made the folder and
        # not yet its manifest, and a second run must be told the folder is in use, not ownerless.
        if not keep:
            out = check_destination(out, inputs, overwrite=overwrite, command=command,
                                    in_place=True)
        existed = out.exists()
        continued = existed and keep and any(out.iterdir())
        if existed and not keep and any(out.iterdir()):
            for child in out.iterdir():
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                else:
                    child.unlink()
        out.mkdir(parents=True, exist_ok=True)
        if read_manifest(out) is None:  # a continued folder of unknown files: none listed
            write_manifest(out, command, listed=not continued, **facts)
        record([out])
        journal.opened(out)
        try:
            yield out
        except BaseException:
            journal.closed(out, finished=False)
            if not existed and not (worth_keeping is not None and worth_keeping(out)):
                shutil.rmtree(out, ignore_errors=True)
            raise
        journal.closed(out, finished=True)
