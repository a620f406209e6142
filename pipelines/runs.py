"""What the pipelines share: the resumable run directory, training, evaluation, the report.

A run directory holds pipeline.json: the settings of the run and the steps finished with them.
A rerun with the same settings skips finished steps (training resumes from its last
checkpoint); other settings are refused without --overwrite, so outputs never mix.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
from contextlib import ExitStack
from pathlib import Path

import click
import pandas as pd

from geotiles.errors import InputError
from geotiles.outputs import (
    check_destination,
    failure_message,
    locked,
    read_manifest,
    write_manifest,
    write_text_atomic,
)
from geotiles.index import read_index

STATE_FILE = "pipeline.json"


class Run:
    """RUN/pipeline.json: the settings and the steps finished with them.

    The run holds RUN's lock for the life of the process, so a second pipeline on the same RUN
    stops at once. ``--overwrite`` starts again only in a folder this project made
    (geotiles.outputs) that holds none of the ``inputs``.
    """

    def __init__(self, out: Path, settings: dict, overwrite: bool, inputs=(),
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
                if not overwrite:
                    why = "was made with other settings" if state else "is not a pipeline run"
                    raise InputError(out, f"{why}; pass --overwrite to start it again")
                check_destination(out, inputs, overwrite=True)
                for child in out.iterdir():
                    if child.is_dir() and not child.is_symlink():
                        shutil.rmtree(child)
                    else:
                        child.unlink()
        else:
            check_destination(out, inputs)
        out.mkdir(parents=True, exist_ok=True)
        if read_manifest(out) is None:
            write_manifest(out, command)
        self.state = json.loads(self.path.read_text()) if self.path.is_file() else {
            "settings": settings, "done": {}}
        self._save()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, traceback):
        """A run that failed before any step finished, in a folder it made, leaves nothing."""
        if exc_type is not None and self._made_here and not self.state["done"]:
            shutil.rmtree(self.out, ignore_errors=True)
        self.close()

    def close(self) -> None:
        """Release RUN's lock (it is released at process exit otherwise)."""
        self._held.close()

    def done(self, step: str) -> bool:
        return step in self.state["done"]

    def finish(self, step: str, **facts) -> None:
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


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr and exit code 1, like the CLIs'."""

    def error(self, message):
        self.exit(1, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")


def finite_float(text: str) -> float:
    """An argparse type: a float that is neither NaN nor infinite."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


QUIET = False  # set by a pipeline's -q: then only errors reach stderr


def log(message: str) -> None:
    if not QUIET:
        print(f"[{Path(sys.argv[0]).stem}] {message}", file=sys.stderr, flush=True)


def device_name(requested: str) -> str:
    import torch

    if requested != "auto":
        return requested
    return "cuda" if torch.cuda.is_available() else "cpu"


def train_step(run: Run, config, progress: bool) -> None:
    """Train into RUN/train, resuming an interrupted training of this run."""
    from g2cl.train import train

    resume = (run.out / "train" / "last.pt").is_file()
    train(config, run.out / "train", resume=resume, overwrite=not resume,
          progress=progress)


def evaluate_step(run: Run, data: Path, device: str, progress: bool) -> dict:
    """Evaluate RUN/train's last checkpoint (never one picked on the test views) on the index in
    ``data`` into RUN/eval."""
    from g2cl.checkpoint import load_encoder
    from g2cl.evaluate import evaluate

    encoder, config = load_encoder(run.out / "train", device=device_name(device))
    return evaluate(encoder, read_index(data), run.out / "eval", image_size=config.image_size,
                    temperature=config.tau, north_up=config.north_up, setting=config.setting,
                    device=device_name(device), overwrite=True, progress=progress)


def write_report(out: Path, run: Run, metrics: dict, title: str, photos: pd.DataFrame | None = None) -> None:
    settings = run.state["settings"]
    done = run.state["done"]
    lines = [
        f"# {title}", "",
        "Settings: `" + json.dumps(settings) + "`", "",
        "| step | facts |", "|---|---|",
    ]
    lines += [f"| {step} | {json.dumps(facts)} |" for step, facts in done.items()]
    lines += ["", "## Retrieval and localisation (query = UAV views of the test split)", "",
              "```json", json.dumps({k: v for k, v in metrics.items() if k != "files"}, indent=2), "```", "",
              "Plots: " + ", ".join(f"![{p}](eval/{p})" for p in metrics.get("files", {}).get("plots", [])),
              ""]
    if photos is not None:
        errors = photos["error_m"]
        lines += ["## Real photos (EXIF GPS as truth)", "",
                  f"{len(photos)} photos: median error {errors.median():.1f} m, mean {errors.mean():.1f} m, "
                  f"within 10 m: {(errors < 10).mean():.0%}.", "",
                  "| photo | error (m) | confidence |", "|---|---|---|"]
        lines += [f"| {Path(r.image).name} | {r.error_m:.1f} | {r.confidence:.2f} |" for r in photos.itertuples()]
        lines.append("")
    write_text_atomic(out / "report.md", "\n".join(lines))


def exit_cleanly(main) -> None:
    """Run ``main``; an expected failure (bad input, a file system or decoder error) becomes
    one line on stderr and exit code 1, and SIGTERM unwinds like Ctrl-C so temporary files go."""
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        click.echo("Aborted!", err=True)
        sys.exit(1)
    except Exception as exc:
        message = failure_message(exc)
        if message is None:
            raise
        click.ClickException(message).show()
        sys.exit(1)


def _interrupt(signum, frame):
    raise KeyboardInterrupt
