"""`geotiles merge`: one index of several regions, for training one model on all of them.

Each region's locations, tiles and neighbour sets are kept as its own dataset made them, with
ids made unique by the region's name (``banepa:r0001c0000``). A neighbour set never crosses
regions: it is the region's own, computed by haversine distance inside it, so the geographic
loss never pulls together two places of different regions, however close their ids. Epoch
labels take the region's name too, and with them the rasters the index records, so that
registration against the map still finds each tile's raster. Images are not copied: tiles
point into the source datasets, recorded as the index's image folders (as a DenseUAV import
does), so moving or deleting a source breaks the merged index, and says so by name.

What one training cannot mix is refused, naming both datasets: a DenseUAV import (whose
``scale`` is a footprint in metres, and whose settings select epochs by their DenseUAV labels)
beside ``geotiles cut`` datasets (``scale`` is a scale number), datasets of different
neighbour-set sizes (the loss takes one k), or two regions of one name. Tile sizes in pixels
and ground footprints may differ: the encoder sees every image at its own input size.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import geopandas as gpd
import pandas as pd

from .errors import InputError
from .index import IMAGE_ROOTS, read_index, write_index
from .index.schema import CRS, Index, index_path
from .outputs import staged_folder

COMMAND = "geotiles merge"
# Metadata key of a merged index: its regions, in order, and what each was made from.
REGIONS = "regions"
SEPARATOR = ":"
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclass
class MergeReport:
    path: Path
    regions: list[dict]


def region_names(sources: Sequence[str | os.PathLike], names: Sequence[str] | None) -> list[str]:
    """The region name of each source: as given, else its folder's name (the dataset folder,
    or the folder above a ``data`` folder, as a pipeline run lays it out)."""
    if names is None:
        names = []
        for source in sources:
            folder = Path(source).resolve()
            folder = folder.parent if folder.suffix == ".gpkg" else folder
            names.append(folder.parent.name if folder.name == "data" else folder.name)
    if len(names) != len(sources):
        raise InputError(None, f"{len(names)} region names for {len(sources)} datasets")
    for name in names:
        if not NAME_PATTERN.match(name):
            raise InputError(None, f"region name {name!r} must be letters, digits, '_', '.' or '-'")
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise InputError(None, f"two datasets would both be the region {repeated[0]!r}: name "
                               "them apart with --names")
    return list(names)


def _kind(index: Index) -> str:
    return str(index.meta.get("made_by") or index.meta.get("source") or "another tool")


def _neighbour_k(index: Index) -> int:
    if index.neighbours is None or index.neighbours.empty:
        raise InputError(index_path(index.root), "has no neighbours (run `geotiles neighbours` "
                                                 "first): a merged region keeps its own")
    return int(index.neighbours["rank"].max())


def check_compatible(indexes: Sequence[Index]) -> int:
    """The neighbour-set size all ``indexes`` share; an InputError naming the first two that
    one training cannot mix."""
    first = indexes[0]
    for index in indexes:
        if index.meta.get("source") == "DenseUAV":
            raise InputError(index_path(index.root), "is a DenseUAV import: its scales are "
                                                     "footprints and its settings pick epochs by "
                                                     "label, so it trains on its own")
    k = _neighbour_k(first)
    for index in indexes[1:]:
        if _kind(index) != _kind(first):
            raise InputError(index_path(index.root), f"was made by {_kind(index)}, "
                                                     f"{index_path(first.root)} by {_kind(first)}: "
                                                     "their scales mean different things")
        if _neighbour_k(index) != k:
            raise InputError(index_path(index.root), f"has {_neighbour_k(index)} neighbours per "
                                                     f"location, {index_path(first.root)} has {k}: "
                                                     "rerun `geotiles neighbours --k` on one")
    return k


def _named(values: pd.Series, region: str) -> pd.Series:
    return region + SEPARATOR + values.astype(str)


def _region_layers(index: Index, region: str) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    locations = index.locations.copy()
    locations["location_id"] = _named(locations["location_id"], region)
    tiles = index.tiles.copy()
    for column in ("tile_id", "location_id"):
        tiles[column] = _named(tiles[column], region)
    tiles["epoch"] = tiles["epoch"].where(tiles["epoch"] == "", _named(tiles["epoch"], region))
    sequence = tiles["sequence_id"].fillna("")
    tiles["sequence_id"] = sequence.where(sequence == "", _named(sequence, region))
    tiles["location"] = [os.fspath(index.image_path(p)) for p in tiles["location"]]
    neighbours = index.neighbours.copy()
    for column in ("location_id", "neighbour_id"):
        neighbours[column] = _named(neighbours[column], region)
    return locations, tiles, neighbours


def _region_meta(index: Index, region: str) -> tuple[dict, list[dict]]:
    """What the merged index says of a region, and its rasters under their new epoch labels."""
    inputs = [{**entry, "epoch": region + SEPARATOR + entry["epoch"]}
              for entry in index.meta.get("inputs") or []]
    fact = {"name": region, "source": os.fspath(index.root), "made_by": _kind(index),
            "locations": len(index.locations), "tiles": len(index.tiles),
            "options": index.meta.get("options")}
    return fact, inputs


def merge_indexes(sources: Sequence[str | os.PathLike], out: str | os.PathLike, *,
                  names: Sequence[str] | None = None, overwrite: bool = False) -> MergeReport:
    """Merge the datasets ``sources`` (folders or their index.gpkg) into one index in ``out``
    (module docstring); written whole or not at all."""
    if len(sources) < 2:
        raise InputError(None, "give at least two datasets to merge")
    regions = region_names(sources, names)
    indexes = [read_index(source) for source in sources]
    check_compatible(indexes)
    layers, facts, inputs, roots = [], [], [], []
    for index, region in zip(indexes, regions):
        layers.append(_region_layers(index, region))
        fact, region_inputs = _region_meta(index, region)
        facts.append(fact)
        inputs += region_inputs
        roots += [os.fspath(index.root), *index.meta.get(IMAGE_ROOTS, [])]
    locations, tiles, neighbours = (pd.concat(part, ignore_index=True) for part in zip(*layers))
    meta = {"made_by": facts[0]["made_by"], "merged_by": COMMAND, REGIONS: facts,
            IMAGE_ROOTS: list(dict.fromkeys(roots)), "inputs": inputs or None}
    with staged_folder(out, COMMAND, [index.root for index in indexes],
                       overwrite=overwrite) as staging:
        path = write_index(staging, gpd.GeoDataFrame(locations, geometry="geometry", crs=CRS),
                           gpd.GeoDataFrame(tiles, geometry="geometry", crs=CRS), meta,
                           neighbours=neighbours)
    return MergeReport(Path(out) / path.name, facts)


def region_of(location_ids: pd.Series) -> pd.Series:
    """The region name of each location id of a merged index ("" where there is none)."""
    parts = location_ids.astype(str).str.split(SEPARATOR, n=1)
    return parts.map(lambda p: p[0] if len(p) == 2 else "")
