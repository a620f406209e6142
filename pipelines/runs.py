"""What the pipelines share: the resumable run directory, training, evaluation, the report.

A run directory holds pipeline.json: the settings of the run and the steps finished with them.
A rerun with the same settings skips finished steps (training resumes from its last
checkpoint); other settings are refused without --overwrite, so outputs never mix.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import click
import pandas as pd

from geotiles.errors import InputError
from geotiles.index import read_index

STATE_FILE = "pipeline.json"


class Run:
    """RUN/pipeline.json: the settings and the steps finished with them."""

    def __init__(self, out: Path, settings: dict, overwrite: bool):
        settings = json.loads(json.dumps(settings))  # as stored: tuples become lists
        self.out = out
        self.path = out / STATE_FILE
        if out.exists() and any(out.iterdir()):
            state = json.loads(self.path.read_text()) if self.path.is_file() else None
            if state is None or state["settings"] != settings:
                if not overwrite:
                    why = "was made with other settings" if state else "is not a pipeline run"
                    raise InputError(out, f"{why}; pass --overwrite to start it again")
                shutil.rmtree(out)
        out.mkdir(parents=True, exist_ok=True)
        self.state = json.loads(self.path.read_text()) if self.path.is_file() else {
            "settings": settings, "done": {}}
        self._save()

    def done(self, step: str) -> bool:
        return step in self.state["done"]

    def finish(self, step: str, **facts) -> None:
        self.state["done"][step] = facts
        self._save()

    def _save(self) -> None:
        tmp = self.path.with_suffix(".json.partial")
        tmp.write_text(json.dumps(self.state, indent=2))
        os.replace(tmp, self.path)


def log(message: str) -> None:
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
    tmp = out / "report.md.partial"
    tmp.write_text("\n".join(lines))
    os.replace(tmp, out / "report.md")


def exit_cleanly(main) -> None:
    """Run ``main`` and turn an InputError into one line on stderr and exit code 1."""
    try:
        sys.exit(main())
    except InputError as exc:
        click.ClickException(str(exc)).show()
        sys.exit(1)
