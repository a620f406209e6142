"""What checking an index on read costs (issue 31): `read_index` with and without its checks
(:mod:`geotiles.index.validate`), in the same process and run, on a synthetic index of N
locations.

    python -m benchmarks.bench_validate --locations 1000000 [--scales 3] [--k 16] [--repeat 3]

The index is bench_index's (`geotiles cut`'s layout: a 20 m grid, ``scales`` footprints per
location, the Parquet copy that an index of this size gets) with `geotiles neighbours --k K`.
Each round reads it every way that ``--reads`` names, once with the checks and once with them
replaced by no-ops (in alternating order), and then times the checks alone on the frames of a
read; the goal is that they cost at most 5 % of `read_index`. Wall and CPU seconds of this
process are given: the machine is shared, and CPU seconds move less with its load.
"""

from __future__ import annotations

import argparse
import tempfile
from contextlib import contextmanager
from pathlib import Path

from geotiles.index import read as index_read
from geotiles.index import read_index, write_index
from geotiles.index.validate import check_locations, check_neighbours, check_tiles
from geotiles.neighbours import compute_neighbours

from .bench_index import synthetic_index
from .measure import Timing, machine, median, stopwatch

RESULTS = Path(__file__).resolve().parent / "results" / "validate.md"
# name: (read_index's options, how the table shows them)
READS = {"all": ({}, "read_index(DIR)"),
         "bare": ({"geometry": False}, "read_index(DIR, geometry=False)"),
         "bare-nonb": ({"geometry": False, "neighbours": False},
                       "read_index(DIR, geometry=False, neighbours=False)")}


CHECKS = ("check_locations", "check_tiles", "check_neighbours")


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


def timed_read(folder: Path, options: dict, checked: bool) -> tuple[Timing, float]:
    """The read's timing, and the CPU seconds spent inside the checks during it."""
    inside = [0.0]

    def timed(check):
        def run(*args, **kwargs):
            with stopwatch() as timing:
                result = check(*args, **kwargs)
            inside[0] += timing.cpu_s
            return result
        return run

    with patched_checks(timed) if checked else unchecked(), stopwatch() as timing:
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
                    runs[checked].append(timed_read(folder, READS[name][0], checked))
            rows.append((name, runs))
            print(name, *(f"{c}: {median([t.wall_s for t, _ in r]):.2f}" for c, r in runs.items()))
        alone = checks_alone(folder, args.repeat)
    write_results(args, header, copied, rows, alone)


def _medians(runs: list[tuple[Timing, float]]) -> tuple[float, float, float]:
    """Median wall and CPU seconds of reads, and of the CPU seconds inside their checks."""
    return (median([t.wall_s for t, _ in runs]), median([t.cpu_s for t, _ in runs]),
            median([inside for _, inside in runs]))


def write_results(args, header: str, copied: bool, rows: list,
                  alone: dict[str, tuple[float, float]]) -> None:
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
        "id is hashed.", "",
        "| read | with the checks | without | CPU difference | the checks inside the read | "
        "their share | rows shuffled: share |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    shuffled_cpu = alone["rows shuffled"][1]
    for name, runs in rows:
        (with_wall, with_cpu, inside), (bare_wall, bare_cpu, _) = (_medians(runs[True]),
                                                                  _medians(runs[False]))
        lines.append(f"| `{READS[name][1]}` | {with_wall:.2f} / {with_cpu:.2f} | "
                     f"{bare_wall:.2f} / {bare_cpu:.2f} | {(with_cpu - bare_cpu) / bare_cpu:+.1%} | "
                     f"{inside:.3f} | **{inside / bare_cpu:.1%}** "
                     f"| {shuffled_cpu / bare_cpu:.1%} |")
    lines += [""] + [f"The checks alone, {name}: {wall:.2f} s wall, {cpu:.2f} s CPU." for name, (wall, cpu)
                     in alone.items()] + [""]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
