"""Train/test splits by spatial blocks with a buffer, so dense neighbours do not leak across.

Locations sampled metres apart see almost the same ground: a random split would put near copies
of training images in the test set. Here whole square blocks go to test, and every other location
whose centre lies within the buffer distance of a test location's centre is set aside as 'buffer':
neither trained on nor used as a query (it may still serve as a gallery distractor).

With a validation fraction, further blocks of what would be training ground become 'val': the
queries that pick a checkpoint and stop training early, so that model selection never looks at
a test view. They are carved after the test blocks (the test split is the same with or without
them), and the buffer keeps them apart from test and from train alike.

Whether footprints still overlap depends on their size, so the split measures the overlap that
remains between test and training footprints (the union of each location's tile footprints) and
says which buffer would leave none: two footprints cannot meet when their centres are farther
apart than the sum of their radii (centre to farthest corner).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass

import geopandas as gpd
import numpy as np
import shapely
from pyproj import CRS
from scipy.spatial import cKDTree

from .errors import InputError
from .index import index_path, read_index, update_index
from .outputs import OutputExists, holds_lock

TRAIN, TEST, BUFFER, VAL = "train", "test", "buffer", "val"
BLOCKS_ALONG_LONGEST_SIDE = 5
# Footprints that merely touch share slivers of rounding error, not ground.
OVERLAP_TOLERANCE_M2 = 1e-6


@dataclass
class SplitReport:
    test_fraction: float  # achieved share of all locations in test
    block_m: float
    buffer_m: float
    seed: int
    train: int
    test: int
    buffer: int
    overlap_pairs: int  # (test, train) location pairs whose footprints share area
    overlap_area_m2: float  # test footprint area also covered by training footprints
    overlap_share: float  # that area over the whole test footprint area
    buffer_for_no_overlap_m: float
    val: int = 0
    val_fraction: float = 0.0  # achieved share of all locations in val


def location_footprints(locations: gpd.GeoDataFrame, tiles: gpd.GeoDataFrame, crs: CRS) -> np.ndarray:
    """Each location's ground footprint in ``crs``: the union of its tiles, else its centre."""
    projected = tiles[tiles.geometry.notna()].to_crs(crs)
    unions = projected.geometry.groupby(projected["location_id"].to_numpy()).agg(
        lambda shapes: shapely.union_all(np.asarray(shapes))
    )
    centres = locations.to_crs(crs).geometry
    return np.array(
        [unions.get(i, centre) for i, centre in zip(locations["location_id"], centres)],
        dtype=object,
    )


def _block_of(xy: np.ndarray, block_m: float) -> np.ndarray:
    cells = np.floor((xy - xy.min(axis=0)) / block_m).astype(np.int64)
    return np.unique(cells, axis=0, return_inverse=True)[1].ravel()


def _choose_test_blocks(xy: np.ndarray, block_m: float, test_fraction: float, seed: int):
    """Boolean test mask: a seeded random set of blocks whose size is closest to the fraction."""
    block_of = _block_of(xy, block_m)
    if block_of.max() < 1:
        raise InputError(
            None, f"all locations fall in one {block_m:g} m block: use a smaller {{block_m}}",
            arguments={"block_m": "block_m"})
    return _take_blocks(block_of, np.ones(len(xy), bool), test_fraction * len(xy),
                        np.random.default_rng(seed), keep_one_out=True)


def _take_blocks(block_of: np.ndarray, eligible: np.ndarray, wanted: float,
                 rng: np.random.Generator, keep_one_out: bool) -> np.ndarray:
    """Mask of the eligible locations of a seeded random run of blocks whose count of eligible
    locations is closest to ``wanted`` (at least one block; with ``keep_one_out`` never all, so
    none when there is only one)."""
    counts = np.bincount(block_of[eligible], minlength=block_of.max() + 1)
    blocks = np.flatnonzero(counts)
    order = blocks[rng.permutation(len(blocks))]
    cumulative = np.cumsum(counts[order])
    if keep_one_out:
        cumulative = cumulative[:-1]
    if len(cumulative) == 0:  # one block, which must stay out
        return np.zeros(len(block_of), bool)
    taken = int(np.argmin(np.abs(cumulative - wanted))) + 1
    return eligible & np.isin(block_of, order[:taken])


def _check_shares(test_fraction: float, val_fraction: float, buffer_m: float) -> None:
    if not 0 < test_fraction < 1:
        raise InputError(None, f"the test fraction must lie between 0 and 1, not {test_fraction}")
    if not 0 <= val_fraction < 1 - test_fraction:
        raise InputError(None, f"the validation fraction must lie in [0, {1 - test_fraction:g}) "
                               f"beside a test fraction of {test_fraction:g}, not {val_fraction}")
    if buffer_m < 0:
        raise InputError(None, f"the buffer must not be negative ({buffer_m} m)")


def _carve_validation(labels: np.ndarray, xy: np.ndarray, block_m: float, buffer_m: float,
                      val_fraction: float, seed: int) -> None:
    """Turn blocks of the training locations of ``labels`` into 'val', and the training
    locations within the buffer of them into 'buffer' (in place)."""
    is_val = _take_blocks(_block_of(xy, block_m), labels == TRAIN, val_fraction * len(xy),
                          np.random.default_rng([seed, 1]), keep_one_out=True)
    labels[is_val] = VAL
    if is_val.any():
        training = labels == TRAIN
        near_val = cKDTree(xy[is_val]).query(xy[training])[0] < buffer_m
        labels[np.flatnonzero(training)[near_val]] = BUFFER
    if not is_val.any() or not (labels == TRAIN).any():
        raise InputError(
            None,
            f"the region is too small for validation blocks beside {block_m:g} m test "
            f"blocks and a {buffer_m:g} m buffer: no {'validation' if not is_val.any() else 'training'}"
            " location is left; use a smaller buffer or no validation fraction")


def _report(labels: np.ndarray, is_test: np.ndarray, centres, footprints: np.ndarray,
            block_m: float, buffer_m: float, seed: int) -> SplitReport:
    """The split's counts, and the overlap left between test and training footprints."""
    test_prints, train_prints = footprints[labels == TEST], footprints[labels == TRAIN]
    test_index, train_index = shapely.STRtree(train_prints).query(test_prints, "intersects")
    shared = shapely.area(shapely.intersection(test_prints[test_index], train_prints[train_index]))
    test_union = shapely.union_all(test_prints)
    overlap = shapely.intersection(test_union, shapely.union_all(train_prints)).area
    radius = shapely.hausdorff_distance(np.asarray(centres), footprints)
    return SplitReport(
        test_fraction=float(is_test.mean()),
        block_m=float(block_m),
        buffer_m=float(buffer_m),
        seed=int(seed),
        train=int((labels == TRAIN).sum()),
        test=int((labels == TEST).sum()),
        buffer=int((labels == BUFFER).sum()),
        overlap_pairs=int((shared > OVERLAP_TOLERANCE_M2).sum()),
        overlap_area_m2=float(overlap),
        overlap_share=float(overlap / test_union.area) if test_union.area > 0 else 0.0,
        buffer_for_no_overlap_m=float(2 * radius.max()),
        val=int((labels == VAL).sum()),
        val_fraction=float((labels == VAL).mean()),
    )


def assign_split(
    locations: gpd.GeoDataFrame,
    tiles: gpd.GeoDataFrame,
    *,
    test_fraction: float,
    buffer_m: float,
    seed: int = 0,
    block_m: float | None = None,
    val_fraction: float = 0.0,
) -> tuple[np.ndarray, SplitReport]:
    """Split labels ('train' / 'test' / 'buffer', and 'val' with a ``val_fraction``) in the
    order of ``locations``, and a report.

    ``block_m`` defaults to a fifth of the longest side of the locations' extent, but no less
    than the buffer: a buffer wider than the blocks would swallow the blocks around each test one.
    Validation blocks are drawn among the locations that are at least the buffer away from test
    (with a generator of its own, so the test blocks do not change); training locations within
    the buffer of a validation location go to 'buffer' too.
    """
    _check_shares(test_fraction, val_fraction, buffer_m)
    crs = locations.estimate_utm_crs()
    centres = locations.to_crs(crs).geometry
    xy = np.column_stack([centres.x, centres.y])
    if block_m is None:
        block_m = max(float(np.ptp(xy, axis=0).max()) / BLOCKS_ALONG_LONGEST_SIDE, buffer_m) or 1.0
    is_test = _choose_test_blocks(xy, block_m, test_fraction, seed)

    gap = cKDTree(xy[is_test]).query(xy[~is_test])[0]
    labels = np.full(len(xy), TEST, dtype=object)
    labels[~is_test] = np.where(gap < buffer_m, BUFFER, TRAIN)
    if val_fraction > 0 and (labels == TRAIN).any():
        _carve_validation(labels, xy, block_m, buffer_m, val_fraction, seed)
    if not (labels == TRAIN).any():
        raise InputError(
            None,
            f"the region is too small for a {buffer_m:g} m buffer around {block_m:g} m test "
            f"blocks: no training location is left; the largest buffer that leaves one is "
            f"{gap.max():.1f} m",
        )
    footprints = location_footprints(locations, tiles, crs)
    return labels, _report(labels, is_test, centres, footprints, block_m, buffer_m, seed)


@holds_lock("directory")
def split_dataset(
    directory: str | os.PathLike,
    *,
    test_fraction: float,
    buffer_m: float,
    seed: int = 0,
    block_m: float | None = None,
    overwrite: bool = False,
    val_fraction: float = 0.0,
) -> SplitReport:
    """Assign ``locations.split`` of the index in ``directory`` and record the report in meta."""
    index = read_index(directory)
    if index.locations.empty:
        raise InputError(index_path(directory), "the index has no locations to split")
    if (index.locations["split"] != "").any() and not overwrite:
        raise OutputExists(index_path(directory), "locations already have a split")
    try:
        labels, report = assign_split(
            index.locations, index.tiles,
            test_fraction=test_fraction, buffer_m=buffer_m, seed=seed, block_m=block_m,
            val_fraction=val_fraction,
        )
    except InputError as exc:
        raise InputError(index_path(directory), exc.problem) from exc
    locations = index.locations.copy()
    locations["split"] = labels
    update_index(directory, locations=locations, meta={"split": asdict(report)})
    return report
