"""The resumable run folder of a pipeline: RUN/pipeline.json, its lock, and its messages.

RUN/pipeline.json holds the settings of the run and the steps finished with them. A rerun with
the same settings skips finished steps (training resumes from its last checkpoint); other
settings are refused unless the run is started again (``overwrite``), so outputs never mix.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from collections.abc import Iterable
from contextlib import ExitStack
from pathlib import Path

from geotiles import journal
from geotiles.outputs import (
    OutputExists,
    check_destination,
    locked,
    read_manifest,
    record,
    write_manifest,
    write_text_atomic,
)

STATE_FILE = "pipeline.json"


class Run:
    """RUN/pipeline.json: the settings and the steps finished with them.

    The run holds RUN's lock for the life of the process, so a second pipeline on the same RUN
    stops at once. ``overwrite`` starts again only in a folder this project made
    (geotiles.outputs) that holds none of the ``inputs``.
    """

    def __init__(self, out: Path, settings: dict, overwrite: bool,
                 inputs: Iterable[str | os.PathLike] = (),
                 command: str = "pipeline"):
        settings = json.loads(json.dumps(settings))  # as stored: tuples become lists
        self.out = out = Path(os.path.abspath(out))
        self.path = out / STATE_FILE
        self._held = ExitStack()
        self._held.enter_context(locked(out))
        self._made_here = not out.exists()
        if out.exists() and any(out.iterdir()):
            state = _read_state(self.path)
            if state is None or state["settings"] != settings:
                why = "was made with other settings" if state else "is not a pipeline run"
                try:  # refuses what overwrite could not replace before advising it
                    check_destination(out, inputs, overwrite=overwrite, command=command,
                                      in_place=True)
                except OutputExists:
                    raise OutputExists(out, why) from None
                for child in out.iterdir():
                    if child.is_dir() and not child.is_symlink():
                        shutil.rmtree(child)
                    else:
                        child.unlink()
        else:
            check_destination(out, inputs, command=command, in_place=True)
        out.mkdir(parents=True, exist_ok=True)
        if read_manifest(out) is None:  # a run continued without one: its files are not listed
            write_manifest(out, command, listed=not any(out.iterdir()))
        record([out])
        journal.opened(out)
        self.state = json.loads(self.path.read_text()) if self.path.is_file() else {
            "settings": settings, "done": {}}
        self._save()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, traceback):
        """A run that failed before any step finished, in a folder it made, leaves nothing."""
        if exc_type is not None and self._made_here and not self.state["done"]:
            shutil.rmtree(self.out, ignore_errors=True)
        journal.closed(self.out, finished=exc_type is None)
        self.close()

    def close(self) -> None:
        """Release RUN's lock (it is released at process exit otherwise)."""
        self._held.close()

    def done(self, step: str) -> bool:
        return step in self.state["done"]

    def finish(self, step: str, **facts: object) -> None:
        self.state["done"][step] = facts
        self._save()

    def _save(self) -> None:
        write_text_atomic(self.path, json.dumps(self.state, indent=2))


def _read_state(path: Path) -> dict | None:
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) and "settings" in state and "done" in state else None


QUIET = False  # set by a pipeline's -q: then only errors reach stderr


def log(message: str) -> None:
    if not QUIET:
        print(f"[{Path(sys.argv[0]).stem}] {message}", file=sys.stderr, flush=True)
