"""The rules that keep a user's data safe, in one place: what an output may replace, one writer
at a time, and files and folders that appear whole or not at all.

- **Ownership.** Every folder a command of this project makes carries a manifest
  (:data:`MANIFEST`) naming that command. ``--overwrite`` replaces only a folder with a manifest,
  and never one that is, or holds, an input of the command.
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
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from . import __version__
from .errors import InputError, describe_failure
from .locks import OutputBusy, check_writable_place, holds_lock, lock_path, locked

__all__ = [  # the locks are part of these rules: geotiles.locks holds them, here they are named
    "MANIFEST", "TOOL", "OutputBusy", "OutputExists", "StagedSubtree", "atomic_file",
    "atomic_leftovers", "check_destination", "check_writable_place", "failure_message",
    "file_mode", "folder_mode", "free_disk_bytes", "holds_lock", "lock_path", "locked",
    "owned_folder", "process_alive", "publish", "read_manifest", "recover", "staged_files",
    "staged_folder", "staged_subtree", "write_manifest", "write_text_atomic",
]

MANIFEST = ".geotiles-g2cl.json"
TOOL = "geotiles-g2cl"


class OutputExists(InputError):
    """The output is already there and ``overwrite`` was not asked for. The CLI names its flag."""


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
            os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()


def atomic_leftovers(path: str | os.PathLike) -> list[Path]:
    """The temporary files that :func:`atomic_file` of ``path`` left behind, its writer killed
    before it could remove them (a caller holding the lock of their folder may delete them)."""
    path = Path(path)
    pattern = f"{glob.escape('.' + path.stem)}.*.partial{glob.escape(path.suffix)}"
    return sorted(path.parent.glob(pattern))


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
        for temporary, target in staged:
            os.chmod(temporary, file_mode())  # mkstemp's 0600 is not what the user expects
            os.replace(temporary, target)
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


def failure_message(exc: BaseException) -> str | None:
    """The one line a command prints for an expected failure (None: a bug, keep the traceback).
    An output that exists is worded with the flag that replaces it."""
    message = describe_failure(exc)
    if message is None:
        return None
    if isinstance(exc, OutputExists):
        message += "; pass --overwrite to replace it"
    return " ".join(message.split())


# --- ownership ----------------------------------------------------------------------------------


def read_manifest(folder: str | os.PathLike) -> dict | None:
    """The manifest of a folder this project made, or None."""
    try:
        content = json.loads((Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return content if isinstance(content, dict) and content.get("tool") == TOOL else None


def write_manifest(folder: str | os.PathLike, command: str, **facts: Any) -> None:
    # No time stamp: a rerun with the same arguments makes the same bytes.
    content = {"tool": TOOL, "made_by": command, "version": __version__, **facts}
    write_text_atomic(Path(folder) / MANIFEST, json.dumps(content, indent=2, sort_keys=True) + "\n")


def _is_within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_destination(out: str | os.PathLike, inputs: Iterable[str | os.PathLike] = (), *, overwrite: bool = False,
                      folder: bool = True) -> Path:
    """The absolute ``out`` after the ownership rules; raises before anything is written.

    ``inputs`` are the files and folders the command reads: ``out`` may not be one of them nor
    hold one. An existing non-empty ``out`` needs ``overwrite`` and, for a folder, a manifest.
    """
    out = Path(os.path.abspath(out))
    if out == Path(out.anchor):
        raise InputError(out, "is the root of the file system; choose a folder for the output")
    for item in inputs:
        item = Path(os.path.abspath(item))
        for candidate in {item, item.resolve()}:
            if _is_within(candidate, out) or _is_within(candidate, out.resolve()):
                raise InputError(out, f"holds the input {item}; choose another output")
    if out.exists() or out.is_symlink():
        if folder and not out.is_dir():
            raise InputError(out, "exists and is not a folder")
        if not folder and out.is_dir():
            raise InputError(out, "is a folder; give a file name for the output")
        if folder and not any(out.iterdir()):
            check_writable_place(out)
            return out
        _refuse_if_busy(out)  # a job writing it now: say so, not what its half-made state lacks
        if not overwrite:
            raise OutputExists(out, "already exists")
        if folder and read_manifest(out) is None:
            raise InputError(out, f"has no manifest ({MANIFEST}): it was not made by this "
                                  "version of geotiles/g2cl, so {overwrite} will not replace it; "
                                  "remove it yourself or choose another output",
                             arguments={"overwrite": "overwrite=True"})
    check_writable_place(out)
    return out


# --- locks --------------------------------------------------------------------------------------


def _refuse_if_busy(target: Path) -> None:
    """OutputBusy when another process holds ``target``'s lock now: the lock taken and let go at
    once (a lock file left by a killed process is not held; this process's own hold is
    re-entrant)."""
    if lock_path(target).exists():
        with locked(target):
            pass


# --- staged folders -----------------------------------------------------------------------------


def _stale_staging(out: Path) -> list[Path]:
    return sorted(out.parent.glob(f".{out.name}.*.partial")) + [
        p for p in (out.parent / f".{out.name}.partial", out.parent / f".{out.name}.old") if p.exists()
    ]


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
    out = check_destination(out, inputs, overwrite=overwrite)
    with locked(out):
        for stale in _stale_staging(out):  # left by an interrupted run: never resumed half-made
            shutil.rmtree(stale, ignore_errors=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
        os.chmod(staging, folder_mode())
        try:
            yield staging
            write_manifest(staging, command, **facts)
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
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
        os.replace(out, old / out.name)
    out.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staging, out)
    if then is not None:
        try:
            then()
        except BaseException:
            os.replace(out, staging)
            if old is not None:
                os.replace(old / out.name, out)
                shutil.rmtree(old, ignore_errors=True)
            raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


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
            shutil.rmtree(stale, ignore_errors=True)
        staging = Path(tempfile.mkdtemp(prefix=prefix, suffix=".partial", dir=root))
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
    if out.exists():
        for old in out.parent.glob(f".{out.name}.*.old"):  # the swap had finished
            shutil.rmtree(old, ignore_errors=True)
        return
    for old in sorted(out.parent.glob(f".{out.name}.*.old")):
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
            out = check_destination(out, inputs, overwrite=overwrite)
        existed = out.exists()
        if existed and not keep and any(out.iterdir()):
            for child in out.iterdir():
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                else:
                    child.unlink()
        out.mkdir(parents=True, exist_ok=True)
        if read_manifest(out) is None:
            write_manifest(out, command, **facts)
        try:
            yield out
        except BaseException:
            if not existed and not (worth_keeping is not None and worth_keeping(out)):
                shutil.rmtree(out, ignore_errors=True)
            raise
