"""A columnar copy of an index's bulk layers beside its GeoPackage, for fast bulk reads.

``DIR/index.gpkg`` stays the file of record: QGIS and GDAL's GTI driver open it, and every tool
can do without the copy. ``DIR/index.parquet/`` holds ``locations.parquet`` and ``tiles.parquet``
(GeoParquet 1.0: WKB ``geometry`` and the ``geo`` metadata with the CRS, so
``geopandas.read_parquet`` reads them); indexes written before 2026-12-21 may also hold
``neighbour_sets.parquet`` (plain Parquet), which is read while it matches. Why:
reading a GeoPackage costs SQLite and GDAL a row-by-row decode, and its columns cannot be read
apart from its rows; Parquet reads a column of 30M values in one go (benchmarks/results/index.md).

**A copy is used only when it matches the GeoPackage.** The writers of :mod:`geotiles.index`
write the copy of a layer in the same step as the layer, under the same lock, and record in the
copy's footer two things that the GeoPackage also holds:

- the digest of the layer's content as written, which the GeoPackage's ``metadata`` records
  under :data:`COPY_KEY` (so a GeoPackage replaced by any other write of this package's does
  not match), and
- the layer's ``last_change`` in ``gpkg_contents``, which GDAL updates on every edit (so a
  GeoPackage edited in QGIS or appended to with ogr2ogr does not match either).

A reader takes each layer from its copy when both agree and from the GeoPackage otherwise, with
no error: a crash between the copy's rename and the GeoPackage's, a copy left by an older
index, or an older package that rewrote the GeoPackage without knowing of copies. Copies are
renamed into place before the GeoPackage, so the new GeoPackage never meets an older copy that
claims to match it.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import sqlite3
from collections.abc import Iterable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import shapely
from pyproj import CRS as ProjCRS

from .outputs import atomic_file, atomic_leftovers

# Metadata key of the GeoPackage: {layer: digest} of the layers that have a copy.
COPY_KEY = "parquet_copy"
STAMP = b"geotiles_stamp"  # footer key of a copy: JSON {"digest", "last_change"}
LAYERS = ("locations", "tiles", "neighbour_sets")  # layers that may have a copy (older indexes)
# Layers that writers copy now. neighbour_sets is read from the GeoPackage: its copy saved a read
# 0.9 s and cost an update 3.5 s at 1M locations (benchmarks/results/index.md). A copy an older
# index holds is still read while it matches, and removed by the next update.
COPIED = ("locations", "tiles")
GEOMETRY = "geometry"


def copy_folder(gpkg: Path) -> Path:
    """``index.gpkg`` -> ``index.parquet/``."""
    return gpkg.with_suffix(".parquet")


def copy_path(gpkg: Path, layer: str) -> Path:
    return copy_folder(gpkg) / f"{layer}.parquet"


def _geo_metadata(crs: str) -> bytes:
    """GeoParquet 1.0's ``geo`` key for one WKB column (geometry types left open: [])."""
    column = {"encoding": "WKB", "geometry_types": [], "crs": ProjCRS(crs).to_json_dict()}
    return json.dumps({"version": "1.0.0", "primary_column": GEOMETRY,
                       "columns": {GEOMETRY: column}}).encode()


def arrow_layer(frame: pd.DataFrame | pa.Table) -> pa.Table:
    """A layer as the Arrow table its copy holds: attributes as pandas converts them (with its
    metadata, so nullable integers come back as such) and the geometry, if any, as WKB."""
    if isinstance(frame, pa.Table):
        return frame
    if GEOMETRY not in frame.columns:
        return pa.Table.from_pandas(frame, preserve_index=False)
    table = pa.Table.from_pandas(pd.DataFrame(frame.drop(columns=GEOMETRY)), preserve_index=False)
    return table.append_column(GEOMETRY, pa.array(shapely.to_wkb(np.asarray(frame[GEOMETRY])),
                                                  pa.binary()))


class _Digest:
    """A digest of an Arrow table's content, fed batch by batch (a streamed write)."""

    def __init__(self):
        self._hash = hashlib.blake2b(digest_size=16)

    def update(self, batch: pa.RecordBatch | pa.Table) -> None:
        for name, column in zip(batch.schema.names, batch.columns):
            chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
            for chunk in chunks:
                self._hash.update(f"{name}:{len(chunk)}:{chunk.offset}".encode())
                for buffer in chunk.buffers():
                    if buffer is not None:
                        self._hash.update(memoryview(buffer))

    def hexdigest(self) -> str:
        return self._hash.hexdigest()


def last_changes(gpkg: Path) -> dict[str, str]:
    """``gpkg_contents.last_change`` of every layer (read-only; no GDAL needed)."""
    connection = sqlite3.connect(f"{Path(gpkg).resolve().as_uri()}?mode=ro", uri=True)
    try:
        return dict(connection.execute("SELECT table_name, last_change FROM gpkg_contents"))
    finally:
        connection.close()


def write_copy(batches: Iterable[pa.RecordBatch] | pa.Table, last_change: str, crs: str,
               into: Path) -> str:
    """Write a layer's copy to the file ``into`` (the caller renames it into place);
    returns the content digest that the GeoPackage's metadata must record. ``batches``: the
    layer as one Arrow table or a stream of record batches (which is never held whole)."""
    if isinstance(batches, pa.Table):
        batches = batches.to_batches() or [pa.RecordBatch.from_pylist([], batches.schema)]
    batches = iter(batches)
    first = next(batches)
    schema = first.schema
    if GEOMETRY in schema.names:
        schema = schema.with_metadata({**(schema.metadata or {}), b"geo": _geo_metadata(crs)})
    digest = _Digest()
    with pq.ParquetWriter(into, schema, compression="zstd") as writer:
        for batch in itertools.chain([first], batches):
            digest.update(batch)
            writer.write_batch(batch.replace_schema_metadata(schema.metadata))
        writer.add_key_value_metadata(
            {STAMP: json.dumps({"digest": digest.hexdigest(), "last_change": last_change})})
    return digest.hexdigest()


class StagedCopies:
    """The copies one index write makes, each in a temporary file beside its place."""

    def __init__(self, gpkg: Path, crs: str, stack: ExitStack):
        self.gpkg, self.crs, self._stack = Path(gpkg), crs, stack
        self.digests: dict[str, str] = {}

    def add(self, written_gpkg: Path, layer: str, batches: Iterable[pa.RecordBatch] | pa.Table) -> None:
        """Copy ``layer`` of ``written_gpkg`` (the temporary GeoPackage, already holding it)."""
        copy_folder(self.gpkg).mkdir(exist_ok=True)
        temporary = self._stack.enter_context(atomic_file(copy_path(self.gpkg, layer)))
        self.digests[layer] = write_copy(batches, last_changes(written_gpkg)[layer], self.crs,
                                         temporary)


@contextmanager
def staged_copies(gpkg: Path, crs: str) -> Iterator[StagedCopies]:
    """Copies renamed into place on leaving without an error, removed otherwise. Entered
    inside the GeoPackage's own ``atomic_file``, so the copies are in place before it."""
    with ExitStack() as stack:
        yield StagedCopies(gpkg, crs, stack)


def remove_stale(gpkg: Path, kept: dict[str, str]) -> None:
    """Delete the copies of layers not in ``kept``, and the temporary files of interrupted
    writes (called once the GeoPackage is in place, under the writers' lock)."""
    folder = copy_folder(gpkg)
    for layer in LAYERS:
        if layer not in kept:
            copy_path(gpkg, layer).unlink(missing_ok=True)
        for leftover in atomic_leftovers(copy_path(gpkg, layer)):
            leftover.unlink(missing_ok=True)
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()


def matching_copies(gpkg: Path, recorded: dict[str, str]) -> dict[str, str]:
    """The layers of ``recorded`` ({layer: digest}, from the GeoPackage's metadata) whose copy
    exists and matches the GeoPackage: same digest, same ``last_change``."""
    if not recorded:
        return {}
    try:
        changes = last_changes(gpkg)
    except sqlite3.Error:
        return {}
    matching = {}
    for layer, digest in recorded.items():
        path = copy_path(gpkg, layer)
        try:
            stamp = json.loads(pq.read_metadata(path).metadata[STAMP])
        except (OSError, KeyError, ValueError, TypeError, pa.ArrowException):
            continue
        if stamp == {"digest": digest, "last_change": changes.get(layer)}:
            matching[layer] = digest
    return matching


def read_copy(gpkg: Path, layer: str, geometry: bool) -> pd.DataFrame | pa.Table:
    """A layer from its copy, as pyogrio gives it from the GeoPackage: a DataFrame with a
    shapely ``geometry`` column (or none), or for ``neighbour_sets`` the Arrow table."""
    path = copy_path(gpkg, layer)
    if layer == "neighbour_sets":
        return pq.read_table(path)
    names = pq.read_schema(path).names
    table = pq.read_table(path, columns=[n for n in names if geometry or n != GEOMETRY])
    if GEOMETRY not in table.column_names:
        return table.to_pandas()
    frame = table.drop([GEOMETRY]).to_pandas()
    frame[GEOMETRY] = shapely.from_wkb(table[GEOMETRY].to_numpy(zero_copy_only=False))
    return frame

