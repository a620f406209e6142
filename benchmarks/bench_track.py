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
- ``speed``: the forward filter on a synthetic 100,000-location grid (20 m spacing, frames 1 s
  apart, 15 m/s), against a dense transition (measured on 5,000 locations and scaled by the
  square of the size, the cost of a dense matrix-vector product).

Every number is retrieval only: registration (another branch) is not available here, so the
"with registration" rows of the issue are pending. Results: ``benchmarks/results/track_*.md``.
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
sys.path.insert(0, str(ROOT / "pipelines"))
sys.path.insert(0, str(HERE))

from regions import REGIONS  # noqa: E402

from g2cl.track import (  # noqa: E402
    ForwardFilter,
    StateGrid,
    TrackConfig,
    retrieval_likelihood,
    track,
)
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

    from g2cl.train import LAST, train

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


def run_tracking(checkpoint: Path, data: Path, sequences_of, config: TrackConfig):
    """(frames table, metrics, seconds of embedding + filtering, filter ms per frame)."""
    import torch

    from g2cl.checkpoint import load_encoder
    from g2cl.track import track_sequences
    from geotiles.index import read_index

    torch.set_num_threads(1)
    encoder, train_config = load_encoder(checkpoint)
    index = read_index(data)
    sequences = sequences_of(index)
    config = dataclasses.replace(config, temperature=train_config.tau)
    started = time.perf_counter()
    frames, metrics = track_sequences(encoder, index, sequences, config,
                                      image_size=train_config.image_size,
                                      north_up=train_config.north_up)
    seconds = time.perf_counter() - started
    return frames, metrics, seconds, config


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
    lines = ["| sequence | estimate | median m | mean m | max m | ≤5 m | ≤10 m | ≤20 m | "
             f"worst after frame {AFTER} m | time to ≤10 m s |", "|" + "---|" * 10]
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
    from geotiles.geodesy import haversine_m

    known = frames.dropna(subset=["true_lon", "true_lat"])
    later = (known["frame"] >= AFTER).to_numpy()
    out = {}
    for name in ("raw", "filtered", "smoothed"):
        errors = haversine_m(known[f"{name}_lon"], known[f"{name}_lat"], known["true_lon"],
                             known["true_lat"])
        out[name] = {"median_m": float(np.median(errors)), "mean_m": float(errors.mean()),
                     "max_m": float(errors.max()),
                     **{f"within_{m}m": float(np.mean(errors <= m)) for m in (5, 10, 20)},
                     f"worst_after_{AFTER}_m": float(errors[later].max()),
                     "frames_beyond_20m_after_5": int((errors[later] > 20).sum())}
    return out


def pooled_rows(summary: dict) -> list[str]:
    lines = ["| estimate | median m | mean m | max m | ≤5 m | ≤10 m | ≤20 m | "
             f"worst after frame {AFTER} m | frames > 20 m after frame {AFTER} |", "|" + "---|" * 9]
    for name, m in summary.items():
        lines.append(f"| {name} | {m['median_m']:.1f} | {m['mean_m']:.1f} | {m['max_m']:.1f} | "
                     f"{100 * m['within_5m']:.1f}% | {100 * m['within_10m']:.1f}% | "
                     f"{100 * m['within_20m']:.1f}% | {m[f'worst_after_{AFTER}_m']:.1f} | "
                     f"{m['frames_beyond_20m_after_5']} |")
    return lines


def write_result(name: str, lines: list[str], frames: pd.DataFrame) -> None:
    RESULTS.mkdir(exist_ok=True)
    target = RESULTS / f"track_{name}.md"
    temporary = target.with_suffix(".md.partial")
    temporary.write_text("\n".join(lines) + "\n")
    os.replace(temporary, target)
    frames.drop(columns=["image"]).to_csv(RESULTS / f"track_{name}.csv", index=False)
    log(f"-> {target}")


def bench_region(name: str) -> None:
    from g2cl.sequences import index_sequences

    data, checkpoint = region_model(name)
    fly_flights(name, data)
    config = TrackConfig(max_speed_m_s=FLIGHTS[name]["max_speed_m_s"])
    frames, metrics, seconds, config = run_tracking(checkpoint, data, index_sequences, config)
    ms = filter_ms_per_frame(frames, data, config)
    summary = pooled(frames)
    from geotiles.geodesy import haversine_m

    raw_error = haversine_m(frames["raw_lon"], frames["raw_lat"], frames["true_lon"],
                            frames["true_lat"])
    rejected = frames["rejected"].to_numpy()
    rejection = (f"Rejection: of {int((raw_error > 50).sum())} raw fixes more than 50 m off, "
                 f"{int((rejected & (raw_error > 50)).sum())} were rejected; of "
                 f"{int((raw_error <= 20).sum())} within 20 m, {int((rejected & (raw_error <= 20)).sum())}.")
    spec = FLIGHTS[name]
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
        "Positions come from retrieval only; **registration is pending** (another branch), so "
        "the issue's with-registration goal (99% of filtered frames within 5 m) is not measured.",
        "", f"{len(frames)} frames in {frames['sequence_id'].nunique()} flights; "
        f"{int(frames['rejected'].sum())} raw fixes rejected. Embedding + filtering + smoothing: "
        f"{1000 * seconds / len(frames):.0f} ms per frame (gallery embedded once, included); the "
        f"filter alone: {ms:.2f} ms per frame on this grid. Measured on 2 CPU cores shared with "
        "other jobs.", rejection, "", "## All frames pooled", "",
        *pooled_rows(summary), "", "## Per flight", "", *metrics_rows(metrics), "",
        f"Per-frame table: `benchmarks/results/track_{name}.csv`.",
    ]
    write_result(name, lines, frames)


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

    from g2cl.checkpoint import load_encoder
    from g2cl.data import embed_images
    from g2cl.evaluate import gallery_tiles
    from g2cl.sequences import index_sequences
    from g2cl.track import frame_likelihoods, location_similarities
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
    encoder, train_config = load_encoder(checkpoint)
    index = read_index(explore / "data")
    gallery = gallery_tiles(index)
    embed = dict(image_size=train_config.image_size)
    gallery_features = embed_images(encoder, [index.image_path(p) for p in gallery["location"]],
                                    **embed)
    # The dataset copy also holds the benchmark's flights: keep only the exploratory ones.
    mine = tuple(f"{spec['pattern']}-s{spec['seed']}:" for spec in EXPLORE_FLIGHTS)
    frames = index.uav()
    ids = sorted(i for i in frames["sequence_id"].unique() if i.startswith(mine))
    flights = []
    for sequence in index_sequences(index, ids):
        features = embed_images(encoder, sequence.images, headings=sequence.heading_deg, **embed)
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
        config = dataclasses.replace(TrackConfig(temperature=train_config.tau), **change)
        cells = []
        for name in ("filtered", "smoothed"):
            errors = []
            for sequence, similarities in flights:
                result = track(grid, frame_likelihoods(grid, similarities, config),
                               sequence.time_s, config, raw=similarities.argmax(axis=1))
                errors.append(haversine_m(*getattr(result, name).T, *sequence.true_lonlat.T))
            later = np.concatenate([e[AFTER:] for e in errors])
            cells += [f"{later.max():.1f}", str(int((later > 20).sum())),
                      f"{np.median(np.concatenate(errors)):.1f}"]
        lines.append(f"| {json.dumps(change) if change else 'defaults'} | " + " | ".join(cells) + " |")
    target = RESULTS / "track_explore_banepa-xp.md"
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
    from g2cl.sequences import photo_sequence
    from geotiles.geodesy import haversine_m
    from geotiles.index import read_index
    from geotiles.photos import nearest_locations

    data, checkpoint = brighton_run()
    config = TrackConfig(max_speed_m_s=FLIGHTS["banepa-xp"]["max_speed_m_s"])
    frames, metrics, seconds, config = run_tracking(
        checkpoint, data, lambda index: [photo_sequence(BRIGHTON)], config)
    index = read_index(data)
    covered = index.locations[index.locations["location_id"].isin(index.satellite()["location_id"])]
    _, off_map = nearest_locations(covered, frames["true_lon"].to_numpy(), frames["true_lat"].to_numpy())
    lines = ["# Tracking the 18 real Brighton photos", "",
             "Model and gallery: the README's Brighton region run (`pipelines/train_region.py`, "
             "`last.pt`), views simulated from the point-cloud orthophoto. The photos are one "
             "sequence in EXIF DateTimeOriginal order (7-9 s apart), turned north-up by their "
             f"gimbal yaw. Filter: {json.dumps(dataclasses.asdict(config))}. Retrieval only "
             "(registration pending). Measured on 2 CPU cores shared with other jobs: "
             f"{1000 * seconds / len(frames):.0f} ms per frame with the gallery's embedding.", "",
             "| photo | time s | nearest gallery location m | raw m | filtered m | smoothed m | "
             "smoothed confidence | rejected |", "|" + "---|" * 8]
    errors = {name: haversine_m(frames[f"{name}_lon"], frames[f"{name}_lat"], frames["true_lon"],
                                frames["true_lat"]) for name in ("raw", "filtered", "smoothed")}
    for k, row in frames.iterrows():
        lines.append(f"| {row['frame_id']} | {row['time_s']:.0f} | {off_map[k]:.1f} | "
                     f"{errors['raw'][k]:.1f} | {errors['filtered'][k]:.1f} | "
                     f"{errors['smoothed'][k]:.1f} | {row['smoothed_confidence']:.2f} | "
                     f"{bool(row['rejected'])} |")
    within = {name: int((e <= 10).sum()) for name, e in errors.items()}
    reachable = int((off_map <= 10).sum())
    lines += ["", f"Within 10 m: raw {within['raw']}/18, filtered {within['filtered']}/18, "
              f"smoothed {within['smoothed']}/18 (goal: 18/18 smoothed). Only {reachable} of the "
              "18 photos lie within 10 m of any gallery location: the filter's states are the "
              "gallery's locations, and the orthophoto (from the photos' point cloud, 60% empty) "
              "has no tile within 10 m of the others, so no estimate on this grid can reach them.",
              "", *metrics_rows(metrics)]
    write_result("brighton", lines, frames)


def bench_speed() -> None:
    side = 317  # 100,489 locations
    spacing = 20.0
    east, north = (a.ravel() for a in np.meshgrid(np.arange(side) * spacing, np.arange(side) * spacing))
    lat = 27.6 + north / 111_195.0
    lon = 85.5 + east / (111_195.0 * np.cos(np.radians(27.6)))
    config = TrackConfig()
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
                        help="comma-separated: banepa-xp, naip-xt, brighton, explore, speed")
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
        else:
            parser.error(f"unknown part {part!r}")
        log(f"{part} done in {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
