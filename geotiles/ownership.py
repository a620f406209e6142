"""What an output may replace: the manifest every folder a command makes carries, the list of the
files written into it, and the outputs that are neither a file nor a folder.

- **Manifest** (:data:`MANIFEST`): the tool, the command that made the folder (``made_by``) and
  the count, sha256 and keyed digest (:func:`geotiles.vouch.vouch`: an HMAC under the user's key, which a
  list written by hand cannot carry) of its **list of files** (:data:`LISTING`, beside it): one
  line per file (its size, modification time and path), a folder that carries its own manifest
  (a pipeline run's ``data``) as one line. The list is written when the folder is published,
  and kept true by :func:`record`: every file or subtree that :mod:`geotiles.outputs` renames
  into a folder whose lock this process holds (an update of a dataset, a checkpoint of a
  training run, a step of a pipeline run) is recorded in the list of that folder.
- **Replacing** (:func:`check_owned`): ``--overwrite`` replaces a folder only when it was made by
  the same command (a rerun: no command replaces another's output, a gallery never a dataset)
  and everything in it is on the list with the size and time it was written with. Otherwise it refuses,
  naming the first file that is not: a user's file added to a dataset, or one changed since.
  A manifest without a list, or with one it does not vouch for (an older version's, one written
  by hand, one from another user's key), vouches for nothing: the folder may then be replaced
  only if it holds nothing else. The leftovers of interrupted writes are ours and do not count
  where they are recognisably ours (:func:`geotiles.scratch.is_our_scratch`); a user's ``.thesis.old`` is not.
- **Special files** (:func:`geotiles.special_files.special_kind`): a device, FIFO or socket (or a link to one) is
  refused as an output, with or without ``overwrite``, and named as what it is.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from . import __version__, journal
from .errors import InputError, literal
from .locks import check_writable_place, held, refuse_if_busy
from .scratch import (
    SCRATCH_MARK,
    ScratchFile,
    is_our_scratch,
    is_scratch,
    mark_scratch,
    unmark_scratch,
)
from .special_files import refuse_special_arguments, special_kind
from .vouch import key_file, vouch

__all__ = [  # the scratch, special-file and key rules are part of these: named here too
    "LISTING", "MANIFEST", "OWNED", "SCRATCH_MARK", "TOOL", "OutputExists", "check_destination",
    "check_owned", "is_our_scratch", "is_scratch", "key_file", "mark_scratch", "read_manifest",
    "record", "refuse_special_arguments", "special_kind", "unmark_scratch", "write_manifest",
]

MANIFEST = ".geotiles-g2cl.json"
LISTING = ".geotiles-g2cl.files"
TOOL = "geotiles-g2cl"
OWNED = "owned"  # the list's entry of a folder that carries its own manifest

_OVERWRITE = {"overwrite": "overwrite=True"}


class OutputExists(InputError):
    """The output is already there and ``overwrite`` was not asked for. The CLI names its flag."""


# --- the manifest and its list ------------------------------------------------------------------


def read_manifest(folder: str | os.PathLike) -> dict | None:
    """The manifest of a folder this project made, or None."""
    try:
        content = json.loads((Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return content if isinstance(content, dict) and content.get("tool") == TOOL else None


def write_manifest(folder: str | os.PathLike, command: str, *, listed: bool = True,
                   **facts: Any) -> None:
    """The manifest of ``folder``, made by ``command``; ``listed``: with the list of what the
    folder holds now (all of it written by ``command``: a staging folder, a new folder)."""
    folder = Path(folder)
    # No time stamp: a rerun with the same arguments makes the same bytes.
    content = {"tool": TOOL, "made_by": command, "version": __version__, **facts}
    _write(folder, content, _walk(folder) if listed else None)


def _write(folder: Path, manifest: dict, entries: Iterable[tuple[str, str]] | None) -> None:
    """The list (when ``entries``) and then the manifest that vouches for it, each renamed into
    place (a process killed between them leaves a list its manifest disowns: nothing is ours)."""
    manifest = {k: v for k, v in manifest.items() if k != "files"}
    if entries is not None:
        digest, count = hashlib.sha256(), 0
        with ScratchFile(folder / LISTING) as (stream, listing):
            for rel, value in entries:
                line = f"{value}\t{_escape(rel)}\n".encode("utf-8", "surrogateescape")
                stream.write(line)
                digest.update(line)
                count += 1
        sha256 = digest.hexdigest()
        manifest["files"] = {"count": count, "sha256": sha256, "mac": vouch(count, sha256)}
        os.replace(listing, folder / LISTING)
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    with ScratchFile(folder / MANIFEST) as (stream, temporary):
        stream.write(text.encode())
    os.replace(temporary, folder / MANIFEST)


def _escape(rel: str) -> str:
    return rel.replace("%", "%25").replace("\t", "%09").replace("\n", "%0A").replace("\r", "%0D")


def _unescape(text: str) -> str:
    return text.replace("%0D", "\r").replace("%0A", "\n").replace("%09", "\t").replace("%25", "%")


def _key(rel: str) -> str:
    """The list's order: path by path component, the order of a walk that sorts each folder."""
    return rel.replace("/", "\0")


def _walk(folder: Path, prefix: str = "") -> Iterator[tuple[str, str]]:
    """(path, size or OWNED) of everything in ``folder`` but scratch, the manifest and its list,
    in the list's order; a folder with its own manifest is one entry, not walked into."""
    with os.scandir(folder) as scan:
        entries = sorted(scan, key=lambda entry: entry.name)
    for entry in entries:
        if not prefix and entry.name in (MANIFEST, LISTING, SCRATCH_MARK):
            continue
        if is_scratch(entry.name) and is_our_scratch(entry.path):
            continue
        rel = prefix + entry.name
        if entry.is_dir(follow_symlinks=False):
            if os.path.lexists(os.path.join(entry.path, MANIFEST)):
                yield rel, OWNED
            else:
                yield from _walk(Path(entry.path), rel + "/")
        else:
            yield rel, _file_value(entry.stat(follow_symlinks=False))


def _file_value(info: os.stat_result) -> str:
    """A file's entry in a list: its size and modification time (ns). An edit that keeps the
    size (SQLite rewrites whole pages; a tile overwritten in place) changes the time."""
    return f"{info.st_size}:{info.st_mtime_ns}"


class _Listing:
    """The entries of a folder's list, read once; afterwards :attr:`valid` says whether they are
    the ones its manifest vouches for (count and sha256)."""

    def __init__(self, folder: Path, manifest: dict):
        files = manifest.get("files")
        self.expected = (files.get("count"), files.get("sha256"), files.get("mac")) if isinstance(
            files, dict) else None
        self.path, self.valid = folder / LISTING, False

    def __iter__(self) -> Iterator[tuple[str, str]]:
        if self.expected is None or not self.path.is_file():
            return
        digest, count = hashlib.sha256(), 0
        with open(self.path, "rb") as stream:
            for line in stream:
                digest.update(line)
                count += 1
                value, _, rel = line.decode("utf-8", "surrogateescape").rstrip("\n").partition("\t")
                yield _unescape(rel), value
        sha256 = digest.hexdigest()
        mac = vouch(count, sha256)
        self.valid = (count, sha256) == self.expected[:2] and mac is not None and isinstance(
            self.expected[2], str) and hmac.compare_digest(mac, self.expected[2])


# --- keeping the list true ----------------------------------------------------------------------


def record(paths: Iterable[str | os.PathLike]) -> None:
    """Put what is now at each of ``paths`` (a file, a subtree, a folder with its own manifest;
    nothing: it was removed) on the list of the nearest folder above it whose lock this process
    holds, if that folder has a list. Writes into a staging folder wait for its publish."""
    holders = {Path(os.path.realpath(target)) for target in held()}  # however they were spelt
    for path in paths:
        path = Path(os.path.realpath(Path(path).parent)) / Path(path).name
        owner = next((folder for folder in path.parents if folder in holders), None)
        if owner is None:
            continue
        rel = path.relative_to(owner).as_posix()
        if rel in (MANIFEST, LISTING) or any(is_scratch(part) for part in rel.split("/")):
            continue  # a staging folder's files are listed when it is published
        manifest = read_manifest(owner)
        if manifest is not None:
            _merge(owner, manifest, rel, _entries_at(path, rel))


def _entries_at(path: Path, rel: str) -> Iterator[tuple[str, str]]:
    if not os.path.lexists(path):
        return iter(())
    if path.is_dir() and not path.is_symlink():
        if os.path.lexists(path / MANIFEST):
            return iter([(rel, OWNED)])
        return _walk(path, rel + "/")
    return iter([(rel, _file_value(path.lstat()))])


def _merge(owner: Path, manifest: dict, rel: str, fresh: Iterator[tuple[str, str]]) -> None:
    """The list of ``owner`` with the entries under ``rel`` replaced by ``fresh``, streamed (a
    dataset's list may name millions of tiles); left alone if it is not the one its manifest
    vouches for."""
    listing = _Listing(owner, manifest)
    if listing.expected is None:
        return
    key = _key(rel)

    def inside(entry: tuple[str, str]) -> bool:
        entry_key = _key(entry[0])
        return entry_key == key or entry_key.startswith(key + "\0")

    def merged() -> Iterator[tuple[str, str]]:
        placed = False
        for entry in listing:
            if not placed and _key(entry[0]) > key:
                yield from fresh
                placed = True
            if not inside(entry):
                yield entry
        if not placed:
            yield from fresh

    def checked() -> Iterator[tuple[str, str]]:
        yield from merged()
        if not listing.valid:  # known once it is read: then no list is written
            raise _Disowned

    try:
        _write(owner, manifest, checked())
    except _Disowned:
        pass


class _Disowned(Exception):
    """A folder's list is not the one its manifest vouches for."""


# --- what may be replaced -----------------------------------------------------------------------


def check_owned(folder: str | os.PathLike, command: str | None = None) -> None:
    """Refuse (InputError) to replace ``folder`` unless it is wholly an output of ``command``
    (None: of whichever command made it): see the module's rules."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    if manifest is None:
        raise InputError(folder, f"has no manifest ({MANIFEST}): it was not made by this "
                                 "version of geotiles/g2cl, so {overwrite} will not replace it; "
                                 "remove it yourself or choose another output", arguments=_OVERWRITE)
    made_by = _made_by(manifest)
    if command is not None and manifest.get("made_by") != command:
        raise InputError(folder, f"was made by {made_by}, not by {literal(command)}, so {{overwrite}} will "
                                 "not replace it; choose another output", arguments=_OVERWRITE)
    problem = _first_stranger(folder, manifest, "")
    if problem is not None:
        raise InputError(folder, problem, arguments=_OVERWRITE)


def _first_stranger(folder: Path, manifest: dict, prefix: str) -> str | None:
    """What keeps ``folder`` from being replaced (its first file that is not on its list, or a
    list its manifest disowns), or None; ``prefix`` names it inside the folder checked."""
    made_by = _made_by(manifest)
    listing = _Listing(folder, manifest)
    if listing.expected is not None:  # a list not vouched for is named as such, whatever it says
        for _ in listing:
            pass
        if not listing.valid:
            return _unvouched(prefix)
    listed = iter(listing)
    current = next(listed, None)
    for rel, value in _walk(folder):
        name = literal(prefix + rel)
        while current is not None and _key(current[0]) < _key(rel):
            current = next(listed, None)
        if listing.expected is None:
            return (f"holds {name}, and its manifest ({literal(prefix)}{MANIFEST}) lists no files "
                    "(an older version of geotiles/g2cl made it, or another program wrote it), so "
                    "{overwrite} will not replace it; remove it yourself or choose another output")
        if current is None or current[0] != rel or (OWNED in (value, current[1]) and value != current[1]):
            return f"holds {name}, which {made_by} did not write; move it away or choose another output"
        if value != current[1]:
            return (f"holds {name}, changed since {made_by} wrote it (its size or time); move "
                    "it away or choose another output")
        if value == OWNED:
            inner = read_manifest(folder / rel)
            problem = (f"holds {name}, which {made_by} did not write; move it away or choose "
                       "another output") if inner is None else _first_stranger(
                           folder / rel, inner, f"{prefix}{rel}/")
            if problem is not None:
                return problem
    return None


def _unvouched(prefix: str) -> str:
    """Why a folder whose list is not vouched for is not replaced: a list written elsewhere (by
    hand, by another user), or no key here to vouch with at all."""
    why = "" if vouch(0, "") is not None else (
        f" (no key to vouch with: {key_file()} can be neither read nor made)")
    return (f"has a list of files ({literal(prefix)}{LISTING}) that its manifest does not vouch "
            f"for{why}, so {{overwrite}} will not replace it; remove it yourself or choose "
            "another output")


def _made_by(manifest: dict) -> str:
    """The manifest's command, as words safe in a message (it is the file's content: a forged
    one could hold anything)."""
    made_by = manifest.get("made_by")
    if isinstance(made_by, str) and re.fullmatch(r"[\w./ -]{1,60}", made_by):
        return literal(made_by)
    return "another command"


def _is_within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_destination(out: str | os.PathLike, inputs: Iterable[str | os.PathLike] = (), *,
                      overwrite: bool = False, folder: bool = True, command: str | None = None,
                      in_place: bool = False) -> Path:
    """The absolute ``out`` after the ownership rules; raises before anything is written.

    ``inputs`` are the files and folders the command reads: ``out`` may not be one of them nor
    hold one. An existing non-empty ``out`` needs ``overwrite`` and, for a folder, to be wholly
    an output of ``command`` (:func:`check_owned`). A folder that is not written ``in_place`` is
    replaced by a rename, so it may not hold the current folder.
    """
    out = Path(os.path.abspath(out))
    if out == Path(out.anchor):
        raise InputError(out, "is the root of the file system; choose a folder for the output")
    kind = special_kind(out)
    if kind is not None:
        raise InputError(out, f"is {kind}, not {'a folder' if folder else 'a file'}")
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
        if folder and not in_place:
            _refuse_current_folder(out)
        if not folder or any(out.iterdir()):
            refuse_if_busy(out)  # a job writing it now: say so, not what its half-made state lacks
            if folder:  # before any advice to overwrite: never advise what would be refused
                check_owned(out, command)
            else:
                _refuse_part_of_folder(out)
            if not overwrite:
                raise OutputExists(out, "already exists")
    check_writable_place(out)
    journal.declare(out)
    return out


def _refuse_part_of_folder(out: Path) -> None:
    """Refuse a file output that is part of a folder a command made: its manifest or list, or a
    file on that list (``--out DATASET/index.gpkg`` would replace the dataset's index). A file
    written there from elsewhere (``g2cl localise --out DATASET/fixes.csv``) is not on the list
    and may be replaced by its own command."""
    real = Path(os.path.realpath(out))
    for owner in real.parents:
        manifest = read_manifest(owner)
        if manifest is None:
            continue
        rel = real.relative_to(owner).as_posix()
        listed = rel in (MANIFEST, LISTING) or any(
            name == rel or (value == OWNED and rel.startswith(name + "/"))
            for name, value in _Listing(owner, manifest))
        if listed:
            raise InputError(out, f"is part of {owner}, made by {_made_by(manifest)}, so "
                                  "{overwrite} will not replace it; choose another output",
                             arguments=_OVERWRITE)
        return


def _refuse_current_folder(out: Path) -> None:
    try:
        here = Path(os.getcwd())
    except OSError:  # the current folder was deleted: nothing of it to keep
        return
    if _is_within(here, out.resolve()):
        raise InputError(out, "is the current folder (or holds it), which the output would replace "
                              "whole, leaving this shell in a deleted folder; run the command from "
                              "another folder")
