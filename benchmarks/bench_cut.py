"""Cutting speed and memory: geotiles' chunked cutter against its floor and a naive cutter, same run.

    python -m benchmarks.bench_cut [--px 20000] [--naive-tiles 300] [--workers 1 2] [--dask local:2 [--running]]
                                   [--ceiling] [--repeat 3]

Builds (once, under benchmarks/_work/) a PX x PX RGB GeoTIFF at 0.1 m, JPEG-compressed in 256 px
blocks and without overviews, like an OpenAerialMap mosaic, from mirrored copies of the shipped
Banepa sample. Then, each in its own process:
- fast: `geotiles.cut.cut` over the whole raster, 3 scales, 20 m spacing (all other options at
  their defaults), once per --workers value, with the seconds per stage of the cut;
- dask (with --dask): the same cut on a Dask cluster (`local:N`: a LocalCluster of N one-thread
  worker processes, started and stopped inside the timed call), against the first fast run,
  and the hours that 75 million tiles would take on one 16-core machine at its rate per core;
  with --running, also on a LocalCluster started before the timed call, as a cluster of one's
  own meets the cut (``--dask ADDRESS``), its workers' CPU time read from them;
- ceiling (with --ceiling): N copies of the one-process cut (N: the --dask cores, else the largest
  --workers value), started at once, each over the whole raster into its own folder. N times one
  process's time over the slowest copy's is what these cores gave this code just then, with no
  partition, no coordination and no start of anything: no parallel cut of it can beat that;
- floor (in the process of the first fast run, right after it): decoding every block of the
  raster once, plus JPEG-encoding as many 256 px tiles as the cut wrote, once each (cycling
  through 256 of the tiles it wrote). No cutter can do less on one core;
- naive: for a random sample of the same tiles, one independent full-resolution windowed read and
  one warp per tile per scale, writing the same JPEGs.
Prints tiles/s, floor / cut (1 = at the floor), the speed-up of more workers, fast / naive, and
each process's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .measure import machine, median, peak_rss_mb, ratio, stopwatch
from .regions import REPO, SAMPLE

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work"


def build_raster(px: int) -> Path:
    import rasterio
    from rasterio.transform import from_origin
    from rasterio.windows import Window

    path = WORK / f"mosaic_{px}.tif"
    if path.exists():
        return path
    WORK.mkdir(parents=True, exist_ok=True)
    with rasterio.open(SAMPLE) as src:
        base = src.read()
    tile = np.concatenate([base, base[:, :, ::-1]], axis=2)
    tile = np.concatenate([tile, tile[:, ::-1, :]], axis=1)  # mirrored 2x2: seamless repeats
    profile = dict(
        driver="GTiff", width=px, height=px, count=3, dtype="uint8", crs="EPSG:32645",
        transform=from_origin(330000, 3060000, 0.1, 0.1), tiled=True, blockxsize=256,
        blockysize=256, compress="JPEG", jpeg_quality=85, photometric="YCBCR",
    )
    partial = path.with_suffix(".partial.tif")
    strip = 1024
    with rasterio.open(partial, "w", **profile) as dst:
        for row0 in range(0, px, strip):
            rows = min(strip, px - row0)
            r = (np.arange(row0, row0 + rows) % tile.shape[1])
            c = np.arange(px) % tile.shape[2]
            dst.write(tile[:, r][:, :, c], window=Window(0, row0, px, rows))
    partial.rename(path)
    return path


def run_fast(raster: Path, out: Path, workers: int, dask: str | None = None,
             running: bool = False) -> dict:
    """One cut; with ``dask``, on that cluster, started inside the timed call, or with
    ``running``, started before it (as a cluster of one's own is: the cut then meets it as
    ``--dask ADDRESS`` would), its workers' CPU time read from them."""
    from geotiles.cut import CutOptions, cut, plan_cut, work_units
    from geotiles.cut.dask import cut_on_dask, dask_client
    from geotiles.index import read_index
    from geotiles.timing import StageTimes

    options = CutOptions(scales=3, spacing_m=20)
    times = StageTimes()
    if running:
        with dask_client(dask) as client:
            client.wait_for_workers(int(dask.removeprefix("local:")))
            # The workers' CPU time is read from them; their page faults are not counted, only
            # this process's.
            before = client.run(time.process_time)
            with stopwatch(children=True) as timing:
                cut_on_dask([raster], out, options, dask=client, overwrite=True, times=times)
            after = client.run(time.process_time)
        cpu = timing.cpu_s + sum(after[worker] - before[worker] for worker in after)
    else:
        with stopwatch(children=True) as timing:
            if dask:
                cut_on_dask([raster], out, options, dask=dask, overwrite=True, times=times)
            else:
                cut([raster], out, options, workers=workers, overwrite=True, times=times)
        cpu = timing.cpu_s
    plan = plan_cut([raster], options)
    cores = int(dask.removeprefix("local:")) if dask else workers
    return {"tiles": len(read_index(out).tiles), "seconds": timing.wall_s, "cpu_seconds": cpu,
            "page_faults": timing.page_faults,
            "stages": dict(times.seconds), "chunks": len(plan.chunks()),
            "units": len(work_units(plan, cores)), "cores": cores}


def run_floor(raster: Path, tiles: list[np.ndarray], count: int) -> dict:
    """Decode every block of ``raster`` once; JPEG-encode ``count`` tiles once each, cycling
    through ``tiles`` (a sample of what the cut wrote: encoding time depends on content), with
    the cut's own encoder (OpenCV's, 25% faster than Pillow's for the same bytes)."""
    import cv2
    import rasterio

    from geotiles.cut import CutOptions, encode_image

    cv2.setNumThreads(1)  # as the cut's workers
    with stopwatch(children=True) as floor:
        with stopwatch() as decode, rasterio.open(raster) as dataset:
            for _, window in dataset.block_windows(1):
                dataset.read(window=window)
        with stopwatch() as encode:
            for i in range(count):
                encode_image(tiles[i % len(tiles)], "jpg", CutOptions().quality)
    return {"decode_seconds": decode.wall_s, "encode_seconds": encode.wall_s,
            "floor_cpu_seconds": decode.cpu_s + encode.cpu_s, "floor_page_faults": floor.page_faults}


def run_naive(raster: Path, out: Path, count: int) -> dict:
    """One read of the tile's full-resolution window and one warp, per tile per scale."""
    from rasterio.warp import transform_bounds
    from rasterio.windows import Window, from_bounds

    from geotiles.cut import CutOptions, encode_image, plan_cut, warp_tile
    from geotiles.cut.read import _pixel_window

    options = CutOptions(scales=3, spacing_m=20)
    plan = plan_cut([raster], options)
    rng = np.random.default_rng(0)
    picks = rng.choice(plan.grid.size * options.scales, size=count, replace=False)
    source = plan.sources[0].source
    out.mkdir(parents=True, exist_ok=True)
    with stopwatch() as timing, source.open() as dataset:
        full = Window(0, 0, dataset.width, dataset.height)
        for pick in picks:
            flat, scale = divmod(int(pick), options.scales)
            x, y = plan.grid.xy(np.array([flat]))
            half = options.footprint_m(scale) / 2 + 1
            bounds = transform_bounds(plan.grid.crs, dataset.crs, x[0] - half, y[0] - half,
                                      x[0] + half, y[0] + half)
            window = _pixel_window(from_bounds(*bounds, transform=dataset.transform), full)
            data = dataset.read([1, 2, 3], window=window, out_dtype="float32")
            valid = (dataset.dataset_mask(window=window) > 0).astype(np.float32)
            stack = np.concatenate([data, valid[None]])
            tile = warp_tile(stack, dataset.window_transform(window), dataset.crs, plan.grid.crs,
                             x[0], y[0], options.footprint_m(scale), options.tile_px)
            pixels = np.clip(np.rint(tile[:-1]), 0, 255).astype(np.uint8)
            (out / f"{pick}.jpg").write_bytes(encode_image(np.moveaxis(pixels, 0, -1), "jpg", options.quality))
    return {"tiles": count, "seconds": timing.wall_s}


def child(mode: str, raster: Path, workers: int, count: int, floor: bool, dask: str | None,
          running: bool = False, copy: int = 0) -> None:
    import rasterio
    from PIL import Image

    from geotiles.cut import GDAL_CACHE_BYTES

    out = WORK / f"out_{mode}" if not copy else WORK / f"out_{mode}_copy{copy}"
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES):  # the same block cache for all
        result = run_fast(raster, out, workers, dask, running) if mode == "fast" else \
            run_naive(raster, out, count)
    result["peak_rss_mb"] = peak_rss_mb()
    if mode == "fast" and (workers > 1 or dask):
        result["peak_rss_mb_children"] = peak_rss_mb(children=True)
    if floor:
        written = sorted(out.rglob("*.jpg"))
        sample = [np.asarray(Image.open(path)) for path in written[:: max(1, len(written) // 256)]]
    shutil.rmtree(out, ignore_errors=True)
    if floor:
        result.update(run_floor(raster, sample, result["tiles"]))
    print(json.dumps(result))


def _command(mode: str, args, workers: int, floor: bool = False, dask: str | None = None,
             running: bool = False, copy: int = 0) -> list[str]:
    command = [sys.executable, "-m", "benchmarks.bench_cut", "--child", mode, "--px", str(args.px),
               "--naive-tiles", str(args.naive_tiles), "--workers", str(workers)]
    if floor:
        command.append("--floor")
    if dask:
        command += ["--dask", dask]
    if running:
        command.append("--running")
    if copy:
        command += ["--copy", str(copy)]
    return command


def _result(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def _child(mode: str, args, workers: int, floor: bool = False, dask: str | None = None,
           running: bool = False) -> dict:
    command = _command(mode, args, workers, floor, dask, running)
    return _result(subprocess.run(command, check=True, capture_output=True, text=True, cwd=REPO).stdout)


def _copies_at_once(args, count: int) -> dict:
    """``count`` one-process cuts of the whole raster, started together, each into its own folder."""
    processes = [subprocess.Popen(_command("fast", args, 1, copy=k + 1), stdout=subprocess.PIPE, text=True,
                                  cwd=REPO) for k in range(count)]
    outputs = [process.communicate()[0] for process in processes]
    for process in processes:
        if process.returncode:
            raise subprocess.CalledProcessError(process.returncode, process.args)
    copies = [_result(output) for output in outputs]
    stages: dict[str, float] = {}
    for copy in copies:
        for stage, seconds in copy["stages"].items():
            stages[stage] = stages.get(stage, 0.0) + seconds
    return {"copies": copies, "seconds": max(c["seconds"] for c in copies), "stages": stages,
            "cpu_seconds": sum(c["cpu_seconds"] for c in copies)}


def _ceiling(first: dict, ceiling: dict) -> float:
    """What the cores gave: copies x one process's time / the slowest copy's."""
    return len(ceiling["copies"]) * first["seconds"] / ceiling["seconds"]


# The Dask cuts of a repeat: the cluster started inside the timed call, and (--running) before it.
DASK_RUNS = ("dask", "dask, running")
CEILING = "ceiling"


def _speed_up(baseline_name: str, baseline: dict, run: dict) -> None:
    # On idle cores no better than the cores times the CPU-time ratio: more processes do more
    # work (their start, decoding the overlap of units that one process serves from its cache).
    bound = run["cores"] / baseline["cores"] * baseline["cpu_seconds"] / run["cpu_seconds"]
    print(f"  speed-up over {baseline_name}: {ratio(baseline['seconds'], run['seconds']):.2f}x by wall time; "
          f"at most {bound:.2f}x on idle cores ({run['cores']} / {baseline['cores']} cores x CPU-time ratio "
          f"{baseline['cpu_seconds'] / run['cpu_seconds']:.2f})")


def _floor_lines(workers: int, run: dict) -> None:
    floor = run["decode_seconds"] + run["encode_seconds"]
    print(f"floor: decode every block once {run['decode_seconds']:.1f} s + encode {run['tiles']} "
          f"tiles once {run['encode_seconds']:.1f} s = {floor:.1f} s; {run['floor_page_faults']:,} page faults")
    print(f"floor / cut (workers={workers}): {ratio(floor, run['seconds']):.2f} by wall time; "
          f"{run['floor_cpu_seconds']:.1f} / {run['cpu_seconds']:.1f} = "
          f"{ratio(run['floor_cpu_seconds'], run['cpu_seconds']):.2f} by CPU time (steadier on shared cores)")


def _medians(workers: list[int], repeats: list[dict]) -> None:
    first = workers[0]
    ratios = [r[first]["floor_cpu_seconds"] / r[first]["cpu_seconds"] for r in repeats]
    walls = [(r[first]["decode_seconds"] + r[first]["encode_seconds"]) / r[first]["seconds"] for r in repeats]
    print(f"median over {len(repeats)} repeats: floor / cut (workers={first}) {median(walls):.2f} by wall "
          f"time, {median(ratios):.2f} by CPU time")
    for w in [*workers[1:], *(key for key in DASK_RUNS if key in repeats[0])]:
        speed = [r[first]["seconds"] / r[w]["seconds"] for r in repeats]
        name = w if w in DASK_RUNS else f"workers={w}"
        print(f"median over {len(repeats)} repeats: {name} over workers={first} "
              f"{median(speed):.2f}x by wall time (each: {', '.join(f'{x:.2f}' for x in speed)})")
        if CEILING in repeats[0]:
            share = [r[first]["seconds"] / r[w]["seconds"] / _ceiling(r[first], r[CEILING]) for r in repeats]
            print(f"  of the same repeat's ceiling: median {median(share):.0%} "
                  f"(each: {', '.join(f'{x:.0%}' for x in share)})")
    if CEILING in repeats[0]:
        ceilings = [_ceiling(r[first], r[CEILING]) for r in repeats]
        print(f"median over {len(repeats)} repeats: ceiling {median(ceilings):.2f}x "
              f"(each: {', '.join(f'{x:.2f}' for x in ceilings)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--px", type=int, default=20000, help="raster side in pixels (0.1 m each)")
    parser.add_argument("--naive-tiles", type=int, default=300)
    parser.add_argument("--workers", type=int, nargs="+", default=[1])
    parser.add_argument("--dask", help="also cut on this Dask cluster: local:N (N worker processes)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="time each --workers cut and the --dask cut this many times, alternating "
                             "(unsteady machines)")
    parser.add_argument("--running", action="store_true",
                        help="also time the --dask cut on a cluster started before it (as an address is)")
    parser.add_argument("--ceiling", action="store_true",
                        help="also time as many one-process cuts at once as the parallel cuts have cores")
    parser.add_argument("--child", choices=["fast", "naive"])
    parser.add_argument("--copy", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--floor", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.running and not args.dask:
        parser.error("--running times the --dask cut on a cluster started before it: give --dask local:N")
    if args.dask and not args.dask.startswith("local:"):
        parser.error("--dask takes local:N here (the projection needs the number of cores)")
    if args.ceiling and args.workers[0] != 1:
        parser.error("--ceiling compares with one process: give --workers 1 first")
    cores = int(args.dask.removeprefix("local:")) if args.dask else max(args.workers)
    if args.ceiling and cores < 2:
        parser.error("--ceiling needs a parallel cut to bound: --dask local:N or more --workers")
    raster = build_raster(args.px)
    if args.child:
        child(args.child, raster, args.workers[0], args.naive_tiles, args.floor, args.dask, args.running,
              args.copy)
        return
    # Repeats alternate between the --workers values, so that a slow spell of the machine falls
    # on both sides; each repeat of the first value measures the floor in its own process.
    # The Dask cut is part of each repeat too, and is compared with that repeat's one process.
    repeats = []
    for _ in range(args.repeat):
        repeat = {w: _child("fast", args, w, floor=i == 0) for i, w in enumerate(args.workers)}
        if args.dask:
            repeat["dask"] = _child("fast", args, 1, dask=args.dask)
        if args.dask and args.running:
            repeat["dask, running"] = _child("fast", args, 1, dask=args.dask, running=True)
        if args.ceiling:
            repeat[CEILING] = _copies_at_once(args, cores)
        repeats.append(repeat)
    naive = _child("naive", args, 1)
    print(machine().header())
    print(f"raster: {args.px} x {args.px} RGB, 0.1 m, JPEG in 256 px blocks, no overviews")
    for repeat, fast in enumerate(repeats):
        if args.repeat > 1:
            print(f"repeat {repeat + 1} of {args.repeat}:")
        first = fast[args.workers[0]]
        for workers, run in ((w, r) for w, r in fast.items() if w not in (*DASK_RUNS, CEILING)):
            stages = run["stages"]
            print(f"fast (workers={workers}): {run['tiles']} tiles in {run['seconds']:.1f} s = "
                  f"{run['tiles'] / run['seconds']:.1f} tiles/s, peak RSS {run['peak_rss_mb']:.0f} MB"
                  + (f" (workers {run['peak_rss_mb_children']:.0f} MB each at most)" if workers > 1 else ""))
            print("  stages (s, summed over workers): " + ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
                  + (f"; outside them {run['seconds'] - sum(stages.values()):.1f}" if workers == 1 else ""))
            print(f"  CPU time of all its processes {run['cpu_seconds']:.1f} s over {run['chunks']} chunks "
                  f"in {run['units']} work units; {run['page_faults']:,} page faults")
            if workers != args.workers[0]:
                _speed_up(f"workers={args.workers[0]}", first, run)
        _floor_lines(args.workers[0], first)
        for key in DASK_RUNS:
            if key in fast:
                _dask_lines(args.dask, args.workers[0], first, fast[key], running=key != "dask")
        if CEILING in fast:
            _ceiling_lines(first, fast)
    if args.repeat > 1:
        _medians(args.workers, repeats)
    if not naive["tiles"]:  # --naive-tiles 0: no naive cut to compare with
        return
    first = repeats[0][args.workers[0]]
    naive_rate = naive["tiles"] / naive["seconds"]
    print(f"naive: {naive['tiles']} tiles in {naive['seconds']:.1f} s = {naive_rate:.1f} tiles/s, "
          f"peak RSS {naive['peak_rss_mb']:.0f} MB")
    print(f"ratio fast/naive: {ratio(first['tiles'] / first['seconds'], naive_rate):.2f}x")


def _dask_lines(address: str, workers: int, first: dict, dask: dict, running: bool = False) -> None:
    """The Dask cut of one repeat, against that repeat's one-process cut ``first``."""
    started = "the cluster started before the cut" if running else "cluster start and stop included"
    print(f"dask ({address}): {dask['tiles']} tiles in {dask['seconds']:.1f} s = "
          f"{dask['tiles'] / dask['seconds']:.1f} tiles/s, {started}; "
          f"peak RSS {dask['peak_rss_mb']:.0f} MB (its processes {dask['peak_rss_mb_children']:.0f} MB at most)")
    print("  stages (s, summed over workers): " + ", ".join(f"{k} {v:.1f}" for k, v in dask["stages"].items()))
    print(f"  CPU time of all its processes {dask['cpu_seconds']:.1f} s in {dask['units']} work units")
    _speed_up(f"one process (workers={workers})", first, dask)
    per_core = dask["tiles"] / dask["seconds"] / dask["cores"]
    print(f"  projection, assuming the rate grows linearly with cores: 75,000,000 tiles on one "
          f"16-core worker at {per_core:.0f} tiles/s per core = {75e6 / (16 * per_core) / 3600:.1f} h")


def _ceiling_lines(first: dict, fast: dict) -> None:
    ceiling = fast[CEILING]
    count = len(ceiling["copies"])
    print(f"ceiling: {count} one-process cuts of the whole raster at once took "
          + ", ".join(f"{c['seconds']:.1f} s" for c in ceiling["copies"])
          + f" ({ceiling['cpu_seconds']:.1f} s of CPU): these cores gave {_ceiling(first, ceiling):.2f}x "
          f"one process's rate just then")
    print("  stages (s, summed over copies): " + ", ".join(f"{k} {v:.1f}" for k, v in ceiling["stages"].items()))
    for key in (k for k in fast if k not in (CEILING, 1)):
        speed = first["seconds"] / fast[key]["seconds"]
        name = key if key in DASK_RUNS else f"workers={key}"
        print(f"  {name}: {speed:.2f}x, {speed / _ceiling(first, ceiling):.0%} of the ceiling")


if __name__ == "__main__":
    main()
