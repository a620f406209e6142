"""The dataset index: one GeoPackage per dataset directory, the only contract between tools.

Layers (all geometries in WGS84, EPSG:4326):
- ``locations``: points; ``location_id`` (str), ``lon``, ``lat``, ``split`` ('' until assigned).
- ``tiles``: footprint polygons; ``tile_id``, ``location_id``, ``platform`` ('satellite'|'uav'),
  ``scale``, ``epoch``, ``altitude_m``, ``heading_deg``, ``gsd_m``, ``lon``/``lat`` (the image
  centre, which for a jittered or real UAV view differs from the location centre),
  ``nodata_fraction``, ``location`` (image path relative to the directory: GDAL's GTI name) and,
  for the frames of a flight, ``sequence_id``, ``frame`` (0, 1, ... in flight order) and
  ``time_s`` (seconds since the flight's first frame); '' / null for every other tile, and
  filled in so when an older index lacks them.
- ``neighbours``: ``location_id``, ``rank`` (1..K), ``neighbour_id``, ``distance_m``, one row per
  neighbour. Stored as ``neighbour_sets``, one row per location (``location_id``,
  ``neighbour_id_1..K``, ``distance_m_1..K``, null where a location has fewer), with
  ``neighbours`` a view of it in the long form: GDAL, geopandas and QGIS read either. SQLite's
  cost is per row, so K times fewer rows write about 5x faster (benchmarks/results/index.md).
  Indexes written before read as they are (a plain ``neighbours`` table).
- ``metadata``: table of ``key``/``value`` (JSON) pairs: how the dataset was made.

Every write goes to a temporary file that replaces the index in one rename, so a reader never
sees half an index and an interrupted command leaves the previous index intact.

An index of at least :data:`PARQUET_MIN_ROWS` locations and tiles also gets a GeoParquet copy
of ``locations`` and ``tiles`` in ``index.parquet/``, which readers use where it matches the
GeoPackage (:mod:`geotiles.index_parquet`).

The modules: :mod:`.schema` (the columns, :class:`Index`), :mod:`.read`, :mod:`.validate` (what
a read checks), :mod:`.write`, :mod:`.neighbour_layer` (the stored form of the neighbours) and
:mod:`.digest` (a digest of some rows, which galleries record); every name is importable from
here.
"""

from .digest import rows_digest
from .neighbour_layer import large_strings, neighbour_sets
from .read import read_index, read_index_meta, read_locations
from .schema import (
    CRS,
    IMAGE_ROOTS,
    INDEX_FILE,
    LOCATION_COLUMNS,
    NEIGHBOUR_COLUMNS,
    NEIGHBOUR_SETS,
    NEIGHBOURS,
    PARQUET_MIN_ROWS,
    TILE_COLUMNS,
    Index,
    index_path,
    make_locations,
    make_tiles,
    reported_heading,
)
from .write import UNSYNCED_OPTION, update_index, with_tiles_replaced, write_index

__all__ = [
    "CRS", "IMAGE_ROOTS", "INDEX_FILE", "LOCATION_COLUMNS", "NEIGHBOUR_COLUMNS", "NEIGHBOUR_SETS",
    "NEIGHBOURS", "PARQUET_MIN_ROWS", "TILE_COLUMNS", "UNSYNCED_OPTION", "Index", "index_path",
    "large_strings", "make_locations", "make_tiles", "neighbour_sets", "read_index",
    "read_index_meta", "read_locations", "reported_heading", "rows_digest", "update_index", "with_tiles_replaced",
    "write_index",
]
