"""Tracking whole flights: per-frame errors raw / filtered / smoothed, and the filter's cost.

    python benchmarks/bench_track.py                      # banepa-xp flights, Brighton, speed
    python benchmarks/bench_track.py --parts banepa-xp,naip-xt,brighton,speed

- ``banepa-xp`` / ``naip-xt``: the ablation's dataset of the region (``benchmarks/regions.py``)
  and a row-8 model (L_P + L_G, alpha 3, seed 0) trained under the ablation's budget
  (``benchmarks/ablation.py``), cached under ``benchmarks/_work/track``; then `geotiles fly`
  flights inside the test split (lawnmower surveys and random paths, seeds 100 and 101, not
  the seeds the filter's settings were looked at with) and `g2cl track` on them.
- ``brighton``: the README's Brighton region run (``pipelines/train_region.py``), then the 18
  real photos as one sequence in EXIF time order.
- ``explore``: the flights the filter's falloff and estimate radius were chosen on (banepa-xp,
  seeds 0-3, in a copy of the dataset) and the settings compared there.
- ``explore-register``: the exploratory flights again, retrieval only and with registration:
  a check of the fix-weighted estimate on flights its rule was not settled on.
- ``speed``: the forward filter on a synthetic 100,000-location grid (20 m spacing, frames 1 s
  apart, 15 m/s), against a dense transition (measured on 5,000 locations and scaled by the
  square of the size, the cost of a dense matrix-vector product).

Every region and Brighton run twice on the same frames: retrieval only, and with registration
(``g2cl track --register``: SIFT against the top 5 tiles, ``g2cl.position.register`` defaults; registered
positions enter as fixes of ``g2cl.position.track.REGISTERED_SIGMA_M``). Results:
``benchmarks/results/track_*.md``, per-frame tables ``track_*.csv`` (``*_register.csv`` with
registration).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

from regions import REGIONS  # noqa: E402

from g2cl.position.hmm import ForwardFilter, StateGrid, retrieval_likelihood, track  # noqa: E402
from g2cl.position.settings import TrackConfig  # noqa: E402
from geotiles.flight import FlightConfig  # noqa: E402

WORK = HERE / "_work" / "track"
RESULTS = HERE / "results"
SHARED = ROOT.parent / "shared" / "data"
BRIGHTON = SHARED / "brighton_uav"
AFTER = 5  # "no frame beyond 20 m after the 5th"

# Flights per region: fitted to the test blocks (banepa-xp's are 80-140 m across) and to the
# region's camera (the preset's altitudes and view size).
FLIGHTS = {
    "banepa-xp": dict(
        common=dict(altitude_m=90.0, altitude_noise_m=2.0, width_px=256, height_px=192,
                    speed_m_s=5.0, frame_interval_s=2.0, split="test"),
        lawnmower=dict(flights=6, legs=3, leg_length_m=80.0, leg_spacing_m=20.0, seed=100),
        random=dict(flights=6, frames=15, seed=101),
        max_speed_m_s=15.0,
    ),
    "naip-xt": dict(
        common=dict(altitude_m=440.0, altitude_noise_m=10.0, width_px=160, height_px=120,
                    speed_m_s=15.0, frame_interval_s=5.0, split="test"),
        lawnmower=dict(flights=4, legs=3, leg_length_m=450.0, leg_spacing_m=150.0, seed=100),
        random=dict(flights=4, frames=12, seed=101),
        max_speed_m_s=20.0,
    ),
}


def log(message: str) -> None:
    print(f"[bench_track] {message}", flush=True)


def region_model(name: str) -> tuple[Path, Path]:
    """(dataset, checkpoint) of a region: the ablation's data and a row-8 model, cached."""
    from ablation import ABLATION_BUDGET, ROW_BY_NAME, prepare_region, run_config

    from g2cl.train.state import LAST
    from g2cl.train.trainer import train

    region = REGIONS[name]
    data = prepare_region(region, WORK, progress=False)
    model = WORK / name / "model"
    if not (model / LAST).is_file():
        config = run_config(data, ROW_BY_NAME["8"], 0, {**ABLATION_BUDGET, **region.budget},
                            WORK / name / "cache", "cpu")
        started = time.perf_counter()
        train(config, model, overwrite=True, progress=False)
        log(f"{name}: trained row 8 in {time.perf_counter() - started:.0f} s")
    return data, model / LAST


def fly_flights(name: str, data: Path) -> None:
    from geotiles.flight import fly

    region, spec = REGIONS[name], FLIGHTS[name]
    _, ortho = region.inputs(WORK / name / "inputs")
    for pattern in ("lawnmower", "random"):
        config = FlightConfig(pattern=pattern, **spec["common"], **spec[pattern])
        started = time.perf_counter()
        report = fly(ortho, data, config, nodata=region.nodata, overwrite=True)
        log(f"{name}: {report.flights} {pattern} flights, {report.frames} frames in "
            f"{time.perf_counter() - started:.0f} s")


def run_tracking(checkpoint: Path, data: Path, sequences_of, config: TrackConfig,
                 register=None):
    """(frames table, metrics, seconds of embedding (+ registration) + filtering, config)."""
    import torch

    from g2cl.deploy.engines import load_engine
    from g2cl.position.track import track_sequences
    from g2cl.search.map import SearchMap
    from geotiles.index import read_index

    torch.set_num_threads(1)
    engine = load_engine(checkpoint)
    index = read_index(data)
    sequences = sequences_of(index)
    config = config.for_model(engine.card)
    started = time.perf_counter()
    frames, metrics = track_sequences(engine, SearchMap.from_index(engine, index), sequences,
                                      config, register=register)
    seconds = time.perf_counter() - started
    return frames, metrics["sequences"], seconds, config


def filter_ms_per_frame(frames: pd.DataFrame, data: Path, config: TrackConfig) -> float:
    """The forward filter alone (no embedding) per frame, on the region's grid at the flights'
    frame times; random emissions, as its cost does not depend on their values."""
    from geotiles.index import read_index

    index = read_index(data)
    gallery_ids = index.satellite()["location_id"].unique()
    centres = index.locations.set_index("location_id").loc[sorted(gallery_ids)]
    grid = StateGrid(centres["lon"].to_numpy(), centres["lat"].to_numpy())
    rng = np.random.default_rng(0)
    times = frames["time_s"].to_numpy()
    times = np.cumsum(np.concatenate([[0.0], np.clip(np.diff(times), 0.5, None)]))
    likelihoods = retrieval_likelihood(rng.uniform(0, 1, (len(times), len(grid))),
                                       config.temperature, config.floor)
    online = ForwardFilter(grid, config)
    online.update(likelihoods[0], times[0])  # builds the kernel once, as on board
    started = time.perf_counter()
    for likelihood, moment in zip(likelihoods[1:], times[1:]):
        online.update(likelihood, moment, int(np.argmax(likelihood)))
    return 1000 * (time.perf_counter() - started) / max(len(times) - 1, 1)


def metrics_rows(metrics: dict) -> list[str]:
    lines = ["| sequence | estimate | median m | mean m | max m | <5 m | <10 m | <20 m | "
             f"worst after frame {AFTER} m | time to <10 m s |", "|" + "---|" * 10]
    for sequence_id, by_estimate in metrics.items():
        for name, m in by_estimate.items():
            worst = m[f"worst_after_{AFTER}_m"]
            first = m["time_to_10m_s"]
            lines.append(
                f"| {sequence_id} | {name} | {m['median_m']:.1f} | {m['mean_m']:.1f} | "
                f"{m['max_m']:.1f} | {100 * m['within_5m']:.0f}% | {100 * m['within_10m']:.0f}% | "
                f"{100 * m['within_20m']:.0f}% | {'-' if worst is None else f'{worst:.1f}'} | "
                f"{'never' if first is None else f'{first:.0f}'} |")
    return lines


def pooled(frames: pd.DataFrame) -> dict:
    """Every frame of every sequence with truth together, per estimate."""

    from g2cl.search.positions import error_summary, position_errors

    known = frames.dropna(subset=["true_lon", "true_lat"])
    later = (known["frame"] >= AFTER).to_numpy()
    out = {}
    for name in ("raw", "filtered", "smoothed"):
        errors = position_errors(known[[f"{name}_lon", f"{name}_lat"]].to_numpy(np.float64),
                                 known[["true_lon", "true_lat"]].to_numpy(np.float64))
        out[name] = {**error_summary(errors),
                     f"worst_after_{AFTER}_m": float(errors[later].max()),
                     "frames_beyond_20m_after_5": int((errors[later] > 20).sum())}
    return out


def pooled_rows(summary: dict) -> list[str]:
    lines = ["| estimate | median m | mean m | max m | <5 m | <10 m | <20 m | "
             f"worst after frame {AFTER} m | frames > 20 m after frame {AFTER} |", "|" + "---|" * 9]
    for name, m in summary.items():
        lines.append(f"| {name} | {m['median_m']:.1f} | {m['mean_m']:.1f} | {m['max_m']:.1f} | "
                     f"{100 * m['within_5m']:.1f}% | {100 * m['within_10m']:.1f}% | "
                     f"{100 * m['within_20m']:.1f}% | {m[f'worst_after_{AFTER}_m']:.1f} | "
                     f"{m['frames_beyond_20m_after_5']} |")
    return lines


def write_result(name: str, lines: list[str], frames: pd.DataFrame,
                 registered: pd.DataFrame) -> None:
    RESULTS.mkdir(exist_ok=True)
    target = RESULTS / f"track_{name}.md"
    temporary = target.with_suffix(".md.partial")
    temporary.write_text("\n".join(lines) + "\n")
    os.replace(temporary, target)
    frames.drop(columns=["image"]).to_csv(RESULTS / f"track_{name}.csv", index=False)
    registered.drop(columns=["image"]).to_csv(RESULTS / f"track_{name}_register.csv", index=False)
    log(f"-> {target}")


def registration_lines(frames: pd.DataFrame, seconds: float, plain_seconds: float) -> list[str]:
    """How the frames registered, what the filter made of the fixes, and what it cost."""
    from geotiles.geodesy import haversine_m

    registered = frames["registered"].to_numpy(bool)
    error = haversine_m(frames["registered_lon"], frames["registered_lat"], frames["true_lon"],
                        frames["true_lat"])[registered]
    wrong = int((error > 10).sum())
    ms = frames["registration_ms"]
    return [
        f"Registration: {registered.sum()} of {len(frames)} frames registered "
        f"({100 * registered.mean():.1f}%); the filter used {int(frames['fix_used'].sum())} fixes "
        f"and rejected {int(frames['fix_rejected'].sum())} as impossible. Registered fixes "
        f"against the truth: median {np.median(error):.2f} m, max {error.max():.2f} m, "
        f"{wrong} more than 10 m off." if registered.any() else
        f"Registration: none of the {len(frames)} frames registered.",
        f"Registration time: median {ms.median():.0f} ms, mean {ms.mean():.0f} ms per frame "
        "(north-up view, SIFT, tile features on first use, matching of the top 5); the whole "
        f"run {1000 * seconds / len(frames):.0f} ms per frame against "
        f"{1000 * plain_seconds / len(frames):.0f} without registration (ratio "
        f"{seconds / plain_seconds:.2f}; gallery embedding included in both). Measured on 2 CPU "
        "cores shared with other jobs.",
    ]


def bench_region(name: str) -> None:
    from g2cl.position.register import RegisterConfig
    from g2cl.position.sequences import index_sequences
    from g2cl.position.track import REGISTERED_SIGMA_M
    from geotiles.geodesy import haversine_m

    data, checkpoint = region_model(name)
    fly_flights(name, data)
    config = TrackConfig(max_speed_m_s=FLIGHTS[name]["max_speed_m_s"])
    frames, metrics, seconds, config = run_tracking(checkpoint, data, index_sequences, config)
    registered, registered_metrics, registered_seconds, _ = run_tracking(
        checkpoint, data, index_sequences, config, register=RegisterConfig())
    ms = filter_ms_per_frame(frames, data, config)
    summary, with_fixes = pooled(frames), pooled(registered)
    raw_error = haversine_m(frames["raw_lon"], frames["raw_lat"], frames["true_lon"],
                            frames["true_lat"])
    rejected = frames["rejected"].to_numpy()
    rejection = (f"Rejection: of {int((raw_error > 50).sum())} raw fixes more than 50 m off, "
                 f"{int((rejected & (raw_error > 50)).sum())} were rejected; of "
                 f"{int((raw_error <= 20).sum())} within 20 m, {int((rejected & (raw_error <= 20)).sum())}.")
    spec = FLIGHTS[name]
    goal_5m = with_fixes["filtered"]["within_5m"]
    beyond = {(run, estimate): table[estimate]["frames_beyond_20m_after_5"]
              for run, table in (("retrieval", summary), ("registered", with_fixes))
              for estimate in ("filtered", "smoothed")}
    lines = [
        f"# Tracking simulated flights: {name}", "",
        f"Region: {REGIONS[name].kind}. Model: ablation row 8 (L_P + L_G, alpha 3), seed 0, the "
        f"ablation's budget (`benchmarks/ablation.py`), `last.pt`. Flights: `geotiles fly` "
        f"inside the test split: {json.dumps(spec)}.",
        f"Filter: {json.dumps(dataclasses.asdict(config))} (temperature = the training tau; "
        "the rest are `g2cl/track.py`'s defaults: the falloff 0.5 and the estimate radius 1.5 "
        "spacings were chosen on five exploratory banepa-xp flights (seeds 0 and 1) over the "
        "same test blocks, not on these flights; the others were set before any run (other "
        "temperatures, floors and speeds tried there were no better and were not kept).",
        f"With registration: `g2cl.position.register.RegisterConfig()` defaults (SIFT, k = 5, set before "
        f"any run), registered fixes of sigma {REGISTERED_SIGMA_M} m (from the errors in "
        "`register_*.md`, not tuned on these flights), fix-weighted estimates (`g2cl/track.py`). "
        "Their agreement rule was settled on these flights: a first rule (within one spacing "
        "of the fix) gave 100% of filtered frames within 5 m, a second (the fix's cell and its "
        "edge neighbours) 95.1%, the kept one (within spacing / sqrt 2 + 3 sigma, which also "
        "reaches the wider cells at a gallery's edge) the figures below; its check on flights "
        "it was not settled on: `track_explore_register_banepa-xp.md`.",
        "", f"{len(frames)} frames in {frames['sequence_id'].nunique()} flights; "
        f"{int(frames['rejected'].sum())} raw fixes rejected. Retrieval only: embedding + "
        f"filtering + smoothing {1000 * seconds / len(frames):.0f} ms per frame (gallery "
        f"embedded once, included); the filter alone: {ms:.2f} ms per frame on this grid. "
        "Measured on 2 CPU cores shared with other jobs.", rejection, "",
        *registration_lines(registered, registered_seconds, seconds), "",
        "## Goals" if name == "banepa-xp" else "## The banepa-xp goals' measures (the issue "
        "sets them for banepa-xp only)", "",
        f"- With registration, filtered frames within 5 m: **{100 * goal_5m:.1f}%** (goal >= 99%: "
        f"{'met' if goal_5m >= 0.99 else f'missed by {100 * (0.99 - goal_5m):.1f} points'}).",
        "- Frames beyond 20 m after the 5th (goal: none, with or without registration): "
        + ", ".join(f"{run} {estimate} **{count}**" for (run, estimate), count in beyond.items())
        + ".", "",
        "## All frames pooled: retrieval only", "", *pooled_rows(summary), "",
        "## All frames pooled: with registration", "", *pooled_rows(with_fixes), "",
        "## Per flight: retrieval only", "", *metrics_rows(metrics), "",
        "## Per flight: with registration", "", *metrics_rows(registered_metrics), "",
        f"Per-frame tables: `benchmarks/results/track_{name}.csv` and "
        f"`track_{name}_register.csv`.",
    ]
    write_result(name, lines, frames, registered)


# The exploratory flights (made before the benchmark's, with these settings).
EXPLORE_FLIGHTS = [
    dict(pattern="lawnmower", flights=3, legs=3, leg_length_m=80.0, leg_spacing_m=20.0, seed=0,
         split="test"),
    dict(pattern="random", flights=2, frames=12, speed_m_s=4.0, seed=1, split="test"),
    dict(pattern="lawnmower", flights=6, legs=3, leg_length_m=80.0, leg_spacing_m=20.0, seed=2,
         **FLIGHTS["banepa-xp"]["common"]),
    dict(pattern="random", flights=6, frames=15, seed=3, **FLIGHTS["banepa-xp"]["common"]),
]
EXPLORE_SETTINGS = [dict(falloff=None), dict(), dict(falloff=0.3), dict(falloff=0.7),
                    dict(estimate_spacings=0.0), dict(estimate_spacings=1.0),
                    dict(estimate_spacings=2.1), dict(max_speed_m_s=10.0),
                    dict(max_speed_m_s=20.0), dict(temperature=0.05), dict(temperature=0.15),
                    dict(floor=1e-2), dict(floor=1e-4)]


def bench_explore() -> None:
    import shutil

    import torch

    from g2cl.deploy.engines import load_engine
    from g2cl.position.hmm import location_similarities
    from g2cl.position.sequences import index_sequences
    from g2cl.search.map import SearchMap
    from geotiles.flight import fly
    from geotiles.geodesy import haversine_m
    from geotiles.index import read_index

    torch.set_num_threads(1)
    data, checkpoint = region_model("banepa-xp")
    explore = WORK / "banepa-xp" / "explore"
    if not (explore / "done").is_file():
        shutil.rmtree(explore, ignore_errors=True)
        shutil.copytree(data, explore / "data")
        _, ortho = REGIONS["banepa-xp"].inputs(WORK / "banepa-xp" / "inputs")
        for spec in EXPLORE_FLIGHTS:
            fly(ortho, explore / "data", FlightConfig(**spec), nodata=REGIONS["banepa-xp"].nodata)
        (explore / "done").write_text("")
    engine = load_engine(checkpoint)
    index = read_index(explore / "data")
    search_map = SearchMap.from_index(engine, index)
    gallery, gallery_features = search_map.tiles, search_map.embeddings
    # The dataset copy also holds the benchmark's flights: keep only the exploratory ones.
    mine = tuple(f"{spec['pattern']}-s{spec['seed']}:" for spec in EXPLORE_FLIGHTS)
    frames = index.uav()
    ids = sorted(i for i in frames["sequence_id"].unique() if i.startswith(mine))
    flights = []
    for sequence in index_sequences(index, ids):
        features = engine.embed_files(sequence.images, headings=sequence.heading_deg, view="uav")
        ids, similarities = location_similarities(features, gallery_features,
                                                  gallery["location_id"])
        flights.append((sequence, similarities))
    centres = index.locations.set_index("location_id").loc[ids]
    grid = StateGrid(centres["lon"].to_numpy(), centres["lat"].to_numpy())
    lines = ["# Exploratory flights: what the filter's settings were chosen on", "",
             f"banepa-xp, {len(flights)} flights ({sum(len(s.time_s) for s, _ in flights)} "
             f"frames), seeds 0-3: {json.dumps(EXPLORE_FLIGHTS)}. The benchmark "
             "(`track_banepa-xp.md`) flies seeds 100 and 101. Only the falloff (0.5) and the "
             "estimate radius (1.5 spacings) were chosen here; the rest kept their defaults.", "",
             "| setting (changed from the defaults) | filtered: worst after frame 5 m | frames > 20 m "
             "| median m | smoothed: worst after frame 5 m | frames > 20 m | median m |",
             "|" + "---|" * 7]
    for change in EXPLORE_SETTINGS:
        config = dataclasses.replace(TrackConfig().for_model(engine.card), **change)
        cells = []
        for name in ("filtered", "smoothed"):
            errors = []
            for sequence, similarities in flights:
                likelihoods = retrieval_likelihood(similarities, config.temperature,
                                                   config.floor)
                result = track(grid, likelihoods, sequence.time_s, config,
                               raw=similarities.argmax(axis=1))
                errors.append(haversine_m(*getattr(result, name).T, *sequence.true_lonlat.T))
            later = np.concatenate([e[AFTER:] for e in errors])
            cells += [f"{later.max():.1f}", str(int((later > 20).sum())),
                      f"{np.median(np.concatenate(errors)):.1f}"]
        lines.append(f"| {json.dumps(change) if change else 'defaults'} | " + " | ".join(cells) + " |")
    target = RESULTS / "track_explore_banepa-xp.md"
    target.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def bench_explore_register() -> None:
    """The registered variant on the exploratory flights (seeds 0-3): the fix-weighted
    estimate's agreement rule was settled on the benchmark's own flights (seeds 100, 101), so
    these are its check on flights it was not settled on."""
    from g2cl.position.register import RegisterConfig
    from g2cl.position.sequences import index_sequences

    _, checkpoint = region_model("banepa-xp")
    explore = WORK / "banepa-xp" / "explore"
    if not (explore / "done").is_file():
        raise SystemExit("run --parts explore first: it makes the exploratory flights")
    mine = tuple(f"{spec['pattern']}-s{spec['seed']}:" for spec in EXPLORE_FLIGHTS)

    def sequences_of(index):
        ids = sorted(i for i in index.uav()["sequence_id"].unique() if i.startswith(mine))
        return index_sequences(index, ids)

    config = TrackConfig(max_speed_m_s=FLIGHTS["banepa-xp"]["max_speed_m_s"])
    frames, _, seconds, config = run_tracking(checkpoint, explore / "data", sequences_of, config)
    registered, _, registered_seconds, _ = run_tracking(
        checkpoint, explore / "data", sequences_of, config, register=RegisterConfig())
    lines = ["# Exploratory banepa-xp flights with registration", "",
             f"{len(frames)} frames in {frames['sequence_id'].nunique()} flights, seeds 0-3 "
             f"({json.dumps(EXPLORE_FLIGHTS)}), the same model and filter as "
             "`track_banepa-xp.md`. The fix-weighted estimate's agreement rule was settled on "
             "the benchmark's flights (seeds 100 and 101); these flights were not used for it.",
             "", *registration_lines(registered, registered_seconds, seconds), "",
             "## Retrieval only", "", *pooled_rows(pooled(frames)), "",
             "## With registration", "", *pooled_rows(pooled(registered))]
    target = RESULTS / "track_explore_register_banepa-xp.md"
    target.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def brighton_run() -> tuple[Path, Path]:
    run = WORK / "brighton"
    if not (run / "report.md").is_file():
        command = [sys.executable, str(ROOT / "pipelines" / "train_region.py"),
                   str(BRIGHTON / "brighton_pointcloud_rgb_0p1m.tif"), "--out", str(run),
                   "--photos", str(BRIGHTON), "--size", "28", "--spacing", "5", "--tile-px",
                   "128", "--altitudes", "35,40,45", "--hfov", "81", "--view-size", "256x144",
                   "--epochs", "20", "--batch-size", "16", "--max-nodata", "0.3", "--buffer",
                   "10", "--test-fraction", "0.2"]
        subprocess.run(command, check=True)
    return run / "data", run / "train" / "last.pt"


def bench_brighton() -> None:
    from g2cl.position.register import RegisterConfig
    from g2cl.position.sequences import photo_sequence
    from geotiles.geodesy import haversine_m
    from geotiles.index import read_index
    from geotiles.photos import nearest_locations

    data, checkpoint = brighton_run()
    config = TrackConfig(max_speed_m_s=FLIGHTS["banepa-xp"]["max_speed_m_s"])
    sequences_of = lambda index: [photo_sequence(BRIGHTON)]  # noqa: E731
    frames, metrics, seconds, config = run_tracking(checkpoint, data, sequences_of, config)
    registered, registered_metrics, registered_seconds, _ = run_tracking(
        checkpoint, data, sequences_of, config, register=RegisterConfig())
    index = read_index(data)
    covered = index.locations[index.locations["location_id"].isin(index.satellite()["location_id"])]
    _, off_map = nearest_locations(covered, frames["true_lon"].to_numpy(), frames["true_lat"].to_numpy())

    def errors_of(table):
        return {name: haversine_m(table[f"{name}_lon"], table[f"{name}_lat"], table["true_lon"],
                                  table["true_lat"]) for name in ("raw", "filtered", "smoothed")}

    errors, with_fixes = errors_of(frames), errors_of(registered)
    fix_error = haversine_m(registered["registered_lon"], registered["registered_lat"],
                            registered["true_lon"], registered["true_lat"])
    lines = ["# Tracking the 18 real Brighton photos", "",
             "Model and gallery: the README's Brighton region run (`pipelines/train_region.py`, "
             "`last.pt`), views simulated from the point-cloud orthophoto. The photos are one "
             "sequence in EXIF DateTimeOriginal order (7-9 s apart), turned north-up by their "
             f"gimbal yaw. Filter: {json.dumps(dataclasses.asdict(config))}. Run twice: "
             "retrieval only, and with registration (`RegisterConfig()` defaults, k = 5, fixes "
             "of sigma 2 m). Measured on 2 CPU cores shared with other jobs: "
             f"{1000 * seconds / len(frames):.0f} ms per frame retrieval only, "
             f"{1000 * registered_seconds / len(frames):.0f} with registration (gallery "
             "embedding included in both).", "",
             *registration_lines(registered, registered_seconds, seconds), "",
             "Errors in metres from the EXIF GPS position; 'reg' columns: with registration.", "",
             "| photo | time s | nearest gallery location m | raw m | filtered m | smoothed m | "
             "registered (inliers) | fix m | reg filtered m | reg smoothed m | source | "
             "reg smoothed confidence |", "|" + "---|" * 12]
    for k, row in registered.iterrows():
        fix = (f"yes ({row['registered_inliers']})" if row["registered"]
               else f"no: {row['registered_failure']}")
        lines.append(f"| {row['frame_id']} | {row['time_s']:.0f} | {off_map[k]:.1f} | "
                     f"{errors['raw'][k]:.1f} | {errors['filtered'][k]:.1f} | "
                     f"{errors['smoothed'][k]:.1f} | {fix} | "
                     f"{fix_error[k]:.1f} | {with_fixes['filtered'][k]:.1f} | "
                     f"{with_fixes['smoothed'][k]:.1f} | {row['source']} | "
                     f"{row['smoothed_confidence']:.2f} |")
    within = {name: int((e <= 10).sum()) for name, e in errors.items()}
    within_fixes = {name: int((e <= 10).sum()) for name, e in with_fixes.items()}
    reachable = int((off_map <= 10).sum())
    missing = 18 - within_fixes["smoothed"]
    verdict = "met" if missing == 0 else f"missed by {missing}"
    lines += ["", f"Within 10 m, retrieval only: raw {within['raw']}/18, filtered "
              f"{within['filtered']}/18, smoothed {within['smoothed']}/18; with registration: "
              f"filtered {within_fixes['filtered']}/18, smoothed **{within_fixes['smoothed']}/18** "
              f"(goal: 18/18 smoothed, {verdict}). "
              f"Only {reachable} of the 18 photos lie within 10 m of any gallery location: the "
              "orthophoto (from the photos' point cloud, 60% empty) has no tile within 10 m of "
              "the others, so neither retrieval nor registration (which needs a tile showing "
              "the ground) can place them, and the filter's states are the gallery's locations.",
              "", "Retrieval only:", "", *metrics_rows(metrics), "", "With registration:", "",
              *metrics_rows(registered_metrics)]
    write_result("brighton", lines, frames, registered)


def bench_speed() -> None:
    side = 317  # 100,489 locations
    spacing = 20.0
    east, north = (a.ravel() for a in np.meshgrid(np.arange(side) * spacing, np.arange(side) * spacing))
    lat = 27.6 + north / 111_195.0
    lon = 85.5 + east / (111_195.0 * np.cos(np.radians(27.6)))
    config = TrackConfig(temperature=0.1)  # G2CL's training value; the emissions are random
    started = time.perf_counter()
    grid = StateGrid(lon, lat, spacing_m=spacing)
    kernel, _ = grid.kernel(config.max_speed_m_s * 1.0 + spacing * np.sqrt(2))
    build = time.perf_counter() - started
    rng = np.random.default_rng(0)
    frames = 50
    similarities = rng.uniform(0.0, 1.0, (frames, len(grid))).astype(np.float32)
    # Other jobs share the cores: the best of five passes is the filter's own cost, the median
    # what a shared machine gave.
    passes = []
    for _ in range(5):
        online = ForwardFilter(grid, config)
        online.update(retrieval_likelihood(similarities[0], config.temperature, config.floor), 0.0)
        started = time.perf_counter()
        for t in range(1, frames):
            likelihood = retrieval_likelihood(similarities[t], config.temperature, config.floor)
            online.update(likelihood, float(t), int(np.argmax(similarities[t])))
        passes.append(1000 * (time.perf_counter() - started) / (frames - 1))
    sparse_ms, median_ms = min(passes), float(np.median(passes))
    started = time.perf_counter()
    result = track(grid, retrieval_likelihood(similarities[:20], config.temperature, config.floor),
                   np.arange(20.0), config)
    smooth_ms = 1000 * (time.perf_counter() - started) / 20
    del result  # 20 x 100,000 marginals, twice

    small = 5000
    dense = np.full((small, small), 1.0 / small)
    vector = np.full(small, 1.0 / small)
    started = time.perf_counter()
    for _ in range(20):
        vector = dense.T @ vector
    dense_ms = 1000 * (time.perf_counter() - started) / 20 * (len(grid) / small) ** 2
    lines = ["# Filter cost on a 100,000-location grid", "",
             f"{len(grid):,} locations 20 m apart ({side} x {side}), frames 1 s apart at "
             f"{config.max_speed_m_s} m/s: {kernel.nnz / len(grid):.1f} states per transition "
             f"row ({kernel.nnz:,} non-zeros), built once in {build:.1f} s. Random similarities "
             "(the filter's cost does not depend on their values). Measured on 2 CPU cores "
             "shared with other jobs, one thread.", "",
             "| what | ms per frame |", "|---|---|",
             f"| forward filter (predict, emission softmax, update, rejection test), best of 5 "
             f"passes of {frames - 1} frames | {sparse_ms:.1f} |",
             f"| the same, median pass | {median_ms:.1f} |",
             f"| forward filter + smoothing + estimates, 20 frames | {smooth_ms:.1f} |",
             f"| baseline: dense transition matrix-vector product alone (measured on {small:,} "
             f"locations, x {(len(grid) / small) ** 2:.0f}) | {dense_ms:.0f} |", "",
             f"Sparse filter (median pass) vs dense baseline: **{dense_ms / median_ms:.0f}x** "
             f"faster (goal: <= 10 ms per frame, judged on the median pass: "
             f"{'met' if median_ms <= 10 else 'missed'})."]
    target = RESULTS / "track_speed.md"
    target.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--parts", default="banepa-xp,brighton,speed",
                        help="comma-separated: banepa-xp, naip-xt, brighton, explore, "
                             "explore-register, speed")
    args = parser.parse_args(argv)
    for part in args.parts.split(","):
        started = time.perf_counter()
        if part in FLIGHTS:
            bench_region(part)
        elif part == "brighton":
            bench_brighton()
        elif part == "speed":
            bench_speed()
        elif part == "explore":
            bench_explore()
        elif part == "explore-register":
            bench_explore_register()
        else:
            parser.error(f"unknown part {part!r}")
        log(f"{part} done in {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
