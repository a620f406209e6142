"""A new region with no training there: cut the user's map, embed it with the base model (or a
given one), then localise and track the user's photos; no orthophoto, no GPU.

Results in RUN: ``data`` (the tiles and index.gpkg), ``gallery`` (the map embedded once, for
``g2cl localise --gallery``), ``fixes.csv`` and ``fixes.gpkg`` (one row per photo), ``track``
(filtered and smoothed tracks, track.gpkg, track.png) and ``report.md``; with EXIF GPS in the
photos, ``errors_map.png`` and the errors in metres. Each step records itself in
RUN/pipeline.json like the region pipeline's: a rerun with the same settings skips what is
done, other settings are refused without ``overwrite``.

No test view exists to calibrate the retrieval's confidence on, so an unregistered photo gets
no fix (stage ``none``) however sure its top tile looks; ``register`` gives registered fixes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import pandas as pd

from geotiles.cut import cut
from geotiles.index import read_index
from geotiles.outputs import atomic_file, write_text_atomic

from ..model.base import model_or_base
from ..model.checkpoint import file_sha256, model_file
from ..model.devices import resolve_device
from .presets import PRESETS, cut_options
from .report import _facts, _flat
from .run import Run, log

# What a user may change of the tiles (the default preset's otherwise: 62 m on a 20 m grid).
TILE_SETTINGS = ("size_m", "spacing_m", "scales", "tile_px", "max_invalid")


@dataclass(frozen=True)
class NewRegionJob:
    rasters: tuple[str, ...]
    out: str
    photos: str | None = None
    model: str | None = None  # None: the shipped base model
    nodata: float | None = None
    tiles: dict = field(default_factory=dict)  # TILE_SETTINGS fields
    register: bool = False
    track: bool = False
    device: str = "auto"
    overwrite: bool = False
    progress: bool = False


def run_new_region(job: NewRegionJob) -> Path:
    """Run (or pick up) the chain for ``job``; returns RUN/report.md."""
    unknown = set(job.tiles) - set(TILE_SETTINGS)
    if unknown:
        raise ValueError(f"not a tile setting: {', '.join(sorted(unknown))}")
    if job.track and not job.photos:
        raise ValueError("tracking needs the photos (photos=...)")
    preset = replace(PRESETS["default"], **job.tiles)
    options = cut_options(preset, job.nodata)  # refuses a cut that cannot work, before any folder
    model = model_file(model_or_base(job.model)).resolve()
    settings = {"rasters": [str(Path(r).resolve()) for r in job.rasters], "nodata": job.nodata,
                "tiles": {name: getattr(preset, name) for name in TILE_SETTINGS},
                "model": str(model), "model_sha256": file_sha256(model),
                "photos": None if job.photos is None else str(Path(job.photos).resolve()),
                "register": job.register, "track": job.track, "device": job.device}
    inputs = [*job.rasters, model, *([job.photos] if job.photos else [])]
    with Run(Path(job.out), settings, job.overwrite, inputs, "pipelines/localise_region.py") as run:
        return _run_steps(run, job, options, model)


def _run_steps(run: Run, job: NewRegionJob, options, model: Path) -> Path:
    from ..deploy.engines import load_engine
    from ..search.gallery import build_gallery, read_gallery
    from ..search.map import SearchMap

    started = time.perf_counter()
    data, gallery_dir = run.out / "data", run.out / "gallery"
    if not run.done("cut"):
        log("cutting the map into tiles")
        cut(job.rasters, data, options, overwrite=True, progress=job.progress)
        run.finish("cut", seconds=round(time.perf_counter() - started, 1))
    engine = load_engine(model, device=resolve_device(job.device))
    index = read_index(data)
    if not run.done("gallery"):
        log(f"embedding {len(index.satellite())} tiles with {model.name}")
        meta = build_gallery(engine, index, gallery_dir, overwrite=True, inputs=[data, model],
                             progress=job.progress)
        run.finish("gallery", tiles=meta["count"], seconds=round(time.perf_counter() - started, 1))
    search_map = SearchMap.from_gallery(read_gallery(gallery_dir), engine, index)
    fixes = _photos(run, job, engine, search_map, started) if job.photos else None
    track = _track(run, job, engine, search_map, started) if job.track else None
    _write_report(run, fixes, track)
    log(f"done in {time.perf_counter() - started:.0f} s: {run.out / 'report.md'}")
    return run.out / "report.md"


def _registration(job: NewRegionJob):
    from ..position.settings import RegisterConfig

    return RegisterConfig() if job.register else None


def _photos(run: Run, job: NewRegionJob, engine, search_map, started: float) -> pd.DataFrame:
    """The photos localised into RUN/fixes.csv and RUN/fixes.gpkg (and errors_map.png where
    their EXIF GPS gives the truth)."""
    if not run.done("localise"):
        from geotiles.photos import find_photos

        from ..deploy.fixes import write_fixes
        from ..position.localise import localise

        log("localising the photos")
        table, _ = localise(engine, search_map, find_photos(job.photos),
                            register=_registration(job))
        write_fixes(table, run.out / "fixes.gpkg")
        with atomic_file(run.out / "fixes.csv") as temporary:
            table.to_csv(temporary, index=False)
        if "error_m" in table and table["error_m"].notna().any():
            _error_map(run.out / "errors_map.png", table, search_map)
        run.finish("localise", photos=len(table), seconds=round(time.perf_counter() - started, 1))
    return pd.read_csv(run.out / "fixes.csv")


def _error_map(path: Path, table: pd.DataFrame, search_map) -> None:
    from ..evaluation.plots import plot_error_map

    predictions = pd.DataFrame({"true_lon": table["gps_lon"], "true_lat": table["gps_lat"],
                                "top1_lon": table["lon"], "top1_lat": table["lat"],
                                "top1_error_m": table["error_m"]})
    with atomic_file(path) as temporary:  # the run folder lists what it holds
        plot_error_map(temporary, predictions, search_map.tiles, search_map.index.image_path)


def _track(run: Run, job: NewRegionJob, engine, search_map, started: float) -> dict:
    """The photos tracked as one flight into RUN/track."""
    import json

    if not run.done("track"):
        from ..deploy.track_files import write_track
        from ..position.sequences import photo_sequence
        from ..position.settings import TrackConfig
        from ..position.track import track_sequences

        log("tracking the photos as one flight")
        frames, metrics = track_sequences(engine, search_map, [photo_sequence(job.photos)],
                                          TrackConfig().for_model(engine.card),
                                          register=_registration(job))
        write_track(run.out / "track", frames, metrics, search_map)
        run.finish("track", frames=metrics["frames"],
                   seconds=round(time.perf_counter() - started, 1))
    return json.loads((run.out / "track" / "metrics.json").read_text())


def _photo_errors(fixes: pd.DataFrame) -> list[str]:
    """The report's lines on the photos' errors against their EXIF GPS: the top-1 tile centre
    of every photo, and the fix of those that have one."""
    errors = fixes["error_m"]
    lines = [f"Top-1 tile centre against the EXIF GPS: median {errors.median():.1f} m, "
             f"within 20 m {(errors < 20).mean():.0%}."]
    fixed = fixes["fix_error_m"].dropna() if "fix_error_m" in fixes else pd.Series(dtype=float)
    if len(fixed):
        lines[0] += (f" The {len(fixed)} fixes: median {fixed.median():.2f} m, "
                     f"within 5 m {(fixed < 5).mean():.0%}.")
    lines += ["", "![photos' top-1 estimates against their EXIF GPS](errors_map.png)", "",
              "| photo | top-1 error (m) | fix error (m) | stage |", "|---|---|---|---|"]
    for row in fixes.itertuples():
        fix_error = getattr(row, "fix_error_m", math.nan)
        lines.append(f"| {Path(row.image).name} | {row.error_m:.1f} | "
                     f"{'' if math.isnan(fix_error) else f'{fix_error:.2f}'} | {row.stage} |")
    return lines + [""]


def _track_errors(track: dict) -> str:
    """The tracked flight's errors against the photos' EXIF GPS, where they have it."""
    parts = []
    for name, sequence in track.get("sequences", {}).items():
        for kind in ("filtered", "smoothed"):
            if kind in sequence:
                parts.append(f"{kind} median {sequence[kind]['median_m']:.2f} m")
        if parts:
            return f" Against the EXIF GPS ({name}): " + ", ".join(parts) + "."
    return ""


def _write_report(run: Run, fixes: pd.DataFrame | None, track: dict | None) -> None:
    lines = ["# New region, no training there", "",
             f"Model: `{run.state['settings']['model']}` (sha256 "
             f"`{run.state['settings']['model_sha256'][:12]}...`). Gallery: `gallery/`, for "
             "`g2cl localise PHOTOS --gallery gallery`.", ""]
    if fixes is not None:
        stages = fixes["stage"].value_counts().to_dict() if "stage" in fixes else {}
        lines += ["## Photos", "", f"{len(fixes)} photos: " + ", ".join(
            f"{count} {stage}" for stage, count in stages.items()) + " (`fixes.gpkg`, `fixes.csv`). "
            "Without test views there is no calibration, so a photo that does not register has "
            "no fix; its top-1 tile centre is in `lon`, `lat`.", ""]
        if "error_m" in fixes and fixes["error_m"].notna().any():
            lines += _photo_errors(fixes)
    if track is not None:
        lines += ["## Track", "", f"{track['frames']} frames, {track['rejected']} raw fixes "
                  "rejected (`track/track.gpkg`, `track/track.png`)." + _track_errors(track), "",
                  "![the tracked flight](track/track.png)", ""]
    lines += ["## Settings", "", "| setting | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in _flat(run.state["settings"])]
    lines += ["", "## Steps", "", "| step | facts |", "|---|---|"]
    lines += [f"| {step} | {_facts(facts)} |" for step, facts in run.state["done"].items()]
    write_text_atomic(run.out / "report.md", "\n".join(lines) + "\n")

