"""What a run trains and validates on: per location, its satellite tiles and UAV views."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geotiles.errors import InputError
from geotiles.index import Index, index_path
from geotiles.split import TRAIN, VAL

from ..model.card import Selection
from ..search.queries import select_tiles
from .config import TrainConfig


@dataclass
class PairTables:
    """The images of a run and, per location row of the index, which of them it has.

    ``images``: absolute paths, the row order of the cache. ``satellite_of[row]`` and
    ``uav_of[row]``: positions in ``images`` of that location's tiles (empty arrays when it has
    none). ``train_rows``: locations with both kinds, split 'train' (or all, when unsplit).
    Validation: UAV views of the 'val' locations against every satellite tile of every location.
    An index with no 'val' has no validation queries: its test views are never read in training,
    so nothing a run picks (best.pt) is picked on them.
    """

    images: list[Path]
    headings: np.ndarray  # per image, the bearing that turns it north-up; NaN: none
    image_epoch: np.ndarray  # per image, a code of its epoch (acquisition date); 0 when unknown
    satellite_of: list[np.ndarray]
    uav_of: list[np.ndarray]
    train_rows: np.ndarray
    query_images: np.ndarray
    query_rows: np.ndarray
    gallery_images: np.ndarray
    gallery_rows: np.ndarray
    lonlat: np.ndarray  # (L, 2) location centres

    @property
    def has_validation(self) -> bool:
        return len(self.query_images) > 0


def pair_tables(index: Index, config: TrainConfig) -> PairTables:
    """Which images each location has, for training and validation; InputError when the index
    leaves nothing to train on."""
    source = index_path(index.root)
    tiles = select_tiles(index, Selection.of(config))
    locations = index.locations
    row_of = {location_id: row for row, location_id in enumerate(locations["location_id"])}
    rows = tiles["location_id"].map(row_of)
    if rows.isna().any():
        orphan = tiles.loc[rows.isna(), "tile_id"].iloc[0]
        raise InputError(source, f"tile {orphan!r} names a location the index does not have")
    split = locations["split"].to_numpy()
    unsplit = not (split != "").any()
    is_train = np.ones(len(locations), bool) if unsplit else split == TRAIN
    is_query = split == VAL

    tile_rows = rows.to_numpy(dtype=np.int64)
    platform = tiles["platform"].to_numpy()
    satellite = platform == "satellite"
    # The cache holds every satellite tile (the gallery) and the UAV views that are trained on
    # or validated on; the views of buffer and test locations are never read.
    wanted = satellite | (platform == "uav") & (is_train | is_query)[tile_rows]
    images = [index.image_path(p) for p in tiles["location"].to_numpy()[wanted]]
    headings = np.where(satellite, np.nan, tiles["heading_deg"].to_numpy(np.float64))[wanted]
    if not config.north_up:
        headings[:] = np.nan
    epoch_names = tiles["epoch"].fillna("").astype(str).to_numpy()[wanted]
    image_epoch = np.unique(epoch_names, return_inverse=True)[1].ravel().astype(np.int64)
    image_rows = tile_rows[wanted]
    image_is_satellite = satellite[wanted]
    satellite_of = _group(np.flatnonzero(image_is_satellite), image_rows, len(locations))
    uav_of = _group(np.flatnonzero(~image_is_satellite), image_rows, len(locations))

    has_both = np.array([len(s) > 0 and len(u) > 0 for s, u in zip(satellite_of, uav_of)])
    train_rows = np.flatnonzero(is_train & has_both)
    if len(train_rows) == 0:
        raise InputError(source, "no training location has both a satellite tile and a UAV view "
                                 "(after the setting, scale and altitude filters)")
    query_images = np.flatnonzero(~image_is_satellite & is_query[image_rows])
    gallery_images = np.flatnonzero(image_is_satellite)
    return PairTables(
        images=images,
        headings=headings,
        image_epoch=image_epoch,
        satellite_of=satellite_of,
        uav_of=uav_of,
        train_rows=train_rows,
        query_images=query_images,
        query_rows=image_rows[query_images],
        gallery_images=gallery_images,
        gallery_rows=image_rows[gallery_images],
        lonlat=locations[["lon", "lat"]].to_numpy(dtype=np.float64),
    )


def _group(members: np.ndarray, member_rows: np.ndarray, count: int) -> list[np.ndarray]:
    """For each of ``count`` location rows, the members (ascending) that belong to it."""
    order = np.argsort(member_rows[members], kind="stable")
    sorted_members = members[order]
    bounds = np.searchsorted(member_rows[sorted_members], np.arange(count + 1))
    return [sorted_members[bounds[row]:bounds[row + 1]] for row in range(count)]
