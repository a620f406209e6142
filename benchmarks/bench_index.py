"""Index I/O at scale: write, read and update (neighbours) a synthetic index of N locations,
through Arrow (what geotiles.index does) against pyogrio's row-by-row path, in the same run.

    python benchmarks/bench_index.py --locations 100000 [--scales 3] [--k 16]

The index is what `geotiles cut` writes: N locations, N x scales footprint polygons, then a
K-neighbour table from `geotiles neighbours`. The end-to-end row runs the `geotiles neighbours`
command itself (read the locations, exact kNN, replace the layer) on the written index.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyogrio
from shapely import polygons

from geotiles.index import (
    INDEX_FILE,
    LOCATION_COLUMNS,
    NEIGHBOUR_COLUMNS,
    TILE_COLUMNS,
    _conform,
    _meta_frame,
    make_locations,
    make_tiles,
    read_index,
    update_index,
    write_index,
)


def synthetic_index(locations: int, scales: int, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(locations)))
    flat = np.arange(locations)
    row, col = np.divmod(flat, side)
    spacing = 20 / 111_320  # ~20 m in degrees of latitude
    lon, lat = 10 + col * spacing / np.cos(np.radians(45)), 45 - row * spacing
    ids = np.array([f"r{r:05d}c{c:05d}" for r, c in zip(row, col)])
    loc = make_locations(ids, lon, lat)
    owner = np.repeat(flat, scales)
    scale = np.tile(np.arange(scales), locations)
    half = (50 * 1.2 ** scale) / 111_320
    x0, x1 = lon[owner] - half / np.cos(np.radians(45)), lon[owner] + half / np.cos(np.radians(45))
    y0, y1 = lat[owner] - half, lat[owner] + half
    ring = np.stack([np.stack(p, 1) for p in ((x0, y1), (x1, y1), (x1, y0), (x0, y0), (x0, y1))], 1)
    tiles = make_tiles(pd.DataFrame({
        "tile_id": [f"{ids[o]}_s{s}_2020" for o, s in zip(owner, scale)],
        "location_id": ids[owner], "platform": "satellite", "scale": scale, "epoch": "2020",
        "gsd_m": 0.5, "lon": lon[owner], "lat": lat[owner], "nodata_fraction": 0.0,
        "location": [f"satellite/2020/s{s}/{ids[o]}.jpg" for o, s in zip(owner, scale)],
    }), polygons(ring))
    neighbours = pd.DataFrame({
        "location_id": np.repeat(ids, k), "rank": np.tile(np.arange(1, k + 1), locations),
        "neighbour_id": ids[rng.integers(0, locations, locations * k)],
        "distance_m": rng.random(locations * k) * 100,
    })
    return loc, tiles, neighbours


def row_by_row(folder: Path, loc, tiles, neighbours) -> dict[str, float]:
    """The same three operations through pyogrio without Arrow (the previous code path)."""
    path = folder / INDEX_FILE
    times = {}
    started = time.perf_counter()
    for name, frame in (("locations", _conform(loc, LOCATION_COLUMNS)),
                        ("tiles", _conform(tiles, TILE_COLUMNS)), ("metadata", _meta_frame({}))):
        pyogrio.write_dataframe(frame, path, layer=name, driver="GPKG")
    times["write"] = time.perf_counter() - started
    started = time.perf_counter()
    for name in ("locations", "tiles"):
        pyogrio.read_dataframe(path, layer=name)
    times["read"] = time.perf_counter() - started
    started = time.perf_counter()
    copy = folder / "copy.gpkg"
    shutil.copyfile(path, copy)
    pyogrio.write_dataframe(_conform(neighbours, NEIGHBOUR_COLUMNS), copy, layer="neighbours",
                            driver="GPKG", layer_options={"OVERWRITE": "YES"})
    times["update"] = time.perf_counter() - started
    return times


def arrow(folder: Path, loc, tiles, neighbours) -> dict[str, float]:
    times = {}
    started = time.perf_counter()
    write_index(folder, loc, tiles, {})
    times["write"] = time.perf_counter() - started
    started = time.perf_counter()
    read_index(folder)
    times["read"] = time.perf_counter() - started
    started = time.perf_counter()
    update_index(folder, neighbours=neighbours)
    times["update"] = time.perf_counter() - started
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--locations", type=int, default=100_000)
    parser.add_argument("--scales", type=int, default=3)
    parser.add_argument("--k", type=int, default=16)
    args = parser.parse_args()
    loc, tiles, neighbours = synthetic_index(args.locations, args.scales, args.k)
    print(f"{args.locations:,} locations, {len(tiles):,} tiles, {len(neighbours):,} neighbour rows")
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        (work / "old").mkdir()
        (work / "new").mkdir()
        old = row_by_row(work / "old", loc, tiles, neighbours)
        new = arrow(work / "new", loc, tiles, neighbours)
        print(f"{'operation':<10} {'row by row (s)':>15} {'arrow (s)':>10} {'speed-up':>9}")
        for name in old:
            print(f"{name:<10} {old[name]:>15.2f} {new[name]:>10.2f} {old[name] / new[name]:>8.2f}x")
        started = time.perf_counter()
        command = [sys.executable, "-c", "from geotiles.cli import main; main()", "neighbours",
                   str(work / "new"), "--k", str(args.k)]
        subprocess.run(command, check=True, capture_output=True)
        print(f"end to end `geotiles neighbours --k {args.k}` (read, kNN, update): "
              f"{time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
