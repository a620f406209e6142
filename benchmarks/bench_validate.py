"""What checking an index on read costs (issue 31): `read_index` with and without its checks
(:mod:`geotiles.index.validate`), in the same process and run, on a synthetic index of N
locations.

    python -m benchmarks.bench_validate --locations 1000000 [--scales 3] [--k 16] [--repeat 3]

The index is bench_index's (`geotiles cut`'s layout: a 20 m grid, ``scales`` footprints per
location, the Parquet copy that an index of this size gets) with `geotiles neighbours --k K`.
Each round reads it every way that ``--reads`` names, once with the checks and once with them
replaced by no-ops (in alternating order), and then times the checks alone on the frames of a
read; the goal is that they cost at most 5 % of `read_index`. The read ``gpkg`` is
`read_index(DIR)` of the GeoPackage itself, as for an index without the copy (below
PARQUET_MIN_ROWS, or with the copy removed): there the checks include SQLite's scan of the
layers' numbers (:func:`geotiles.index.validate.check_stored_numbers`), which is also timed
alone, beside the forms of it not chosen. Wall and CPU seconds of this process are given: the
machine is shared, and CPU seconds move less with its load.
"""

from __future__ import annotations

import argparse
import sqlite3
import tempfile
from contextlib import contextmanager
from pathlib import Path

from geotiles.index import read as index_read
from geotiles.index import read_index, write_index
from geotiles.index.validate import (
    STORED_NUMBERS,
    check_locations,
    check_neighbours,
    check_stored_numbers,
    check_tiles,
)
from geotiles.neighbours import compute_neighbours

from .bench_index import synthetic_index
from .measure import Timing, machine, median, stopwatch

RESULTS = Path(__file__).resolve().parent / "results" / "validate.md"
# name: (read_index's options, how the table shows them)
READS = {"all": ({}, "`read_index(DIR)`"),
         "bare": ({"geometry": False}, "`read_index(DIR, geometry=False)`"),
         "bare-nonb": ({"geometry": False, "neighbours": False},
                       "`read_index(DIR, geometry=False, neighbours=False)`"),
         "gpkg": ({}, "`read_index(DIR)` of the GeoPackage itself (no copy)")}
FROM_GPKG = {"gpkg"}  # reads made as if the index had no Parquet copy


CHECKS = ("check_locations", "check_tiles", "check_neighbours", "check_stored_numbers",
          "check_neighbour_numbers")


@contextmanager
def patched_checks(replace):
    """`read_index` with each of its value checks replaced by ``replace(check)``."""
    saved = {name: getattr(index_read, name) for name in CHECKS}
    for name, check in saved.items():
        setattr(index_read, name, replace(check))
    try:
        yield
    finally:
        for name, check in saved.items():
            setattr(index_read, name, check)


def unchecked():
    """`read_index` with its value checks as no-ops (the required-column test stays: it is what
    the read did before the checks, a lookup per column)."""
    return patched_checks(lambda check: lambda *args, **kwargs: None)


@contextmanager
def without_copies(active: bool):
    """`read_index` as if the index had no Parquet copy (where ``active``)."""
    saved = index_read.matching_copies
    if active:
        index_read.matching_copies = lambda gpkg, recorded: {}
    try:
        yield
    finally:
        index_read.matching_copies = saved


def timed_read(folder: Path, options: dict, checked: bool,
               from_gpkg: bool = False) -> tuple[Timing, float]:
    """The read's timing, and the CPU seconds spent inside the checks during it."""
    inside = [0.0]

    def timed(check):
        def run(*args, **kwargs):
            with stopwatch() as timing:
                result = check(*args, **kwargs)
            inside[0] += timing.cpu_s
            return result
        return run

    with without_copies(from_gpkg), patched_checks(timed) if checked else unchecked(), \
            stopwatch() as timing:
        read_index(folder, **options)
    return timing, inside[0]


def checks_alone(folder: Path, repeat: int) -> dict[str, tuple[float, float]]:
    """Median wall and CPU seconds of the three checks on the frames of one read: as written
    (ids in order, where the checks take their shortcuts) and with the rows shuffled (every id
    hashed: what an index whose rows another program reordered costs)."""
    with unchecked():
        index = read_index(folder, geometry=False)
    path = folder / "index.gpkg"
    frames = {"as written": (index.locations, index.tiles),
              "rows shuffled": (index.locations.sample(frac=1.0, random_state=0),
                                index.tiles.sample(frac=1.0, random_state=1))}
    seconds = {}
    for name, (locations, tiles) in frames.items():
        timings = []
        for _ in range(repeat):
            with stopwatch() as timing:
                check_tiles(tiles, check_locations(locations, path), path)
                check_neighbours(index.neighbours, path)
            timings.append(timing)
        seconds[name] = (median([t.wall_s for t in timings]), median([t.cpu_s for t in timings]))
    return seconds


def _scan(connection: sqlite3.Connection, layer: str, columns: list[str], form: str) -> None:
    if form == "typeof":
        where = " OR ".join(f"typeof({c}) NOT IN ('real', 'integer', 'null')" for c in columns)
    else:
        where = " OR ".join(f"{c} >= ''" for c in columns)
    connection.execute(f"SELECT rowid FROM {layer} WHERE {where} LIMIT 1").fetchall()


def sqlite_scans(folder: Path, k: int, repeat: int) -> dict[str, tuple[float, float]]:
    """Median wall and CPU seconds of SQLite's scans of the GeoPackage's numbers: the check as
    read_index runs it on layers read from the GeoPackage, the typeof() form it replaced, and
    the scan of every distance column of neighbour_sets that the read does not make."""
    path = folder / "index.gpkg"
    connection = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
    distances = [f"distance_m_{r}" for r in range(1, k + 1)]
    scans = {
        "locations and tiles, as read_index scans them (c >= '')": lambda: [
            check_stored_numbers(path, layer, *STORED_NUMBERS[layer]) for layer in STORED_NUMBERS],
        "locations and tiles, typeof(c) NOT IN (...)": lambda: [
            _scan(connection, layer, STORED_NUMBERS[layer][0], "typeof") for layer in STORED_NUMBERS],
        f"neighbour_sets, all {k} distance columns (not made: see validate.py)": lambda: (
            check_stored_numbers(path, "neighbour_sets", distances, "location_id", "location")),
    }
    seconds = {}
    for name, scan in scans.items():
        timings = []
        for _ in range(repeat):
            with stopwatch() as timing:
                scan()
            timings.append(timing)
        seconds[name] = (median([t.wall_s for t in timings]), median([t.cpu_s for t in timings]))
    connection.close()
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--locations", type=int, default=100_000)
    parser.add_argument("--scales", type=int, default=3)
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--reads", default=",".join(READS),
                        help="reads to time, of: " + ", ".join(f"{k} ({v[1]})" for k, v in READS.items()))
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temp)")
    args = parser.parse_args()
    header = machine().header()
    with tempfile.TemporaryDirectory(dir=args.work) as work:
        folder = Path(work) / "index"
        locations, tiles = synthetic_index(args.locations, args.scales)
        write_index(folder, locations, tiles, {})
        del locations, tiles
        compute_neighbours(folder, args.k)
        copied = (folder / "index.parquet").is_dir()
        rows = []
        for name in args.reads.split(","):
            runs = {True: [], False: []}
            for round_number in range(args.repeat):
                for checked in ((True, False) if round_number % 2 == 0 else (False, True)):
                    runs[checked].append(timed_read(folder, READS[name][0], checked,
                                                    name in FROM_GPKG))
            rows.append((name, runs))
            print(name, *(f"{c}: {median([t.wall_s for t, _ in r]):.2f}" for c, r in runs.items()))
        alone = checks_alone(folder, args.repeat)
        scans = sqlite_scans(folder, args.k, args.repeat)
    write_results(args, header, copied, rows, alone, scans)


def _medians(runs: list[tuple[Timing, float]]) -> tuple[float, float, float]:
    """Median wall and CPU seconds of reads, and of the CPU seconds inside their checks."""
    return (median([t.wall_s for t, _ in runs]), median([t.cpu_s for t, _ in runs]),
            median([inside for _, inside in runs]))


def write_results(args, header: str, copied: bool, rows: list,
                  alone: dict[str, tuple[float, float]],
                  scans: dict[str, tuple[float, float]]) -> None:
    lines = [
        "# The cost of checking an index on read (issue 31)", "",
        f"`python -m benchmarks.bench_validate --locations {args.locations} --scales {args.scales} "
        f"--k {args.k} --repeat {args.repeat}`", "",
        header, "",
        f"{args.locations:,} locations, {args.locations * args.scales:,} tiles "
        f"({'with' if copied else 'without'} the Parquet copy), k = {args.k}. Medians of "
        f"{args.repeat} reads each, alternating with and without the checks, in one process; "
        "wall / CPU seconds. The checks' share is the CPU seconds spent inside them during the "
        "checked reads over the CPU seconds of the read without them; the difference of the two "
        "reads' CPU seconds holds besides what the checks' temporary arrays cost the rest of the "
        "read in page faults (this machine's memory is backed lazily) and the noise of a shared "
        "machine. The last column is the checks alone on the same frames with their rows "
        "shuffled, over the read without them. As written, the ids ascend (a grid's "
        "row-major ids, as `geotiles cut` of one epoch and up to 10 scales writes them) and each "
        "location's tiles follow one another: uniqueness is a comparison of neighbours and each "
        "location is looked up once. Rows shuffled (as another program may leave them): every "
        "id is hashed. The last read is the same index's GeoPackage read as if it had no "
        "copy (an index below 100,000 rows, or one whose copy was removed or no longer "
        "matches): its checks include SQLite's scan of the numbers of the layers read from the "
        "GeoPackage (text or a blob in a number column, which GDAL reads as 0). Every read "
        "takes neighbour_sets from the GeoPackage, whose distance columns are scanned only "
        "where a distance of exactly 0 m was read (none here).", "",
        "| read | with the checks | without | CPU difference | the checks inside the read | "
        "their share | rows shuffled: share |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    shuffled_cpu = alone["rows shuffled"][1]
    for name, runs in rows:
        (with_wall, with_cpu, inside), (bare_wall, bare_cpu, _) = (_medians(runs[True]),
                                                                  _medians(runs[False]))
        lines.append(f"| {READS[name][1]} | {with_wall:.2f} / {with_cpu:.2f} | "
                     f"{bare_wall:.2f} / {bare_cpu:.2f} | {(with_cpu - bare_cpu) / bare_cpu:+.1%} | "
                     f"{inside:.3f} | **{inside / bare_cpu:.1%}** "
                     f"| {shuffled_cpu / bare_cpu:.1%} |")
    lines += [""] + [f"The checks alone, {name}: {wall:.2f} s wall, {cpu:.2f} s CPU." for name, (wall, cpu)
                     in alone.items()]
    lines += ["", "SQLite's scans of the GeoPackage's numbers alone:", ""]
    lines += [f"- {name}: {wall:.2f} s wall, {cpu:.2f} s CPU" for name, (wall, cpu) in scans.items()]
    lines += [""]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
