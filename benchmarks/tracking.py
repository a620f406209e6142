"""What bench_track's parts share: a region's row-8 model and flights, the tracking runs timed,
the filter's own cost, and the tables of errors and registration."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from g2cl.position.emission import retrieval_likelihood
from g2cl.position.hmm import ForwardFilter, StateGrid
from g2cl.position.settings import TrackConfig
from geotiles.flight import FlightConfig

from .measure import machine, ratio, stopwatch
from .regions import REGIONS

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work" / "track"
RESULTS = HERE / "results"
# The regions with flights: the benchmark's parts of that name.
FLIGHTS = {name: region.flights for name, region in REGIONS.items() if region.flights}
AFTER = 5  # "no frame beyond 20 m after the 5th"


def log(message: str) -> None:
    print(f"[bench_track] {message}", flush=True)


def region_model(name: str) -> tuple[Path, Path]:
    """(dataset, checkpoint) of a region: the ablation's data and a row-8 model, cached."""
    from g2cl.train.state import LAST
    from g2cl.train.trainer import train

    from .ablation import ABLATION_BUDGET, ROW_BY_NAME, prepare_region, run_config

    region = REGIONS[name]
    data = prepare_region(region, WORK, progress=False)
    model = WORK / name / "model"
    if not (model / LAST).is_file():
        config = run_config(data, ROW_BY_NAME["8"], 0, {**ABLATION_BUDGET, **region.budget},
                            WORK / name / "cache", "cpu")
        with stopwatch() as training:
            train(config, model, overwrite=True, progress=False)
        log(f"{name}: trained row 8 in {training.wall_s:.0f} s")
    return data, model / LAST


def fly_flights(name: str, data: Path) -> None:
    from geotiles.flight import fly

    region, spec = REGIONS[name], FLIGHTS[name]
    _, ortho = region.inputs(WORK / name / "inputs")
    for pattern in ("lawnmower", "random"):
        config = FlightConfig(pattern=pattern, **spec["common"], **spec[pattern])
        with stopwatch() as flying:
            report = fly(ortho, data, config, nodata=region.nodata, overwrite=True)
        log(f"{name}: {report.flights} {pattern} flights, {report.frames} frames in "
            f"{flying.wall_s:.0f} s")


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
    with stopwatch() as tracking:
        frames, metrics = track_sequences(engine, SearchMap.from_index(engine, index), sequences,
                                          config, register=register)
    return frames, metrics["sequences"], tracking.wall_s, config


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
    with stopwatch() as filtering:
        for likelihood, moment in zip(likelihoods[1:], times[1:]):
            online.update(likelihood, moment, int(np.argmax(likelihood)))
    return 1000 * filtering.wall_s / max(len(times) - 1, 1)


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


def within_50m(frames: pd.DataFrame) -> dict[str, float]:
    """The share of frames whose filtered and smoothed estimates lie within 50 m of the truth."""
    from geotiles.geodesy import haversine_m

    return {estimate: float((haversine_m(frames[f"{estimate}_lon"], frames[f"{estimate}_lat"],
                                         frames["true_lon"], frames["true_lat"]) < 50).mean())
            for estimate in ("filtered", "smoothed")}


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
        f"{ratio(seconds, plain_seconds):.2f}; gallery embedding included in both). Measured on "
        f"{machine().header()}.",
    ]
