"""What is searched and what searches: the gallery and the queries of an index.

The one definition that validation during training, ``g2cl evaluate``, ``localise``, ``track``
and ``gallery build`` share, so a model is judged on the tiles and views it was selected on:

- a :class:`Selection` keeps the tiles a run asked for: a DenseUAV Table 1 setting, satellite
  scales, UAV altitudes (``TrainConfig.setting``, ``.scales``, ``.altitudes``);
- the gallery is every selected satellite tile, distractor locations included (DenseUAV's
  protocol), or only those of some splits;
- the queries are the selected UAV views of the query split (all of them when the index has no
  split); frames of simulated flights are left out, since they are judged as sequences.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import TYPE_CHECKING, Protocol

import geopandas as gpd
import numpy as np
import pandas as pd

from geotiles.denseuav import select_setting
from geotiles.errors import InputError
from geotiles.index import Index, index_path, reported_heading

from ..model.card import ModelCard, Selection

if TYPE_CHECKING:
    from pathlib import Path

    import faiss

    from ..model.protocols import Embedder

QUERY_SPLIT = "test"


class SavedGallery(Protocol):
    """A saved gallery read back (:class:`g2cl.search.gallery.Gallery`, whose module imports the
    map's and so this one): what :func:`saved_tiles` and :class:`g2cl.search.map.SearchMap` use."""

    folder: Path
    meta: dict
    card: ModelCard
    tiles: pd.DataFrame
    embeddings: np.ndarray
    faiss_index: faiss.Index | None

    def extent(self) -> tuple[float, float, float, float]: ...

    def check_engine(self, engine: Embedder) -> None: ...

    def check_index(self, index: Index) -> None: ...


def select_tiles(index: Index, selection: Selection | None = None) -> gpd.GeoDataFrame:
    """The tiles of ``index`` that ``selection`` keeps (UAV views are not touched by the setting
    or the scales, satellite tiles not by the altitudes)."""
    selection = selection or Selection()
    tiles = index.tiles
    if selection.setting is not None:
        try:
            tiles = select_setting(tiles, selection.setting)
        except InputError as exc:
            raise InputError(index_path(index.root), exc.problem) from None
    satellite = tiles["platform"] == "satellite"
    if selection.scales is not None:
        keep = ~satellite | tiles["scale"].isin(list(selection.scales)).fillna(False).astype(bool)
        tiles = tiles[keep]
        satellite = tiles["platform"] == "satellite"
    if selection.altitudes is not None:
        close = np.isclose(tiles["altitude_m"].to_numpy(dtype=float)[:, None],
                           np.asarray(selection.altitudes, dtype=float)[None, :]).any(axis=1)
        tiles = tiles[satellite.to_numpy() | close]
    return tiles


def gallery_tiles(index: Index, selection: Selection | None = None, *,
                  splits: Collection[str] | None = None) -> gpd.GeoDataFrame:
    """The satellite tiles that make the gallery, with each tile's centre filled in.

    ``splits`` keeps only locations of those splits; without it every selected satellite tile
    is kept, distractors included.
    """
    tiles = select_tiles(index, selection)
    gallery = tiles[tiles["platform"] == "satellite"]
    if splits:
        in_splits = index.locations.loc[index.locations["split"].isin(list(splits)), "location_id"]
        gallery = gallery[gallery["location_id"].isin(in_splits)]
    if gallery.empty:
        chosen = f" of split(s) {', '.join(splits)}" if splits else ""
        raise InputError(index_path(index.root), f"no satellite tiles{chosen} to search")
    return with_centres(gallery, index).reset_index(drop=True)


def saved_tiles(index: Index, saved_gallery: SavedGallery) -> gpd.GeoDataFrame:
    """The index's tiles of a saved gallery (:mod:`g2cl.search.gallery`), in its row order, as
    :func:`gallery_tiles` gives them."""
    satellite = index.satellite()
    position = pd.Series(np.arange(len(satellite)), index=satellite["tile_id"].to_numpy())
    wanted = saved_gallery.tiles["tile_id"]
    missing = ~wanted.isin(position.index)
    if missing.any():
        raise InputError(saved_gallery.folder, f"tile {wanted[missing].iloc[0]!r} is not a "
                                               f"satellite tile of {index_path(index.root)}")
    rows = satellite.iloc[position[wanted].to_numpy()]
    return with_centres(rows, index).reset_index(drop=True)


def query_views(index: Index, split: str = QUERY_SPLIT,
                selection: Selection | None = None) -> tuple[pd.DataFrame, str | None]:
    """The selected UAV views of the locations of ``split``, or of all locations when none has a
    split.

    Returns ``(queries, split used or None)``. ``queries`` has ``query_id`` (the view's
    tile_id), ``location_id``, ``lon``/``lat`` (the view's own centre: for a real photo its GPS
    position, which lies off its location's centre), ``altitude_m``, ``heading_deg`` and
    ``image``. The frames of simulated flights (`geotiles fly`) are left out: adding a flight
    must not change an index's retrieval metrics.
    """
    tiles = select_tiles(index, selection)
    uav = tiles[(tiles["platform"] == "uav") & (tiles["sequence_id"] == "")]
    has_split = (index.locations["split"] != "").any()
    if has_split:
        in_split = index.locations.loc[index.locations["split"] == split, "location_id"]
        uav = uav[uav["location_id"].isin(in_split)]
    if uav.empty:
        where = f" of split {split!r}" if has_split else ""
        raise InputError(index_path(index.root), f"no UAV views{where} to use as queries")
    uav = with_centres(uav, index)
    queries = pd.DataFrame({
        "query_id": uav["tile_id"].to_numpy(),
        "location_id": uav["location_id"].to_numpy(),
        "lon": uav["lon"].to_numpy(np.float64),
        "lat": uav["lat"].to_numpy(np.float64),
        "altitude_m": uav["altitude_m"].to_numpy(np.float64),
        "heading_deg": reported_heading(uav),  # the prior, as its metadata reports it
        "image": uav["location"].to_numpy(),
    })
    if "off_map" in uav.columns and uav["off_map"].fillna(False).astype(bool).any():
        # Photos over ground the map does not cover (geotiles.photos): counted apart.
        queries["off_map"] = uav["off_map"].fillna(False).astype(bool).to_numpy()
    return queries, (split if has_split else None)


def with_centres(tiles: gpd.GeoDataFrame, index: Index) -> gpd.GeoDataFrame:
    """Tiles whose missing lon/lat (older indexes) are their location's centre."""
    centres = index.locations.set_index("location_id")[["lon", "lat"]]
    unknown = ~tiles["location_id"].isin(centres.index)
    if unknown.any():
        raise InputError(index_path(index.root), f"tile {tiles.loc[unknown, 'tile_id'].iloc[0]!r} "
                         f"names location {tiles.loc[unknown, 'location_id'].iloc[0]!r}, which "
                         "is not in the locations layer")
    tiles = tiles.copy()
    for axis in ("lon", "lat"):
        tiles[axis] = tiles[axis].fillna(tiles["location_id"].map(centres[axis]))
    return tiles
