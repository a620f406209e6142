"""Index I/O at scale: write, read and update (`geotiles neighbours`) a synthetic index of N
locations, the current code against a previous commit's (the baseline) in the same run.

    python benchmarks/bench_index.py --locations 1000000 [--scales 3] [--k 16] [--baseline REV]
    python benchmarks/bench_index.py --locations 10000000 --chunked --no-baseline

The index is what `geotiles cut` writes: N locations on a 20 m grid, N x scales footprint
polygons. `geotiles neighbours --k K` then runs as a command (a new process: imports, read the
locations, exact kNN, replace the layer), once with this checkout and once with the files of
``geotiles/`` at REV (default 3b46ea3, the last commit that stored one row per neighbour), each
on its own copy of the same index; then each reads its index back with its own `read_index`.
Wall and CPU seconds are given for each (CPU: the command's process, steadier on a shared
machine). The stages of the current command are timed in this process afterwards.

``--chunked`` streams the index to pyogrio in batches of 1M locations (the in-memory
GeoDataFrames of 30M tiles would not fit this machine) and reads only the locations back: the
scale test at 10M.
"""

from __future__ import annotations

import argparse
import itertools
import os
import resource
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyogrio
import shapely

REPO = Path(__file__).resolve().parents[1]

from geotiles.index import (  # noqa: E402
    LOCATION_COLUMNS,
    TILE_COLUMNS,
    _conform,
    _meta_frame,
    index_path,
    make_locations,
    make_tiles,
    neighbour_sets,
    read_locations,
    update_index,
    write_index,
)
from geotiles.neighbours import _checked_neighbours  # noqa: E402

SPACING_DEG = 20 / 111_320  # ~20 m of latitude
CHUNK = 1_000_000


def _ids(prefix: str, numbers: np.ndarray, width: int) -> pa.Array:
    return pc.binary_join_element_wise(prefix, pc.utf8_lpad(pa.array(numbers).cast(pa.string()),
                                                             width, "0"), "")


def grid_chunk(start: int, stop: int, side: int, scales: int):
    """Locations start..stop of a side x side 20 m grid near 10E 45N, and their tiles (ids
    like `geotiles cut`'s, one footprint square per scale)."""
    flat = np.arange(start, stop)
    row, col = np.divmod(flat, side)
    lon, lat = 10 + col * SPACING_DEG / np.cos(np.radians(45)), 45 - row * SPACING_DEG
    ids = pc.binary_join_element_wise(_ids("r", row, 5), _ids("c", col, 5), "")
    locations = pd.DataFrame({"location_id": ids.to_pandas(), "lon": lon, "lat": lat, "split": ""})
    owner = np.repeat(np.arange(len(flat)), scales)
    scale = np.tile(np.arange(scales), len(flat))
    half = (50 * 1.2 ** scale) / 111_320
    x, y = lon[owner], lat[owner]
    wide = half / np.cos(np.radians(45))
    owner_ids = ids.take(pa.array(owner))
    suffix = pc.binary_join_element_wise("_s", pa.array(scale).cast(pa.string()), "")
    tiles = pd.DataFrame({
        "tile_id": pc.binary_join_element_wise(owner_ids, suffix, "_2020", "").to_pandas(),
        "location_id": owner_ids.to_pandas(), "platform": "satellite", "scale": scale,
        "epoch": "2020", "gsd_m": 0.5, "lon": x, "lat": y, "nodata_fraction": 0.0,
        "location": pc.binary_join_element_wise(
            "satellite/2020/s", pa.array(scale).cast(pa.string()), "/", owner_ids, ".jpg",
            "").to_pandas(),
    })
    return locations, tiles, shapely.box(x - wide, y - half, x + wide, y + half)


def synthetic_index(locations: int, scales: int):
    side = int(np.ceil(np.sqrt(locations)))
    loc, tiles, footprints = grid_chunk(0, locations, side, scales)
    return make_locations(loc.location_id, loc.lon, loc.lat), make_tiles(tiles, footprints)


def write_chunked(folder: Path, locations: int, scales: int) -> None:
    """The index written through pyogrio's Arrow writer from a stream of 1M-location batches
    (one layer creation each, so GDAL builds the R-tree once at the end rather than row by row
    as appends do), with the layers and columns write_index gives."""
    side = int(np.ceil(np.sqrt(locations)))
    path = index_path(folder)

    def batches(layer: str):
        for start in range(0, locations, CHUNK):
            loc, tiles, footprints = grid_chunk(start, min(locations, start + CHUNK), side, scales)
            if layer == "locations":
                frame = _conform(loc, LOCATION_COLUMNS)
                geometry = shapely.points(loc.lon.to_numpy(), loc.lat.to_numpy())
            else:
                frame, geometry = _conform(tiles, TILE_COLUMNS), footprints
            table = pa.Table.from_pandas(frame, preserve_index=False)
            table = table.append_column("geometry", pa.array(shapely.to_wkb(geometry)))
            yield from table.to_batches()

    for layer, kind in (("locations", "Point"), ("tiles", "Polygon")):
        stream = batches(layer)
        first = next(stream)
        reader = pa.RecordBatchReader.from_batches(first.schema, itertools.chain([first], stream))
        pyogrio.write_arrow(reader, path, layer=layer, driver="GPKG", geometry_name="geometry",
                            geometry_type=kind, crs="EPSG:4326")
    pyogrio.write_dataframe(_meta_frame({}), path, layer="metadata", driver="GPKG")


def baseline_checkout(revision: str, into: Path) -> Path:
    """The files of geotiles/ at ``revision`` (a package the baseline processes import)."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", revision, "geotiles"],
                             check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


READ_SCRIPT = ("import sys, time; from geotiles.index import read_index; t = time.perf_counter(); "
               "i = read_index(sys.argv[1]); print(time.perf_counter() - t, len(i.neighbours))")


def timed_process(command: list[str], code: Path) -> tuple[float, float, str]:
    """(wall s, CPU s of the process, stdout) of a command importing geotiles from ``code``."""
    environment = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    result = subprocess.run(command, check=True, capture_output=True, text=True, env=environment)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, result.stdout


def cli_and_read(folder: Path, code: Path, k: int, read: bool) -> dict:
    neighbours = timed_process([sys.executable, "-c", "from geotiles.cli import main; main()",
                                "neighbours", str(folder), "--k", str(k)], code)
    times = {"neighbours": neighbours[:2]}
    if read:
        times["read"] = timed_process([sys.executable, "-c", READ_SCRIPT, str(folder)], code)[:2]
    return times


def stages(folder: Path, k: int) -> dict[str, float]:
    """The current `geotiles neighbours` stage by stage, in this process."""
    times = {}
    started = time.perf_counter()
    locations = read_locations(folder)
    times["read locations"] = time.perf_counter() - started
    started = time.perf_counter()
    names, rows, distance_m = _checked_neighbours(locations, k, folder, -1)
    times["exact kNN (cKDTree, haversine)"] = time.perf_counter() - started
    started = time.perf_counter()
    sets = neighbour_sets(names, names, rows, distance_m)
    times["stored form (Arrow)"] = time.perf_counter() - started
    started = time.perf_counter()
    shutil.copyfile(index_path(folder), folder / "copy.gpkg")
    times["copy of the file (part of the update)"] = time.perf_counter() - started
    (folder / "copy.gpkg").unlink()
    started = time.perf_counter()
    update_index(folder, neighbours=sets)
    times["update_index (copy, write, rename)"] = time.perf_counter() - started
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--locations", type=int, default=100_000)
    parser.add_argument("--scales", type=int, default=3)
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--baseline", default="3b46ea3", help="git revision of the baseline")
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--chunked", action="store_true", help="stream the write, read locations only")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temp)")
    args = parser.parse_args()
    print(f"{args.locations:,} locations, {args.locations * args.scales:,} tiles, k={args.k}; "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start")
    with tempfile.TemporaryDirectory(dir=args.work) as work:
        work = Path(work)
        new = work / "new"
        new.mkdir()
        started, cpu = time.perf_counter(), time.process_time()
        if args.chunked:
            write_chunked(new, args.locations, args.scales)
        else:
            locations, tiles = synthetic_index(args.locations, args.scales)
            made = time.perf_counter() - started
            print(f"made the synthetic index in memory: {made:.1f} s")
            started, cpu = time.perf_counter(), time.process_time()
            write_index(new, locations, tiles, {})
            del locations, tiles
        print(f"write ({'streamed in 1M batches' if args.chunked else 'write_index'}): "
              f"{time.perf_counter() - started:.1f} s wall, {time.process_time() - cpu:.1f} s CPU; "
              f"{index_path(new).stat().st_size / 1e9:.2f} GB")
        if args.chunked:
            started = time.perf_counter()
            count = len(read_locations(new))
            print(f"read_locations ({count:,}): {time.perf_counter() - started:.1f} s")
        results = {}
        if not args.no_baseline:
            old = work / "old"
            old.mkdir()
            shutil.copyfile(index_path(new), index_path(old))
            code = baseline_checkout(args.baseline, work / "baseline")
            results["baseline"] = cli_and_read(old, code, args.k, read=not args.chunked)
            shutil.rmtree(old)
        results["current"] = cli_and_read(new, REPO, args.k, read=not args.chunked)
        rows = [("geotiles neighbours (end to end, CLI)", "neighbours")]
        if not args.chunked:
            rows.append(("read_index (tiles, locations, neighbours)", "read"))
        print(f"\n| operation | baseline {args.baseline}: wall / CPU s | now: wall / CPU s | "
              "speed-up wall / CPU |\n|---|---:|---:|---:|")
        for label, key in rows:
            now = results["current"][key]
            if "baseline" in results:
                then = results["baseline"][key]
                print(f"| {label} | {then[0]:.1f} / {then[1]:.1f} | {now[0]:.1f} / {now[1]:.1f} | "
                      f"{then[0] / now[0]:.2f}x / {then[1] / now[1]:.2f}x |")
            else:
                print(f"| {label} | not run | {now[0]:.1f} / {now[1]:.1f} | |")
        if not args.chunked:
            print("\nStages of the current command (wall s, this process):")
            for name, seconds in stages(new, args.k).items():
                print(f"- {name}: {seconds:.1f}")
        own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
        print(f"\npeak RSS of this process {own:.2f} GB, "
              f"of a child {resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1e6:.2f} GB; "
              f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
