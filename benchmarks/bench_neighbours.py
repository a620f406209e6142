"""Time exact kNN on random global locations and check a random sample against brute force.

    .venv/bin/python -m benchmarks.bench_neighbours [--count 1000000] [--k 16]

Exits 1 if any sampled location's neighbour distances differ from the brute-force ones, or if
its ids differ where no tie makes the choice arbitrary.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from geotiles.geodesy import haversine_m
from geotiles.index import make_locations
from geotiles.neighbours import nearest_neighbours, neighbour_table

from .measure import machine, stopwatch


def sampled_mismatches(lon, lat, k, neighbour_index, distance_m, sample) -> int:
    """Brute force for each sampled point: haversine to every other point, smallest k + 1."""
    mismatches = 0
    for point in sample:
        distance = haversine_m(lon[point], lat[point], lon, lat)
        distance[point] = np.inf
        nearest = np.argpartition(distance, k)[: k + 1]
        truth = nearest[np.argsort(distance[nearest], kind="stable")][: k + 1]
        same_distances = np.allclose(distance_m[point], distance[truth[:k]], rtol=1e-12, atol=1e-9)
        # Ids are determined only where the k-th and (k+1)-th distances differ and no two
        # neighbours tie; elsewhere equal distances are all brute force can promise.
        tie_free = np.unique(distance[truth]).size == k + 1
        same_ids = not tie_free or np.array_equal(neighbour_index[point], truth[:k])
        if not (same_distances and same_ids):
            mismatches += 1
            print(f"mismatch at location {point}: {neighbour_index[point]} vs {truth[:k]}")
    return mismatches


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1_000_000, help="random locations")
    parser.add_argument("--k", type=int, default=16, help="neighbours per location")
    parser.add_argument("--sample", type=int, default=200, help="locations checked by brute force")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(machine().header())

    rng = np.random.default_rng(args.seed)
    lon = rng.uniform(-180, 180, args.count)
    lat = np.degrees(np.arcsin(rng.uniform(-1, 1, args.count)))  # uniform on the sphere

    with stopwatch() as knn:
        neighbour_index, distance_m = nearest_neighbours(lon, lat, args.k)
    print(f"nearest_neighbours: {args.count} locations, k={args.k}: {knn.wall_s:.2f} s")

    locations = make_locations(np.char.add("L", np.arange(args.count).astype(str)), lon, lat)
    with stopwatch() as tabulating:
        table = neighbour_table(locations, args.k)
    print(f"neighbour_table (kNN + {len(table)}-row table): {tabulating.wall_s:.2f} s")

    sample = rng.choice(args.count, size=min(args.sample, args.count), replace=False)
    with stopwatch() as checking:
        mismatches = sampled_mismatches(lon, lat, args.k, neighbour_index, distance_m, sample)
    print(f"brute-force check of {len(sample)} sampled locations: {mismatches} mismatches "
          f"({checking.wall_s:.2f} s)")
    return 1 if mismatches else 0


if __name__ == "__main__":
    sys.exit(main())
