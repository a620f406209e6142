"""Real-flight faults (issue 36): a compass that lies, a map with holes, and fixes that say
"none" when the evidence is weak.

    python -m benchmarks.bench_faults                       # every part
    python -m benchmarks.bench_faults --parts brighton,banepa-xp,calibration

- ``brighton``: the README's Brighton region run (``bench_track``'s, cached under
  ``benchmarks/_work/track/brighton``), its calibration from ``g2cl evaluate`` (fitted on its
  buffer views), then the 18 real photos localised (``--register --calibration``) and tracked
  (``track --register --calibration``) against their EXIF GPS, per photo.
- ``banepa-xp``: the region's row-8 model (``bench_track``'s), then in a copy of its dataset
  lawnmower flights over the test split (the region's surveys, seed 103) whose compass lies:
  offset 25 deg, noise 15 deg, reversed on every second leg. Tracked retrieval only and with
  registration, and retrieval only with ``bench_headings``' heading-doubt model under
  ``--heading unknown`` (the compass ignored). Then the same flights over a map with holes:
  the satellite tiles of every location within 25 m of each flight's middle frame removed
  (the frames there keep their true positions and are flagged ``off_map``). Retrieval alone
  under heading priors (the true heading, its flip, ``--heading unknown``) is
  ``benchmarks/bench_headings.py``'s.
- ``calibration``: ``g2cl evaluate`` of banepa-xp, zanzibar-xp and naip-xt with their row-8
  models: the calibration block (fitted on the buffer split, tested on the test split).

Nothing here reads ``../shared/data/holdout``. The settings were chosen before these runs: the
heading prior's defaults (sigma 15 deg, flips, k = 4) and the flip weight (0.3) on the shipped
sample's test views, the stage rules (P(within 20 m) >= 0.99; posterior mass within 20 m >=
0.95) on the sample's flights. Results: ``benchmarks/results/faults.md``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from geotiles.outputs import write_text_atomic

from .bench_headings import DOUBT, recipe_model
from .measure import machine, stopwatch
from .regions import REGIONS, SHARED_DATA
from .tracking import FLIGHTS, RESULTS, WORK, log, region_model

FAULTS = dict(compass_offset_deg=25.0, compass_noise_deg=15.0, compass_flip_every=2)
# The flights the registration candidates of a doubted bearing and the heading carry's rounds
# and ties were settled on (seed 102), and those the results are measured on (seed 103).
DESIGN_SEED, SEED = 102, 103
HOLE_RADIUS_M = 25.0
TWELVE = [f"DJI_00{k}.JPG" for k in range(24, 36)]  # a gallery location within 10 m of each
SIX = [f"DJI_00{k}.JPG" for k in range(18, 24)]  # over the empty part of the map
PARTS = ("brighton", "banepa-xp", "calibration")
DOUBT_LABEL = "retrieval only, heading-doubt model, --heading unknown"


def evaluate_region(data: Path, checkpoint: Path, out: Path) -> dict:
    """``g2cl evaluate`` of a region (cached; evaluated again where the cached metrics.json
    was written under another calibration rule): its metrics.json."""
    from g2cl.deploy.engines import load_engine
    from g2cl.evaluation.evaluate import evaluate
    from g2cl.search.calibration import CONFIDENT_RULE
    from geotiles.index import read_index

    cached = out / "metrics.json"
    block = json.loads(cached.read_text()).get("calibration", {}) if cached.is_file() else {}
    if block.get("rule") != CONFIDENT_RULE or "fitted_cross_validation" not in block:
        evaluate(load_engine(checkpoint), read_index(data), out, overwrite=True)
    return json.loads(cached.read_text())


def bench_brighton() -> list[str]:
    from g2cl.deploy.engines import load_engine
    from g2cl.position.localise import localise
    from g2cl.position.sequences import photo_sequence
    from g2cl.position.settings import RegisterConfig
    from g2cl.position.track import track_sequences
    from g2cl.search.calibration import read_calibration
    from g2cl.search.map import SearchMap
    from geotiles.geodesy import haversine_m
    from geotiles.index import read_index

    from .bench_track import brighton_run

    data, checkpoint = brighton_run()
    evaluated = evaluate_region(data, checkpoint, WORK / "brighton" / "eval-faults")
    calibration = read_calibration(WORK / "brighton" / "eval-faults" / "calibration.json")
    engine, index = load_engine(checkpoint), read_index(data)
    search_map = SearchMap.from_index(engine, index)
    photos = sorted((SHARED_DATA / REGIONS["brighton"].photos).glob("DJI_*.JPG"))
    table, _ = localise(engine, search_map, photos, register=RegisterConfig(),
                        calibration=calibration)
    sequence = photo_sequence(SHARED_DATA / REGIONS["brighton"].photos)
    frames, _ = track_sequences(engine, search_map, [sequence], register=RegisterConfig(),
                                calibration=calibration)
    smoothed = haversine_m(frames["smoothed_lon"], frames["smoothed_lat"], frames["true_lon"],
                           frames["true_lat"])
    lines = ["## Brighton: 18 real photos against their EXIF GPS", "",
             f"Calibration: {calibration.fitted_on}, {calibration.views} views; on the region's "
             f"test views ECE(20 m) {evaluated['calibration']['within_20m']['ece']:.3f}.", "",
             "| photo | localise stage | localise fix m | retrieval guess m | calibrated P(20 m) | "
             "track stage (smoothed) | track smoothed m |", "|" + "---|" * 7]
    for (_, row), (_, frame), error in zip(table.iterrows(), frames.iterrows(), smoothed):
        fix = "-" if row["stage"] == "none" else f"{row['fix_error_m']:.1f}"
        lines.append(f"| {Path(row['image']).name} | {row['stage']} | {fix} | "
                     f"{row['error_m']:.1f} | {row['calibrated_p20m']:.3f} | "
                     f"{frame['smoothed_stage']} | {error:.1f} |")
    names = [Path(p).name for p in table["image"]]
    twelve, six = np.isin(names, TWELVE), np.isin(names, SIX)
    fixed = (table["stage"] != "none").to_numpy()
    within = fixed & (table["fix_error_m"].to_numpy() < 5.0)
    track_fixed = (frames["smoothed_stage"] != "none").to_numpy()
    track_within = track_fixed & (smoothed < 5.0)
    lines += ["", f"Of the 12 photos with a gallery location within 10 m (DJI_0024-0035): localise "
              f"{int(within[twelve].sum())} fixes within 5 m, track {int(track_within[twelve].sum())} "
              "(goal: 11).",
              f"Of the 6 over the empty part of the map (DJI_0018-0023): fixes more than 20 m off: "
              f"localise {int((fixed & ~(table['fix_error_m'].to_numpy() < 20))[six].sum())}, track "
              f"{int((track_fixed & ~(smoothed < 20))[six].sum())} (goal: 0).", ""]
    return lines


def faulty_dataset(data: Path, seed: int = SEED) -> Path:
    """A copy of the region's dataset with its faulty-compass flights of ``seed`` (cached)."""
    from geotiles.flight import FlightConfig, fly

    target = WORK / "banepa-xp" / f"faults-s{seed}"
    if (target / "index.gpkg").is_file():
        return target
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(data, target)
    region, spec = REGIONS["banepa-xp"], FLIGHTS["banepa-xp"]
    _, ortho = region.inputs(WORK / "banepa-xp" / "inputs")
    config = FlightConfig(pattern="lawnmower", **spec["common"],
                          **{**spec["lawnmower"], "seed": seed}, **FAULTS)
    report = fly(ortho, target, config, nodata=region.nodata, overwrite=True)
    log(f"banepa-xp: {report.flights} faulty-compass flights, {report.frames} frames")
    return target


def holed_dataset(faulty: Path, sequence_id: str) -> Path:
    """A copy of ``faulty`` whose map has a hole under the middle frame of flight
    ``sequence_id``: the satellite tiles of every location within HOLE_RADIUS_M of it removed,
    and the frames farther than one grid spacing from every remaining location flagged
    ``off_map`` (cached). One flight's hole at a time: a hole under one flight must not fall
    on another's start."""
    from geotiles.geodesy import grid_spacing_m, haversine_m
    from geotiles.index import read_index, update_index
    from geotiles.photos import nearest_locations

    target = faulty.with_name(f"{faulty.name}-hole-{sequence_id.rsplit(':', 1)[-1]}")
    if (target / "index.gpkg").is_file():
        return target
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(faulty, target)
    index = read_index(target)
    frames = index.uav()
    rows = frames[frames["sequence_id"] == sequence_id].sort_values("frame")
    middle = rows.iloc[len(rows) // 2]
    locations = index.locations
    holed = np.asarray(haversine_m(locations["lon"], locations["lat"], middle["lon"],
                                   middle["lat"]) <= HOLE_RADIUS_M)
    gone = set(locations["location_id"][holed])
    tiles = index.tiles
    tiles = tiles[~((tiles["platform"] == "satellite") & tiles["location_id"].isin(gone))]
    spacing = grid_spacing_m(locations["lon"].to_numpy(), locations["lat"].to_numpy())
    uav = tiles["platform"] == "uav"
    _, distance = nearest_locations(locations[~holed], tiles.loc[uav, "lon"].to_numpy(),
                                    tiles.loc[uav, "lat"].to_numpy())
    tiles = tiles.assign(off_map=False)
    tiles.loc[uav, "off_map"] = distance > spacing
    update_index(target, tiles=tiles)
    log(f"banepa-xp: a hole of {len(gone)} locations under {sequence_id}")
    return target


def run_track(checkpoint: Path, data: Path, sequence_ids: list[str], calibration,
              register: bool, unknown_heading: bool = False) -> tuple[pd.DataFrame, dict]:
    """(frames, metrics) of ``g2cl track`` of the flights ``sequence_ids`` (``unknown_heading``:
    as ``--heading unknown``, 4 bearings a frame)."""
    from g2cl.deploy.engines import load_engine
    from g2cl.position.flight_headings import PriorSettings
    from g2cl.position.sequences import index_sequences
    from g2cl.position.settings import RegisterConfig, TrackConfig
    from g2cl.position.track import track_sequences
    from g2cl.search.map import SearchMap
    from geotiles.index import read_index

    engine, index = load_engine(checkpoint), read_index(data)
    config = TrackConfig(max_speed_m_s=FLIGHTS["banepa-xp"]["max_speed_m_s"])
    return track_sequences(engine, SearchMap.from_index(engine, index),
                           index_sequences(index, sequence_ids), config,
                           register=RegisterConfig() if register else None,
                           calibration=calibration, prior=PriorSettings(unknown=unknown_heading))


def track_rows(label: str, frames: pd.DataFrame, stages: dict) -> list[str]:
    """One table row per estimate of a tracking run (``stages``: metrics.json's, per flight)."""
    registered = frames["registered"].mean() if "registered" in frames else float("nan")
    rows = []
    for estimate in ("filtered", "smoothed"):
        fixed = (frames[f"{estimate}_stage"] != "none").to_numpy()
        error = haversine(frames, estimate)
        line = (f"| {label} | {estimate} | {registered:.1%} | {np.median(error):.2f} | "
                f"{(error < 5).mean():.1%} | {(error < 50).mean():.1%} | {fixed.mean():.1%} | "
                f"{int((fixed & ~(error < 20)).sum())} |")
        if "off_map" in frames:
            holes = [stages[s][estimate] for s in frames["sequence_id"].unique()]
            slowest = [h.get("slowest_recovery_frames") for h in holes if h.get("holes")]
            recovered = [s for s in slowest if s is not None]
            line += (f" {sum(h.get('off_map_frames', 0) for h in holes)} | "
                     f"{sum(h.get('off_map_fixes_beyond_20m', 0) for h in holes)} | "
                     f"{len(recovered)} of {len(slowest)} flights, in at most "
                     f"{max(recovered) if recovered else '-'} |")
        rows.append(line)
    return rows


def haversine(frames: pd.DataFrame, estimate: str) -> np.ndarray:
    from geotiles.geodesy import haversine_m

    return np.asarray(haversine_m(frames[f"{estimate}_lon"], frames[f"{estimate}_lat"],
                                  frames["true_lon"], frames["true_lat"]))


def bench_banepa() -> list[str]:
    from g2cl.search.calibration import read_calibration
    from geotiles.index import read_index

    data, checkpoint = region_model("banepa-xp")
    evaluate_region(data, checkpoint, WORK / "banepa-xp" / "eval-faults")
    calibration = read_calibration(WORK / "banepa-xp" / "eval-faults" / "calibration.json")
    faulty = faulty_dataset(data)
    uav = read_index(faulty).uav()
    flights = sorted(s for s in uav["sequence_id"].unique() if s.startswith(f"lawnmower-s{SEED}:"))
    header = ("| run | estimate | frames registered | median m | < 5 m | < 50 m | share given a "
              "fix | fixes >= 20 m off |")
    lines = ["## banepa-xp: flights whose compass lies", "",
             f"{len(flights)} lawnmower flights over the test split (seed {SEED}; the "
             f"registration candidates of a doubted bearing and the heading carry's rounds and "
             f"ties were settled on seed {DESIGN_SEED}'s), compass offset "
             f"{FAULTS['compass_offset_deg']:g} deg, noise {FAULTS['compass_noise_deg']:g} deg, "
             "reversed on every second leg; errors against the simulator's truth; "
             f"calibration: {calibration.fitted_on}.", "", header, "|" + "---|" * 8]
    doubt = recipe_model("banepa-xp", DOUBT)
    runs = (("retrieval only", checkpoint, calibration, False, False),
            ("--register", checkpoint, calibration, True, False),
            (DOUBT_LABEL, doubt, None, False, True))
    for label, model, fitted, register, unknown in runs:
        with stopwatch() as run:
            frames, metrics = run_track(model, faulty, flights, fitted, register, unknown)
        lines += track_rows(label, frames, metrics["stages"])
        log(f"banepa-xp: {label} in {run.wall_s:.0f} s")
    lines += ["", f"*{DOUBT_LABEL}*: `bench_headings`' heading-doubt model (row 8 with "
              f"{DOUBT}), the compass ignored, each frame embedded at 4 bearings; no calibration "
              "was fitted for it under an unknown heading, so no retrieval is confident and a "
              "fix is the filter's own."]
    holed = [run_track(checkpoint, holed_dataset(faulty, flight), [flight], calibration, True)
             for flight in flights]
    frames = pd.concat([f for f, _ in holed], ignore_index=True)
    stages = {k: v for _, m in holed for k, v in m["stages"].items() if k != "rule"}
    lines += ["", "## banepa-xp: the same flights, each over a map with a hole", "",
              f"For each flight, a map without the satellite tiles of every location within "
              f"{HOLE_RADIUS_M:g} m of its middle frame; its frames farther than one grid spacing "
              "from every remaining location are over the hole. Recovery: the first frame "
              "after a hole within 20 m of the truth, before the next hole.", "",
              header + " frames over a hole | of them fixes >= 20 m off | holes recovered, "
              "in frames |", "|" + "---|" * 11, *track_rows("--register", frames, stages)]
    return lines + [""]


def bench_calibration(names=("banepa-xp", "zanzibar-xp", "naip-xt")) -> list[str]:
    lines = ["## Calibration: fitted on each region's buffer views, tested on its test views", "",
             "| region | fitted views | test views | ECE 5 m | ECE 20 m | confident | confident "
             ">= 20 m off | fitted views' cross-validation: confident, >= 20 m off | the same, "
             "the curve alone |", "|" + "---|" * 9]
    for name in names:
        data, checkpoint = region_model(name)
        block = evaluate_region(data, checkpoint, WORK / name / "eval-faults")["calibration"]
        share = block["confident_beyond_20m_share"]
        folds = block["fitted_cross_validation"]
        lines.append(f"| {name} | {block['fitted_views']} | {block['views']} | "
                     f"{block['within_5m']['ece']:.3f} | {block['within_20m']['ece']:.3f} | "
                     f"{block['confident_share']:.1%} | {block['confident_beyond_20m']} "
                     f"({_share(share)}) | " + " | ".join(
                         f"{_share(folds[k]['confident_share'])}, {_share(folds[k]['confident_beyond_20m_share'])}"
                         for k in ("rule", "curve_alone")) + " |")
    return lines + ["", f"Rule: {block['rule']}. Cross-validation: {folds['repeats']} random "
                    f"{folds['folds']}-fold splits of the fitted views, each fold judged by a "
                    "calibration fitted on the others; the curve alone: without the miss ceiling.",
                    ""]


def _share(value: float | None) -> str:
    return "-" if value is None else f"{value:.1%}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated: {PARTS}")
    args = parser.parse_args(argv)
    parts = [p for p in args.parts.split(",") if p]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown part(s) {', '.join(unknown)}; choose from {', '.join(PARTS)}")
    runs = {"brighton": bench_brighton, "banepa-xp": bench_banepa,
            "calibration": bench_calibration}
    lines = ["# Real-flight faults: a lying compass, map holes, and \"none\" as an answer", "",
             f"Command: `python -m benchmarks.bench_faults --parts {','.join(parts)}`; "
             f"{machine().header()}.", ""]
    for part in parts:
        lines += runs[part]()
    RESULTS.mkdir(exist_ok=True)
    write_text_atomic(RESULTS / "faults.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
