"""What a gallery read back must hold, and what ties it to the model and the index it was built
from (:mod:`g2cl.search.gallery` writes and reads the folder).

**Types.** Every field of ``gallery.json`` is checked for its type and range, every column of
``tiles.csv`` for its values, before anything uses them: an edit is one :class:`InputError`
naming the file and the field. The data files hashed are only the gallery's own (a ``sha256``
entry naming another path is refused, never opened).

**Integrity.** The sha256 of each data file in ``gallery.json`` catches damage, not forgery:
whoever can rewrite a file of the folder can rewrite its recorded hash too. So a gallery is
also bound to things outside its folder:

- *the model*: its card names the checkpoint by sha256, which a torch engine computes from
  the file it loads (an ONNX export states it in its metadata); ``model_sha256`` is the sha256
  of the file that embedded the gallery, and an ONNX export used in its place must be that
  same file (another export of the checkpoint: build the gallery with it);
- *the index*: ``index_digest`` is :func:`geotiles.index.rows_digest` of the gallery's tiles as
  the index held them (ids, location, centre, scale, epoch, image path), in the order they were
  embedded. A gallery used with an index is refused where the index's rows of the tile ids of
  ``tiles.csv``, taken in ``tiles.csv``'s order, have another digest: an index that was cut
  again, or edited, since the gallery was built, or a ``tiles.csv`` whose rows were moved or
  swapped (named as such where the index still holds the tiles as they were embedded:
  :func:`check_embedded_order`). And ``tiles.csv``'s own columns (location, lon/lat, scale,
  epoch; not the footprints) must be the index's for the same tile (:func:`check_saved_rows`),
  since the digest covers only the index's rows;
- *the embeddings themselves*: where the tiles' images are at hand, :data:`VERIFIED_ROWS` rows
  drawn at random at each use are embedded again by the model in use and must match the stored
  rows (cosine at least :data:`MIN_COSINE`: float16 storage gave 0.9999999, bf16 autocast
  against float32 0.9997, onnxruntime against torch agrees to 1e-5; another model's
  embeddings of the same tiles gave 0.30). Embeddings of another model, or edited, then fail
  whatever the folder's files say. The images are those of the index the caller gives, or
  else of the index recorded at build time where it is still there and still holds the
  gallery's tiles as they were (their digest matches).

The same checks of ``tiles.csv`` are made without ``--index`` where the index recorded at
build time is still there and holds the gallery's tiles as they were.

What this does not catch:

- where no index is at hand (a gallery carried alone to a flight computer, or one whose
  recorded ``index`` or ``index_digest`` a forger rewrote too), nothing outside the folder says
  what the embeddings or the tiles should be: a gallery whose embeddings were replaced, with
  ``gallery.json`` rewritten to match, is accepted as long as it names the model in use, and
  ``tiles.csv``'s positions, which a search without an index reports, are checked for their
  types and ranges only (rows of it swapped, with the sha256 rewritten, are accepted there).
  ``--index`` makes the check certain for any whole-file swap and for any edit of ``tiles.csv``
  but of its footprints;
- rows of ``embeddings.npy`` moved or swapped among themselves, or a few of them replaced
  (with the sha256 rewritten), even with ``--index``: only :data:`VERIFIED_ROWS` rows drawn at
  random are embedded again at each use, so two swapped rows of a gallery of G tiles are seen
  in about ``2 * VERIFIED_ROWS / G`` of its uses (a forgery of a share of the rows with
  probability ``1 - (1 - share) ** VERIFIED_ROWS`` per use); a gallery of 100,000 tiles with
  two rows swapped is used unnoticed 9,999 times in 10,000. Nothing records a digest of each
  row's embedding apart from the file's sha256, which whoever swaps rows rewrites too.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from geotiles.errors import InputError, quoted

from ..model.checkpoint import file_sha256, is_onnx

if TYPE_CHECKING:
    from geotiles.index import Index

    from ..model.protocols import Embedder
    from .queries import SavedGallery

EMBEDDINGS, TILES, META, FAISS_FILE = "embeddings.npy", "tiles.csv", "gallery.json", "faiss.index"
TILE_COLUMNS = ("tile_id", "location_id", "lon", "lat", "scale", "epoch", "footprint_wkt")
# The index's columns a gallery depends on: its digest covers these of each gallery tile.
DIGEST_COLUMNS = ("tile_id", "location_id", "lon", "lat", "scale", "epoch", "location")
# The columns of tiles.csv that must be the index's for the same tile (its footprint_wkt is not
# compared: parsing millions of polygons to compare them would cost more than the search).
SAVED_COLUMNS = ("location_id", "lon", "lat", "scale", "epoch")
SAME_DEGREES = 1e-9  # lon/lat that differ by less (0.1 mm) are the same: CSV's decimal round trip
DTYPES = ("float16", "float32")
VERIFIED_ROWS = 4
MIN_COSINE = 0.95
HEX = set("0123456789abcdef")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_digest(value: object, digits: int) -> bool:
    return isinstance(value, str) and len(value) == digits and set(value) <= HEX


def checked_meta(meta: object, path: Path, formats: tuple[int, ...], faiss_kinds: tuple[str, ...]) -> dict:
    """``gallery.json``'s content with every field of the type and range it must have."""
    if not isinstance(meta, dict):
        raise InputError(path, f"corrupt gallery metadata (a {type(meta).__name__}, not a mapping)")
    if meta.get("format") not in formats or not _is_int(meta.get("format")):
        raise InputError(path, f"format {meta.get('format')!r}: this version reads "
                               f"{', '.join(map(str, formats))}")
    problems = [
        ("count", _is_int(meta.get("count")) and meta["count"] >= 1, "a whole number of at least 1"),
        ("dtype", meta.get("dtype") in DTYPES, f"one of {', '.join(DTYPES)}"),
        ("extent", _is_extent(meta.get("extent")), "[west, south, east, north] in degrees"),
        ("index", isinstance(meta.get("index"), str) and bool(meta["index"]), "a folder path"),
        ("model", meta.get("model") is None or isinstance(meta["model"], str), "a path or null"),
        ("splits", meta.get("splits") is None or (isinstance(meta["splits"], list) and all(
            isinstance(s, str) for s in meta["splits"])), "a list of split names or null"),
        ("selection", meta.get("selection") is None or isinstance(meta["selection"], dict),
         "a mapping or null"),
        ("model_sha256", meta.get("model_sha256") is None or _is_digest(meta["model_sha256"], 64),
         "64 hex digits or null"),
        ("index_digest", meta.get("index_digest") is None or _is_digest(meta["index_digest"], 32),
         "32 hex digits or null"),
        ("faiss", meta.get("faiss") is None or (isinstance(meta["faiss"], dict)
                                                and meta["faiss"].get("kind") in faiss_kinds),
         f"null or a mapping with a kind of {', '.join(faiss_kinds)}"),
        ("sha256", _is_sha256_map(meta.get("sha256"), bool(meta.get("faiss"))),
         f"a mapping of {EMBEDDINGS}, {TILES} (and {FAISS_FILE} with faiss) to sha256 digests"),
    ]
    for name, fine, expected in problems:
        if not fine:
            raise InputError(path, f"corrupt gallery metadata: {name} must be {expected}")
    return meta


def _is_extent(value: object) -> bool:
    if not isinstance(value, list) or len(value) != 4 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            for v in value):
        return False
    west, south, east, north = value
    return -180 <= west <= east <= 180 and -90 <= south <= north <= 90


def _is_sha256_map(value: object, with_faiss: bool) -> bool:
    names = {EMBEDDINGS, TILES} | ({FAISS_FILE} if with_faiss else set())
    return (isinstance(value, dict) and set(value) == names
            and all(_is_digest(digest, 64) for digest in value.values()))


def checked_tiles(tiles: pd.DataFrame, count: int, path: Path) -> pd.DataFrame:
    """``tiles.csv`` as read (text columns as text): ``count`` rows of :data:`TILE_COLUMNS`,
    ids present and unique, centres finite lon/lat, scales numbers or empty."""
    if list(tiles.columns) != list(TILE_COLUMNS) or len(tiles) != count:
        raise InputError(path, f"expected {count} rows of {', '.join(TILE_COLUMNS)}")
    for column in ("tile_id", "location_id"):
        empty = tiles[column] == ""
        if empty.any():
            raise InputError(path, f"{column}: empty in row {int(np.flatnonzero(empty)[0]) + 1}")
    if not pd.Index(tiles["tile_id"]).is_unique:
        raise InputError(path, f"tile_id: {tiles['tile_id'][tiles['tile_id'].duplicated()].iloc[0][:40]!r} "
                               "appears more than once")
    for column, limit in (("lon", 180), ("lat", 90), ("scale", None)):
        values = pd.to_numeric(tiles[column], errors="coerce").to_numpy(dtype=np.float64)
        bad = (np.isnan(values) & (tiles[column].astype(str) != "nan").to_numpy()
               if limit is None else ~(np.abs(values) <= limit))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(path, f"{column}: {str(tiles[column].iloc[row])[:40]!r} in row {row + 1} "
                                   f"is not {'a number' if limit is None else f'within ±{limit}'}")
        if not pd.api.types.is_numeric_dtype(tiles[column]):
            tiles[column] = values
    return tiles


def tiles_digest(tiles: pd.DataFrame) -> str:
    """The digest of a gallery's tiles as an index holds them (:data:`DIGEST_COLUMNS`)."""
    from geotiles.index import rows_digest

    return rows_digest(tiles, DIGEST_COLUMNS)


def model_sha256(engine: Embedder) -> str | None:
    """The sha256 of the file an engine runs (a checkpoint's is already on its card)."""
    if engine.source is None:
        return engine.card.checkpoint_sha256
    if not is_onnx(engine.source) and engine.card.checkpoint_sha256 is not None:
        return engine.card.checkpoint_sha256
    return file_sha256(engine.source)


def check_model_file(gallery: SavedGallery, engine: Embedder) -> None:
    """An ONNX file running a gallery built by an ONNX file must be that very file."""
    recorded, built_by = gallery.meta.get("model_sha256"), gallery.meta.get("model")
    if recorded is None or built_by is None or not is_onnx(built_by) or engine.source is None \
            or not is_onnx(engine.source):
        return
    running = model_sha256(engine)
    if running != recorded:
        raise InputError(gallery.folder, f"was built with the ONNX file of sha256 {recorded[:12]}..., "
                                         f"not {engine.source} ({running[:12]}...); build a "
                                         "gallery with this file")


def check_index_digest(gallery: SavedGallery, tiles: pd.DataFrame, index: Index) -> None:
    """The index's rows of the gallery's tiles (:func:`g2cl.search.queries.saved_tiles`, in
    the gallery's row order) must be those the gallery was built from, in that order. Where
    they are not, and the index still holds the gallery's tiles as they were in the order they
    were embedded (:func:`embedded_tiles`), it is ``tiles.csv`` whose rows were moved or
    replaced: that is named instead."""
    recorded = gallery.meta.get("index_digest")
    if recorded is None or tiles_digest(tiles) == recorded:
        return
    check_embedded_order(gallery, index)
    raise InputError(gallery.folder, f"its tiles have changed in {index.root} since the "
                                     "gallery was built (their digest differs): build the "
                                     "gallery again")


def embedded_tiles(gallery: SavedGallery, index: Index) -> pd.DataFrame | None:
    """The tiles of ``index`` that the gallery's build would embed now, in their order
    (:func:`g2cl.search.queries.gallery_tiles` of its recorded selection and splits), where
    their digest is the recorded one: then the index holds the gallery's tiles as they were,
    and row i of the embeddings is row i of these. Else None (the index changed)."""
    from ..model.card import Selection
    from .queries import gallery_tiles

    recorded = gallery.meta.get("index_digest")
    if recorded is None:
        return None
    try:
        selection = Selection.from_dict(gallery.meta.get("selection"))
        tiles = gallery_tiles(index, selection, splits=gallery.meta.get("splits"))
    except InputError:
        return None
    return tiles if tiles_digest(tiles) == recorded else None


def check_embedded_order(gallery: SavedGallery, index: Index) -> None:
    """Where the index holds the gallery's tiles as they were embedded (:func:`embedded_tiles`),
    ``tiles.csv`` must list them in that order: a row moved, swapped or replaced (with the
    recorded sha256 rewritten) would put another tile's position on an embedding."""
    embedded = embedded_tiles(gallery, index)
    if embedded is None:
        return
    listed = gallery.tiles["tile_id"].astype(str).to_numpy()
    moved = listed != embedded["tile_id"].astype(str).to_numpy()
    if moved.any():
        row = int(np.flatnonzero(moved)[0])
        raise InputError(gallery.folder / TILES,
                         f"row {row + 1} names tile {quoted(listed[row])}, but the embedding of "
                         f"row {row + 1} is of tile {quoted(embedded['tile_id'].iloc[row])} "
                         f"({index.root} holds the gallery's tiles as they were built): its "
                         "rows were moved or replaced since; build the gallery again")


def check_saved_rows(gallery: SavedGallery, tiles: pd.DataFrame, index: Index) -> None:
    """``tiles.csv``'s own columns (:data:`SAVED_COLUMNS`) must be the index's, row by row,
    for the same tile ids (``tiles``: :func:`g2cl.search.queries.saved_tiles`): its positions
    are what a search of the gallery alone reports, and the digest covers only the index's
    rows, so an edit of the file alone (with its sha256 rewritten) is seen here."""
    from geotiles.index import index_path

    saved = gallery.tiles
    for column in SAVED_COLUMNS:
        if column in ("lon", "lat", "scale"):
            mine = saved[column].to_numpy(dtype=np.float64, na_value=np.nan)
            theirs = tiles[column].to_numpy(dtype=np.float64, na_value=np.nan)
            same = (np.abs(mine - theirs) <= SAME_DEGREES) | (np.isnan(mine) & np.isnan(theirs))
        else:
            mine = saved[column].astype(str).to_numpy()
            theirs = tiles[column].astype(str).to_numpy()
            same = mine == theirs
        if not same.all():
            row = int(np.flatnonzero(~same)[0])
            raise InputError(gallery.folder / TILES,
                             f"row {row + 1} (tile {quoted(saved['tile_id'].iloc[row])}): "
                             f"{column} {_value(mine[row])} is not the index's "
                             f"{_value(theirs[row])} ({index_path(index.root)}): the file was "
                             "edited since the gallery was built; build the gallery again")


def _value(value: object) -> str:
    if isinstance(value, (float, np.floating)):
        return "empty" if np.isnan(value) else f"{float(value):.10g}"
    return quoted(value)


def verify_rows(gallery: SavedGallery, engine: Embedder, tiles: pd.DataFrame, index: Index) -> None:
    """Embed a few rows again from the tiles' images and compare them with the stored ones."""
    count = len(gallery.embeddings)
    rows = np.sort(np.random.default_rng().choice(count, min(VERIFIED_ROWS, count), replace=False))
    fresh = engine.embed_files([index.image_path(p) for p in tiles["location"].iloc[rows]],
                               view="satellite")
    stored = gallery.embeddings[rows].astype(np.float32)
    cosine = (fresh * stored).sum(axis=1) / np.maximum(
        np.linalg.norm(fresh, axis=1) * np.linalg.norm(stored, axis=1), 1e-12)
    worst = int(np.argmin(cosine))
    if not cosine[worst] >= MIN_COSINE:
        raise InputError(gallery.folder / EMBEDDINGS,
                         f"row {rows[worst] + 1} (tile {str(tiles['tile_id'].iloc[rows[worst]])[:40]!r}) "
                         f"is not what this model makes of the tile's image (cosine "
                         f"{cosine[worst]:.2f}): the embeddings are another model's or edited; "
                         "build the gallery again")


def recorded_index_tiles(gallery: SavedGallery) -> tuple[Index, pd.DataFrame] | None:
    """The index the gallery was built from and the gallery's tiles in it, where that index is
    still there and still holds them as they were (its digest matches); else None. Where it
    does, ``tiles.csv`` must agree with it (:func:`check_saved_rows`, and
    :func:`check_embedded_order` where its rows' digest differs): an InputError otherwise."""
    from geotiles.index import index_path, read_index

    from .queries import saved_tiles

    root = Path(gallery.meta["index"])
    if gallery.meta.get("index_digest") is None or not index_path(root).is_file():
        return None
    try:
        index = read_index(root, geometry=False, neighbours=False)
    except InputError:
        return None
    try:
        tiles = saved_tiles(index, gallery)
    except InputError:  # a tile of tiles.csv that the index lacks
        tiles = None
    if tiles is None or tiles_digest(tiles) != gallery.meta["index_digest"]:
        check_embedded_order(gallery, index)
        return None
    check_saved_rows(gallery, tiles, index)
    return index, tiles
