"""Index I/O at scale: write, read and update (`geotiles neighbours`) a synthetic index of N
locations, through the GeoPackage alone and with its Parquet copy, in the same run.

    python -m benchmarks.bench_index --locations 1000000 [--scales 3] [--k 16] [--baseline REV]
    python -m benchmarks.bench_index --locations 10000000 --chunked --no-baseline

The index is what `geotiles cut` writes: N locations on a 20 m grid, N x scales footprint
polygons. It is written twice, with ``write_index(..., parquet=False)`` and ``parquet=True``.
`geotiles neighbours --k K` then runs as a command (a new process: imports, read the locations,
exact kNN, replace the layer) on each, and each is read back with `read_index`, with and
without geometry, each read in a process of its own. With a baseline (default 3b46ea3, the
last commit that stored one row per neighbour), the files of ``geotiles/`` at REV run the
command and the read on a third copy (each process started in its code's folder, which
``python -c`` puts first on the path). Wall and CPU seconds are given for each (CPU: the
process's, steadier on a shared machine) and its peak RSS (polled every 0.2 s). A watchdog
stops a process when the machine's available memory falls below ``--memory-floor-gb``.

``--chunked`` streams the index to pyogrio (and its copy to Parquet) in batches of 1M locations
(the in-memory GeoDataFrames of 30M tiles would not fit this machine), once, with the copy:
the scale test at 10M.
"""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyogrio
import shapely

from geotiles.index import (
    CRS,
    LOCATION_COLUMNS,
    TILE_COLUMNS,
    index_path,
    make_locations,
    make_tiles,
    neighbour_sets,
    read_locations,
    update_index,
    write_index,
)
from geotiles.index.schema import _conform
from geotiles.index.write import _write_meta
from geotiles.index_parquet import copy_folder, staged_copies
from geotiles.neighbours import _checked_neighbours
from geotiles.timing import StageTimes

from .measure import available_memory_gb, load_average, rss_bytes, stopwatch
from .regions import REPO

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


def write_chunked(folder: Path, locations: int, scales: int) -> dict[str, float]:
    """The index written through pyogrio's Arrow writer from a stream of 1M-location batches
    (one layer creation each, so GDAL builds the R-tree once at the end rather than row by row
    as appends do), with the layers and columns write_index gives; then its Parquet copy from
    a second pass over the same batches. Returns the wall seconds of each part."""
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

    times = StageTimes()
    with times.stage("GeoPackage layers (streamed)"):
        for layer, kind in (("locations", "Point"), ("tiles", "Polygon")):
            stream = batches(layer)
            first = next(stream)
            reader = pa.RecordBatchReader.from_batches(first.schema, itertools.chain([first], stream))
            pyogrio.write_arrow(reader, path, layer=layer, driver="GPKG", geometry_name="geometry",
                                geometry_type=kind, crs=CRS)
    with times.stage("Parquet copy (streamed; includes making the batches again)"), \
            staged_copies(path, CRS) as copies:
        for layer in ("locations", "tiles"):
            copies.add(path, layer, batches(layer))
    _write_meta(path, {}, copies.digests, replace=False)
    return dict(times.seconds)


def baseline_checkout(revision: str, into: Path) -> Path:
    """The files of geotiles/ at ``revision`` (a package the baseline processes import)."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", revision, "geotiles"],
                             check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


# The baseline's read_index takes no options. The read is timed by this checkout's
# benchmarks.measure (on the path after the code's own folder).
READ_SCRIPT = ("import sys; from geotiles.index import read_index; from benchmarks.measure import stopwatch\n"
               "with stopwatch() as timing: i = read_index(sys.argv[1]{options})\n"
               "print(timing.wall_s, len(i.tiles))")


READS = {"": "read_index (everything)", "-bare": "read_index(geometry=False)",
         "-bare-nonb": "read_index(geometry=False, neighbours=False)"}


def read_command(folder: Path, variant: str | None) -> list[str]:
    """The read of a process of its own: ``variant`` is a key of READS (None: the baseline's)."""
    options = "" if variant is None else (f", geometry={'bare' not in variant}, "
                                          f"neighbours={'nonb' not in variant}")
    return [sys.executable, "-c", READ_SCRIPT.format(options=options), str(folder)]


@dataclass
class Run:
    wall: float
    cpu: float
    peak_gb: float
    stopped: bool  # by the memory watchdog
    output: str

    def cell(self) -> str:
        if self.stopped:
            return f"stopped by the watchdog after {self.wall:.0f} s (RSS {self.peak_gb:.1f} GB)"
        return f"{self.wall:.1f} / {self.cpu:.1f} / {self.peak_gb:.1f}"

    def inner(self) -> str:
        """The read's own seconds, as the read script prints them (imports left out)."""
        return "" if self.stopped else f" ({float(self.output.split()[0]):.1f})"


def timed_process(command: list[str], code: Path, floor_gb: float) -> Run:
    """A command importing geotiles from ``code`` (started in that folder, so that ``python -c``
    finds that code first): wall s, CPU s, peak RSS; killed when the machine's available memory
    falls below ``floor_gb`` (other users' jobs share it)."""
    path = os.pathsep.join(dict.fromkeys([str(code), str(REPO)]))  # REPO: benchmarks.measure
    environment = {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryFile("w+") as output, stopwatch(own=False, children=True) as timing:
        process = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT,
                                   text=True, env=environment, cwd=code)
        peak, stopped = 0.0, False
        while process.poll() is None:
            peak = max(peak, rss_bytes(process.pid) / 1e9)
            if available_memory_gb() < floor_gb:
                process.kill()
                stopped = True
            time.sleep(0.2)
        output.seek(0)
        text = output.read()
    if process.returncode and not stopped:
        raise RuntimeError(f"{command[:4]} failed:\n{text[-3000:]}")
    return Run(timing.wall_s, timing.cpu_s, peak, stopped, text)


def neighbours_command(folder: Path, k: int) -> list[str]:
    return [sys.executable, "-c", "from geotiles.cli import main; main()", "neighbours",
            str(folder), "--k", str(k)]


def stages(folder: Path, k: int) -> dict[str, float]:
    """The current `geotiles neighbours` stage by stage, in this process."""
    times = StageTimes()
    with times.stage("read locations"):
        locations = read_locations(folder)
    with times.stage("exact kNN (cKDTree, haversine)"):
        names, rows, distance_m = _checked_neighbours(locations, k, folder, -1)
    with times.stage("stored form (Arrow)"):
        sets = neighbour_sets(names, names, rows, distance_m)
    with times.stage("copy of the file (part of the update)"):
        shutil.copyfile(index_path(folder), folder / "copy.gpkg")
    (folder / "copy.gpkg").unlink()
    with times.stage("update_index (copy, write, rename)"):
        update_index(folder, neighbours=sets)
    return dict(times.seconds)


def folder_gb(path: Path) -> float:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--locations", type=int, default=100_000)
    parser.add_argument("--scales", type=int, default=3)
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--baseline", default="3b46ea3", help="git revision of the baseline")
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--chunked", action="store_true",
                        help="stream the write (with the Parquet copy); the 10M scale test")
    parser.add_argument("--reads", default="parquet-bare,gpkg-bare,parquet,gpkg",
                        help="reads to time, in order: (parquet|gpkg)[-bare[-nonb]]; bare: "
                             "no geometry, nonb: no neighbours")
    parser.add_argument("--memory-floor-gb", type=float, default=2.0)
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temp)")
    args = parser.parse_args()
    print(f"{args.locations:,} locations, {args.locations * args.scales:,} tiles, k={args.k}; "
          f"{os.cpu_count()} cores, load average {load_average():.1f} at the start, "
          f"{available_memory_gb():.1f} GB available")
    floor = args.memory_floor_gb
    with tempfile.TemporaryDirectory(dir=args.work) as work:
        work = Path(work)
        folders = {"gpkg": work / "plain", "parquet": work / "copy"}
        writes = {}
        if args.chunked:
            del folders["gpkg"]
            folders["parquet"].mkdir()
            for name, seconds in write_chunked(folders["parquet"], args.locations,
                                               args.scales).items():
                print(f"write, {name}: {seconds:.1f} s")
        else:
            with stopwatch() as making:
                locations, tiles = synthetic_index(args.locations, args.scales)
            print(f"made the synthetic index in memory: {making.wall_s:.1f} s")
            for kind, folder in folders.items():
                folder.mkdir()
                with stopwatch() as writing:
                    write_index(folder, locations, tiles, {}, parquet=kind == "parquet")
                writes[kind] = (writing.wall_s, writing.cpu_s)
            del locations, tiles
        for kind, folder in folders.items():
            copy = copy_folder(index_path(folder))
            print(f"{kind}: index.gpkg {folder_gb(index_path(folder)):.2f} GB"
                  + (f", index.parquet/ {folder_gb(copy):.2f} GB" if copy.exists() else ""))
        if not args.no_baseline:
            old = work / "old"
            old.mkdir()
            shutil.copyfile(index_path(folders["gpkg"]), index_path(old))
            code = baseline_checkout(args.baseline, work / "baseline")
            baseline = {"neighbours": timed_process(neighbours_command(old, args.k), code, floor),
                        "read": timed_process(read_command(old, None), code, floor)}
            shutil.rmtree(old)
        updates = {kind: timed_process(neighbours_command(folder, args.k), REPO, floor)
                   for kind, folder in folders.items()}
        reads = {}
        for read in args.reads.split(","):
            kind, _, variant = read.partition("-")
            if kind in folders:
                reads[read] = timed_process(read_command(folders[kind], variant and "-" + variant),
                                            REPO, floor)
        print("\nwall s / CPU s / peak RSS GB of each process, and (the read's own s); "
              "writes: in this process, wall / CPU s\n")
        columns = [kind for kind in ("gpkg", "parquet") if kind in folders]
        titles = {"gpkg": "GeoPackage only", "parquet": "with the Parquet copy"}
        print("| operation | " + " | ".join(titles[c] for c in columns) + " |")
        print("|---|" + "---:|" * len(columns))
        if writes:
            print("| write_index | " + " | ".join(f"{writes[c][0]:.1f} / {writes[c][1]:.1f}"
                                                  for c in columns) + " |")
        print(f"| geotiles neighbours --k {args.k} (CLI, end to end) | "
              + " | ".join(updates[c].cell() for c in columns) + " |")
        for suffix, label in READS.items():
            if any(c + suffix in reads for c in columns):
                print(f"| {label} | " + " | ".join(
                    reads[c + suffix].cell() + reads[c + suffix].inner()
                    if c + suffix in reads else "not run" for c in columns) + " |")
        if not args.no_baseline:
            print(f"\nbaseline {args.baseline} (GeoPackage, one row per neighbour): neighbours "
                  f"{baseline['neighbours'].cell()}, read_index {baseline['read'].cell()}"
                  f"{baseline['read'].inner()}")
        if not args.chunked:
            print("\nStages of the current command on the index with the copy (wall s, this "
                  "process):")
            for name, seconds in stages(folders["parquet"], args.k).items():
                print(f"- {name}: {seconds:.1f}")
        print(f"\nload average {load_average():.1f} at the end")


if __name__ == "__main__":
    main()
