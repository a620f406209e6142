"""The whole chain for one region: cut, simulate UAV views, neighbours, split, train, evaluate.

    python pipelines/train_region.py RASTER [RASTER ...] --out RUN [--ortho ORTHO] [--quick]
        [--register] [--photos DIR] [--flights N]

RASTER(s) are the satellite epochs of the region; UAV views are rendered from ORTHO (default:
the first RASTER), so a finer or differently processed orthophoto gives a real cross-platform
gap. Results: RUN/data (tiles, views, index.gpkg), RUN/train (checkpoints, metrics.csv),
RUN/eval (metrics.json, rankings.csv, results.gpkg, plots) and RUN/report.md.

Optional, additive steps after training (each leaves RUN/eval as it is): --register (test views
registered against their tiles, RUN/eval-registered), --photos (real photos localised,
RUN/photos.csv) and --flights N (N lawnmower surveys flown over the test split into RUN/data
after training, tracked by g2cl.track into RUN/eval-flights: flights.csv and the `flights`
block of its metrics.json; see :func:`flight_config` for the survey).

Each step records its completion in RUN/pipeline.json with the settings it ran with. A rerun
with the same settings skips the finished steps and picks up where an interrupted run stopped
(training resumes from its last checkpoint); other settings are refused without --overwrite,
so old and new outputs never mix.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import pandas as pd

from g2cl.config import TrainConfig
from geotiles.cut import CutOptions, cut
from geotiles.errors import InputError
from geotiles.flight import FlightConfig, fly
from geotiles.index import read_index
from geotiles.neighbours import compute_neighbours
from geotiles.outputs import atomic_file, write_text_atomic
from geotiles.simulate import SimulateConfig, simulate
from geotiles.split import split_dataset
import runs
from runs import OneLineParser, finite_float, Run, device_name, evaluate_step, exit_cleanly, log, train_step, write_report


@dataclass(frozen=True)
class Preset:
    """Everything the chain needs besides the inputs; `--quick` and the default are two of them.

    Geometry: a nadir view from altitude A with a 72 deg horizontal field of view on a 4:3 frame
    is 1.45 A x 1.09 A on the ground; turned north-up it keeps the central square of side
    1.09 A / sqrt 2 = 0.77 A (62 m at 80 m, 77 m at 100 m), which the 62 m and 74 m satellite
    scales match.
    """

    size_m: float = 62.0
    spacing_m: float = 20.0
    scales: int = 2
    tile_px: int = 160
    altitudes_m: tuple[float, ...] = (80.0, 90.0, 100.0)
    views_per_altitude: int = 1
    view_size: tuple[int, int] = (256, 192)
    hfov_deg: float = 72.0
    # A UAV is never exactly above a grid point: views are taken up to 5 m off it, so the error
    # in metres measures the position, not the distance between grid points.
    jitter_m: float = 5.0
    # Largest invalid share of a kept tile or view (point-cloud orthophotos have holes).
    max_nodata: float = 0.01
    neighbours_k: int = 8
    test_fraction: float = 0.3
    buffer_m: float = 40.0
    epochs: int = 12
    batch_size: int = 64
    image_size: int = 128
    lr: float = 3e-4
    seed: int = 0


PRESETS = {
    # Banepa 13 cm (~540 locations) on 2 CPU cores in about 15 minutes.
    "default": Preset(),
    # The embedded sample in a few minutes.
    "quick": Preset(tile_px=128, altitudes_m=(80.0, 100.0), views_per_altitude=2, view_size=(192, 144),
                    epochs=6, batch_size=32, image_size=96),
}

# --flights: three legs one grid spacing apart, LEG_SPACINGS spacings long. The default's 4 (80 m
# on the 20 m grid) is benchmarks/bench_track.py's banepa-xp survey; the sample's test blocks are
# too small for it (no placement in 200 tries at 90 m), 3 spacings fit.
LEG_SPACINGS = {"default": 4, "quick": 3}
MAX_FLIGHTS = 100  # ~30 frames each: a few minutes of rendering and tracking on 2 cores


def flight_config(preset: Preset, flights: int, leg_spacings: int) -> FlightConfig:
    """The surveys of --flights: lawnmowers over the test split at the middle of the preset's
    altitudes, with its camera (field of view, frame size, largest invalid share) and seed;
    speed, frame interval, altitude noise, crab and tilt are geotiles.flight's defaults
    (5 m/s every 2 s: frames 10 m apart)."""
    return FlightConfig(pattern="lawnmower", flights=flights, legs=3,
                        leg_length_m=leg_spacings * preset.spacing_m, leg_spacing_m=preset.spacing_m,
                        altitude_m=float(statistics.median(preset.altitudes_m)),
                        width_px=preset.view_size[0], height_px=preset.view_size[1],
                        hfov_deg=preset.hfov_deg, max_invalid_fraction=preset.max_nodata,
                        split="test", seed=preset.seed)


def _settings(args, preset: Preset) -> dict:
    return {
        "rasters": [str(Path(r).resolve()) for r in args.rasters],
        "ortho": str(Path(args.ortho or args.rasters[0]).resolve()),
        "nodata": args.nodata,
        "preset": asdict(preset),
        "device": args.device,
    }


def photo_camera(photo_dir, view_width_px: int) -> dict:
    """The simulated camera that matches the real photos: ``hfov_deg`` from their 35 mm
    equivalent focal length and ``view_size`` of ``view_width_px`` with their aspect (medians
    over the photos; {} for what no photo says), so that training views look like the photos."""
    import numpy as np

    from geotiles.photos import find_photos, read_pose

    poses = [read_pose(path) for path in find_photos(photo_dir)]
    camera = {}
    fovs = [fov for fov in (pose.horizontal_fov_deg() for pose in poses) if fov is not None]
    if fovs:
        camera["hfov_deg"] = float(np.median(fovs))
    aspect = float(np.median([pose.height_px / pose.width_px for pose in poses]))
    camera["view_size"] = (view_width_px, max(8, round(view_width_px * aspect)))
    return camera


def run_pipeline(args) -> Path:
    preset = PRESETS["quick" if args.quick else "default"]
    if args.photos:  # the photos' camera unless --hfov / --view-size say otherwise
        camera = photo_camera(args.photos, preset.view_size[0])
        preset = replace(preset, **camera)
        log("simulated camera from the photos' EXIF: " + ", ".join(
            f"{name} {value:.1f}" if name == "hfov_deg" else f"{name} {value[0]}x{value[1]}"
            for name, value in camera.items()))
    overrides = {name: getattr(args, name) for name in OVERRIDABLE if getattr(args, name) is not None}
    preset = replace(preset, **overrides)
    preset = fit_preset_to_region(preset, args.ortho or args.rasters[0], args.nodata, overrides)
    check_preset(preset, args.nodata)
    out = Path(args.out)
    inputs = [*args.rasters, *([args.ortho] if args.ortho else []), *([args.photos] if args.photos else [])]
    with Run(out, _settings(args, preset), args.overwrite, inputs, "pipelines/train_region.py") as run:
        return _run_steps(run, args, preset)


def _run_steps(run: Run, args, preset: Preset) -> Path:
    out = run.out
    data = out / "data"
    progress = not args.quiet and sys.stderr.isatty()
    started = time.perf_counter()

    prepare_data(run, preset, args.rasters, args.ortho or args.rasters[0], args.nodata, progress)

    if not run.done("train"):
        log("training")
        batch_size, epochs, fitted = fit_training_to_split(data, preset, args)
        train_step(run, TrainConfig(index=str(data), epochs=epochs, batch_size=batch_size,
                                    image_size=preset.image_size, lr=preset.lr, seed=preset.seed,
                                    device=args.device, cache_dir=str(run.out / "cache")),
                   progress)
        run.finish("train", batch_size=batch_size, epochs=epochs, fitted=fitted,
                   seconds=round(time.perf_counter() - started, 1))

    if not run.done("evaluate"):
        log("evaluating")
        metrics = evaluate_step(run, data, args.device, progress)
        run.finish("evaluate", seconds=round(time.perf_counter() - started, 1))
    else:
        metrics = json.loads((out / "eval" / "metrics.json").read_text())

    registered = None
    if args.register:  # additive, like the photos: registration never changes the retrieval
        if not run.done("register"):
            log("registering the test views against their retrieved tiles")
            register_step(run, data, args)
            run.finish("register", seconds=round(time.perf_counter() - started, 1))
        registered = json.loads((out / "eval-registered" / "metrics.json").read_text())

    photos = None
    # Photos never take part in training; only their camera (above) shapes it, so they may come
    # later when --hfov and --view-size give the run's camera.
    if args.photos:
        photo_dir = str(Path(args.photos).resolve())
        facts = {"dir": photo_dir, "register": bool(args.register)}
        if {k: run.state["done"].get("photos", {}).get(k) for k in facts} != facts:
            log("localising the real photos")
            photos_step(run, data, args)
            run.finish("photos", **facts, seconds=round(time.perf_counter() - started, 1))
        photos = pd.read_csv(out / "photos.csv")

    flights = None
    if args.flights:  # additive: the frames are flown after training, never trained on
        config = flight_config(preset, args.flights, LEG_SPACINGS["quick" if args.quick else "default"])
        facts = json.loads(json.dumps({"ortho": str(Path(args.ortho or args.rasters[0]).resolve()),
                                       "flight": asdict(config)}))
        if not _done_with(run, "fly", facts):
            fly_step(data, args, config)
            run.finish("fly", **facts, seconds=round(time.perf_counter() - started, 1))
        if not _done_with(run, "track-flights", facts):
            track_flights_step(run, data, args)
            run.finish("track-flights", **facts, seconds=round(time.perf_counter() - started, 1))
        flights = json.loads((out / "eval-flights" / "metrics.json").read_text())["flights"]

    write_report(out, run, metrics, "Region run", photos)
    add_sizing_report(out / "report.md", run)
    if registered is not None or (photos is not None and "fix_error_m" in photos):
        add_registration_report(out / "report.md", registered, photos)
    if flights is not None:
        add_flights_report(out / "report.md", flights)
    log(f"done in {time.perf_counter() - started:.0f} s: {out / 'report.md'}")
    return out / "report.md"


# --- settings fitted to the region's size (g2cl.sizing) --------------------------------------

GEOMETRY_OPTIONS = ("size_m", "spacing_m", "altitudes_m", "buffer_m")
TRAINING_OPTIONS = ("batch_size", "epochs")


def ortho_ground_size(ortho, nodata: float | None) -> tuple[float, float]:
    """Width and height in ground metres of the orthophoto's valid pixels' bounds."""
    from geotiles.grid import region_crs, to_ground
    from geotiles.raster import open_source, valid_pixel_bounds

    source = open_source(ortho, nodata)
    with source.open() as dataset:
        crs = dataset.crs
    bounds = valid_pixel_bounds(source)
    if bounds is None:
        raise InputError(ortho, "has no valid pixel")
    left, bottom, right, top = to_ground(crs, bounds, region_crs([(crs, bounds)]))
    return right - left, top - bottom


def fit_preset_to_region(preset: Preset, ortho, nodata: float | None, given: dict) -> Preset:
    """The preset with its ground geometry scaled to the orthophoto's size
    (g2cl.sizing.fit_geometry), unless a geometry option was given; logs the choice."""
    from g2cl.sizing import Camera, Geometry, fit_geometry, with_geometry

    if any(name in given for name in GEOMETRY_OPTIONS):
        return preset
    width, height = ortho_ground_size(ortho, nodata)
    geometry = Geometry(preset.size_m, preset.spacing_m, tuple(preset.altitudes_m),
                        preset.jitter_m, preset.buffer_m)
    camera = Camera(preset.hfov_deg, preset.view_size[1] / preset.view_size[0],
                    CutOptions().scale_ratio ** (preset.scales - 1))
    fit = fit_geometry(width, height, geometry, camera, source=ortho)
    log(fit.describe(width, height))
    return with_geometry(preset, fit.geometry) if fit.factor != 1.0 else preset


def fit_training_to_split(data: Path, preset: Preset, args) -> tuple[int, int, str]:
    """(batch size, epochs, why) for the training locations the split left
    (g2cl.sizing.fit_training); options given on the command line are kept."""
    from g2cl.sizing import fit_training

    index = read_index(data)
    tiles = index.tiles
    with_both = set(tiles.loc[tiles["platform"] == "satellite", "location_id"]) & set(
        tiles.loc[tiles["platform"] == "uav", "location_id"])
    train = index.locations[index.locations["split"] == "train"]
    count = int(train["location_id"].isin(with_both).sum())
    advice = (f"use a larger orthophoto, a smaller --buffer (now {preset.buffer_m:g} m) or a "
              f"smaller --test-fraction (now {preset.test_fraction:g})")
    fit = fit_training(count, preset.batch_size, TrainConfig().pairs_per_location, preset.epochs,
                       source=data, advice=advice)
    given = [f"{option} {value} as given" for option, value in
             (("--batch-size", args.batch_size), ("--epochs", args.epochs)) if value is not None]
    if given:
        fit = replace(fit, batch_size=args.batch_size or fit.batch_size,
                      epochs=args.epochs or fit.epochs)
    why = "; ".join([f"{count} training locations, {fit.steps_per_epoch} steps per epoch", *given]
                    ) if given else fit.describe(count, preset.batch_size, preset.epochs)
    log(why)
    return fit.batch_size, fit.epochs, why


def add_sizing_report(report: Path, run: Run) -> None:
    """Append how the geometry, the batch and the epochs were chosen to report.md."""
    preset = run.state["settings"]["preset"]
    train = run.state["done"].get("train", {})
    lines = ["", "## Settings fitted to the region (g2cl.sizing)", "",
             f"- geometry: tiles {preset['size_m']:.1f} m every {preset['spacing_m']:.1f} m, views "
             f"from {', '.join(f'{a:g}' for a in preset['altitudes_m'])} m, buffer "
             f"{preset['buffer_m']:.1f} m (the preset's scaled to the orthophoto when no geometry "
             "option is given)",
             f"- training: {train.get('fitted', 'not recorded (a run from before sizing)')}; "
             f"batch {train.get('batch_size', '?')} pairs, {train.get('epochs', '?')} epochs", ""]
    write_text_atomic(report, report.read_text().rstrip("\n") + "\n" + "\n".join(lines))


def _done_with(run: Run, step: str, facts: dict) -> bool:
    """Whether ``step`` finished with these ``facts`` (an optional step reruns when they change)."""
    return {k: run.state["done"].get(step, {}).get(k) for k in facts} == facts


def cut_options(preset: Preset, nodata: float | None) -> CutOptions:
    options = CutOptions(scales=preset.scales, spacing=preset.spacing_m, size=preset.size_m,
                         tile_px=preset.tile_px, nodata=nodata, max_nodata=preset.max_nodata)
    options.check()
    return options


def simulate_config(preset: Preset) -> SimulateConfig:
    return SimulateConfig(altitudes_m=preset.altitudes_m, views_per_altitude=preset.views_per_altitude,
                          width_px=preset.view_size[0], height_px=preset.view_size[1],
                          hfov_deg=preset.hfov_deg, jitter_m=preset.jitter_m,
                          max_invalid_fraction=preset.max_nodata, seed=preset.seed)


def check_preset(preset: Preset, nodata: float | None) -> None:
    """Refuse settings that cannot work before any folder is made."""
    try:
        cut_options(preset, nodata)
        simulate_config(preset)
    except ValueError as exc:
        raise InputError(None, f"bad setting: {exc}") from None
    if not 0 < preset.test_fraction < 1 or not preset.buffer_m >= 0:
        raise InputError(None, "bad setting: --test-fraction lies in (0, 1) and --buffer is >= 0")


def prepare_data(run: Run, preset: Preset, rasters, ortho, nodata: float | None,
                 progress: bool) -> Path:
    """Cut, simulate, neighbours and split into RUN/data, skipping the steps already done."""
    data = run.out / "data"
    started = time.perf_counter()
    if not run.done("cut"):
        log("cutting satellite tiles")
        cut(rasters, data, cut_options(preset, nodata), overwrite=True, progress=progress)
        run.finish("cut", seconds=round(time.perf_counter() - started, 1))

    if not run.done("simulate"):
        log("simulating UAV views")
        report = simulate(ortho, data, simulate_config(preset), nodata=nodata,
                          overwrite=True, progress=progress)
        run.finish("simulate", views=report.views_written, skipped=report.views_skipped,
                   seconds=round(time.perf_counter() - started, 1))

    if not run.done("neighbours"):
        compute_neighbours(data, preset.neighbours_k)
        run.finish("neighbours", k=preset.neighbours_k)

    if not run.done("split"):
        log("splitting by spatial blocks")
        report = split_dataset(data, test_fraction=preset.test_fraction, buffer_m=preset.buffer_m,
                               seed=preset.seed, block_m=None, overwrite=True)
        run.finish("split", report=_jsonable(report))

    return data


def _jsonable(report) -> dict:
    raw = asdict(report) if hasattr(report, "__dataclass_fields__") else dict(vars(report))
    return json.loads(json.dumps(raw, default=str))


def photos_step(run: Run, data: Path, args) -> None:
    """Real drone photos (EXIF GPS = truth) localised against the satellite tiles."""
    from g2cl.checkpoint import load_encoder
    from g2cl.localise import localise
    from g2cl.register import RegisterConfig
    from geotiles.photos import find_photos

    encoder, config = load_encoder(run.out / "train", device=device_name(args.device))
    table = localise(encoder, read_index(data), find_photos(args.photos), image_size=config.image_size,
                     temperature=config.tau, north_up=config.north_up, device=device_name(args.device),
                     register=RegisterConfig() if args.register else None)
    with atomic_file(run.out / "photos.csv") as temporary:
        table.to_csv(temporary, index=False)


def register_step(run: Run, data: Path, args) -> None:
    """The test views registered against their top-5 tiles (g2cl evaluate --register) into
    RUN/eval-registered; RUN/eval, the retrieval evaluation, is left as it is (the images are
    embedded a second time for it)."""
    from g2cl.checkpoint import load_encoder
    from g2cl.evaluate import evaluate
    from g2cl.register import RegisterConfig

    device = device_name(args.device)
    encoder, config = load_encoder(run.out / "train", device=device)
    evaluate(encoder, read_index(data), run.out / "eval-registered", image_size=config.image_size,
             temperature=config.tau, north_up=config.north_up, setting=config.setting,
             device=device, overwrite=True, progress=not args.quiet and sys.stderr.isatty(),
             register=RegisterConfig())


def fly_step(data: Path, args, config: FlightConfig) -> None:
    """--flights: the surveys rendered from the orthophoto into RUN/data (replacing those of an
    earlier --flights, which share the pattern and seed)."""
    log(f"flying {config.flights} survey(s) over the test split")
    fly(args.ortho or args.rasters[0], data, config, nodata=args.nodata, overwrite=True)


def track_flights_step(run: Run, data: Path, args) -> None:
    """The flights tracked by RUN/train's last checkpoint (g2cl evaluate: its `flights` block)
    into RUN/eval-flights; its single-view metrics are RUN/eval's (the images are embedded
    again for it)."""
    from g2cl.checkpoint import load_encoder
    from g2cl.evaluate import evaluate

    log("tracking the flights")
    device = device_name(args.device)
    encoder, config = load_encoder(run.out / "train", device=device)
    evaluate(encoder, read_index(data), run.out / "eval-flights", image_size=config.image_size,
             temperature=config.tau, north_up=config.north_up, setting=config.setting,
             device=device, overwrite=True, progress=not args.quiet and sys.stderr.isatty())


def add_flights_report(report: Path, block: dict) -> None:
    """Append the flights' errors per flight and estimate, and pooled, to report.md."""
    def metres(value):
        return "-" if value is None else f"{value:.1f}"

    lines = ["", f"## Flights over the test split ({block['flights']} lawnmower survey(s), "
             f"{block['frames']} frames, g2cl.track)", "",
             f"Metres from the simulator's true position; {block['stage']}, no start prior, "
             f"{block['rejected']} raw fixes rejected (`eval-flights/flights.csv`, one row per frame).",
             "", "| flight | estimate | median | max | within 5 m | within 10 m | within 20 m | "
             "worst after the 5th frame | time to the first within 10 m (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    rows = [*block["sequences"].items(), ("all flights", block["all"])]
    for flight, by_estimate in rows:
        for name, m in by_estimate.items():
            lines.append(f"| {flight} | {name} | {m['median_m']:.1f} | {m['max_m']:.1f} | "
                         f"{m['within_5m']:.1%} | {m['within_10m']:.1%} | {m['within_20m']:.1%} | "
                         f"{metres(m['worst_after_5_m'])} | {metres(m['time_to_10m_s'])} |")
    if block["left_out"]:
        lines += ["", "Left out (frames outside the test split): " + ", ".join(block["left_out"])]
    lines.append("")
    write_text_atomic(report, report.read_text().rstrip("\n") + "\n" + "\n".join(lines))


def add_registration_report(report: Path, metrics: dict | None, photos: pd.DataFrame | None) -> None:
    """Append the retrieval and registered estimates side by side to report.md."""
    lines = ["", "## Registration against the retrieved tiles (g2cl.register, SIFT, top 5)", ""]
    if metrics is not None:
        block = metrics["registered"]
        retrieval, fixed = block["retrieval_top1_localisation"], block["localisation"]
        lines += [f"Test views, {block['registration_rate']:.1%} registered; the others keep the "
                  "retrieval top-1 tile centre (`eval-registered/registered.csv`, column `source`).", "",
                  "| | retrieval (top-1 tile centre) | registered, else top-1 |", "|---|---|---|"]
        lines += [f"| {name} | {retrieval[key]:.2f} m | {fixed[key]:.2f} m |"
                  for name, key in (("median", "median_m"), ("p90", "p90_m"), ("mean", "mean_m"))]
        lines += [f"| within {m} m | {retrieval[f'within_{m}m']:.1%} | {fixed[f'within_{m}m']:.1%} |"
                  for m in (1, 2, 5, 10)]
        lines += [f"| Recall@{k} | {metrics[f'recall@{k}']:.1%} | {block[f'reranked_recall@{k}']:.1%} "
                  "(re-ranked) |" for k in (1, 5)]
        lines.append("")
    if photos is not None and "fix_error_m" in photos:
        lines += ["Real photos (metres from the EXIF GPS position):", "",
                  "| photo | retrieval estimate | registered, else retrieval | source |",
                  "|---|---|---|---|"]
        lines += [f"| {Path(r.image).name} | {r.error_m:.1f} | {r.fix_error_m:.1f} | {r.fix_source} |"
                  for r in photos.itertuples()]
        lines.append("")
    write_text_atomic(report, report.read_text().rstrip("\n") + "\n" + "\n".join(lines))


OVERRIDABLE = ("size_m", "spacing_m", "scales", "tile_px", "altitudes_m", "hfov_deg", "view_size",
               "epochs", "batch_size", "image_size", "max_nodata", "buffer_m", "test_fraction")


def flight_count(text: str) -> int:
    """An argparse type: a whole number of flights from 0 to MAX_FLIGHTS."""
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or not 0 <= value <= MAX_FLIGHTS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of flights from 0 to "
                                         f"{MAX_FLIGHTS}")
    return value


def _floats(text: str) -> tuple[float, ...]:
    return tuple(finite_float(v) for v in text.split(","))


def _size(text: str) -> tuple[int, int]:
    width, height = text.lower().split("x")
    return int(width), int(height)


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("rasters", nargs="+", help="satellite raster(s): epochs of one region")
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument("--ortho", help="orthophoto the UAV views are rendered from (default: first raster)")
    parser.add_argument("--nodata", type=finite_float, help="value of empty areas in files without a nodata tag")
    parser.add_argument("--quick", action="store_true", help="the small preset (embedded sample, minutes)")
    parser.add_argument("--photos", help="a folder of real drone photos with EXIF GPS to localise after training; "
                        "the simulated camera (field of view, aspect) is taken from their EXIF")
    parser.add_argument("--size", dest="size_m", type=finite_float, help="ground footprint of the smallest tile, m")
    parser.add_argument("--spacing", dest="spacing_m", type=finite_float, help="distance between locations, m")
    parser.add_argument("--scales", type=int, help="tile scales")
    parser.add_argument("--tile-px", type=int, help="satellite tile side, pixels")
    parser.add_argument("--altitudes", dest="altitudes_m", type=_floats, help="UAV altitudes, e.g. 80,90,100")
    parser.add_argument("--hfov", dest="hfov_deg", type=finite_float, help="UAV camera horizontal field of view, degrees")
    parser.add_argument("--view-px", "--view-size", dest="view_size", type=_size,
                        help="simulated view size in pixels WxH, e.g. 256x144")
    parser.add_argument("--max-nodata", type=finite_float, help="largest invalid share of a kept tile or view")
    parser.add_argument("--test-fraction", type=finite_float, help="share of locations in test blocks")
    parser.add_argument("--buffer", dest="buffer_m", type=finite_float,
                        help="metres around test locations left out of training")
    parser.add_argument("--epochs", type=int, help="training epochs")
    parser.add_argument("--batch-size", type=int, help="pairs per training batch")
    parser.add_argument("--image-size", type=int, help="encoder input side, pixels")
    parser.add_argument("--register", action="store_true",
                        help="also register the test views (and photos) against their top-5 tiles")
    parser.add_argument("--flights", type=flight_count, default=0,
                        help=f"after training, fly this many lawnmower surveys (0 to {MAX_FLIGHTS}) "
                        "over the test split and track them (RUN/eval-flights)")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--overwrite", action="store_true", help="start again in an existing RUN")
    parser.add_argument("-q", "--quiet", action="store_true")
    args = parser.parse_args(argv)
    runs.QUIET = args.quiet
    run_pipeline(args)
    return 0


if __name__ == "__main__":
    exit_cleanly(main)
