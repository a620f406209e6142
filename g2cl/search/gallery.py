"""A gallery: the map embedded once, saved with its tile metadata and, optionally, a faiss index.

Folder layout (built in a staging folder and published whole, :func:`geotiles.outputs.staged_folder`):

- ``embeddings.npy``: (G, D) float32, or float16 with ``float16`` (half the size; search
  scores them in float32, and rankings move only where two tiles' scores lie within float16's
  rounding, about 1e-3 of each other);
- ``tiles.csv``: per row of the embeddings ``tile_id, location_id, lon, lat, scale, epoch,
  footprint_wkt`` (the footprint polygon in WGS84);
- ``faiss.index`` (optional): an approximate index for galleries of millions, IVF-PQ or HNSW
  on the inner product of the unit vectors (:mod:`g2cl.search.approximate`);
- ``gallery.json``: the card of the model that embedded it (:mod:`g2cl.model.card`; with the
  checkpoint's sha256, so a gallery is refused with any other model) and where that model's
  file was, the tiles it holds (the selection and splits), the sha256 of the data files (a
  damaged file is refused), the lon/lat extent of the footprints and, with faiss, its
  parameters and the Recall@1 against exact search measured when it was built; the sha256 of
  the model file that embedded it and the digest of its tiles in the index
  (:mod:`g2cl.search.gallery_checks`: what these protect against, and what not); with
  ``calibration``, the model's calibration (:mod:`g2cl.search.calibration`), which localise
  and track with the gallery use unless given another.

A gallery is searched as a :class:`g2cl.search.map.SearchMap` (``SearchMap.from_gallery``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Collection, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.outputs import check_destination, staged_folder

from ..model.card import CARD_KEY, ModelCard, Selection
from ..model.checkpoint import file_sha256
from .approximate import (
    FAISS_CANDIDATES,
    FAISS_KINDS,
    RECALL_NOISE_NORM,
    build_faiss,
    recall_at_1,
)
from .calibration import Calibration
from .gallery_checks import (
    EMBEDDINGS,
    FAISS_FILE,
    META,
    TILE_COLUMNS,
    TILES,
    check_model_file,
    checked_meta,
    checked_tiles,
    model_sha256,
    tiles_digest,
)
from .map import SearchMap, check_same_model

if TYPE_CHECKING:  # geopandas, faiss and the index reader load only where they are needed
    import faiss
    import geopandas as gpd

    from geotiles.index import Index

    from ..model.protocols import Embedder

GALLERY_FORMAT = 2
READABLE_FORMATS = (1, 2)  # format 1 kept the card's fields at the top level of gallery.json


@dataclass
class Gallery:
    """A gallery folder read back: its metadata, the model's card, the tiles, the embeddings
    (float32 or float16, in memory) and the faiss index, if it has one."""

    folder: Path
    meta: dict
    card: ModelCard
    tiles: pd.DataFrame
    embeddings: np.ndarray
    faiss_index: faiss.Index | None = None

    @property
    def calibration(self) -> Calibration | None:
        """The model's calibration the gallery was built with (``--calibration``), or None."""
        values = self.meta.get("calibration")
        return None if values is None else Calibration.from_dict(values, self.folder / META)

    @property
    def model(self) -> Path | None:
        """Where the model that embedded the gallery was when it was built (None: not known)."""
        return None if self.meta.get("model") is None else Path(self.meta["model"])

    def extent(self) -> tuple[float, float, float, float]:
        return tuple(self.meta["extent"])

    def check_engine(self, engine: Embedder) -> None:
        """Refuse an engine (:class:`g2cl.deploy.engines.Engine`) of another model or image size
        (:mod:`g2cl.search.gallery_checks`: what binds a gallery to its model)."""
        check_same_model(self.folder, self.card, engine.card)
        check_model_file(self, engine)

    def check_index(self, index: Index) -> None:
        """Refuse an index other than the one the gallery was built from: its tiles' images
        (registration, plots) and flights must be those of the gallery's tiles."""
        if self.meta["index"] != str(Path(index.root).resolve()):
            raise InputError(self.folder, f"was built from the index {self.meta['index']}, not "
                                          f"{index.root}")


def tile_table(tiles: gpd.GeoDataFrame) -> pd.DataFrame:
    """The per-tile metadata a gallery keeps, footprints as WKT."""
    table = pd.DataFrame({column: tiles[column].to_numpy() for column in TILE_COLUMNS[:-1]})
    table["footprint_wkt"] = tiles.geometry.to_wkt().to_numpy()
    return table


def _extent(tiles) -> list[float]:
    west, south, east, north = tiles.geometry.total_bounds
    return [float(west), float(south), float(east), float(north)]


def build_gallery(engine: Embedder, index: Index, out: str | os.PathLike, *,
                  selection: Selection | None = None, splits: Collection[str] | None = None,
                  float16: bool = False, faiss_kind: str | None = None, batch_size: int = 64,
                  overwrite: bool = False, inputs: Iterable[str | os.PathLike] = (),
                  calibration: Calibration | None = None, progress: bool = False) -> dict:
    """Embed the satellite tiles of ``index`` (as :func:`g2cl.search.queries.gallery_tiles`
    picks them; ``selection`` by default the model's, from its card) with ``engine`` and write
    the gallery folder ``out``; returns its gallery.json. ``calibration``: the model's
    (:mod:`g2cl.search.calibration`), kept in gallery.json for whoever localises with it."""
    # Before minutes of embedding.
    check_destination(out, inputs, overwrite=overwrite, command="g2cl gallery build")
    if calibration is not None:
        calibration.check_model(engine.card.checkpoint_sha256, out)
    if faiss_kind is not None and faiss_kind not in FAISS_KINDS:
        raise InputError(None, f"faiss index {faiss_kind!r} is not one of {', '.join(FAISS_KINDS)}")
    selection = engine.card.selection if selection is None else selection
    embedded = SearchMap.from_index(engine, index, selection=selection, splits=splits,
                                    batch_size=batch_size, progress=progress)
    features = embedded.embeddings
    meta = {
        "format": GALLERY_FORMAT,
        CARD_KEY: engine.card.to_dict(),
        "model": None if engine.source is None else os.fspath(Path(engine.source).resolve()),
        "engine": engine.kind,
        "selection": selection.to_dict(),
        "splits": list(splits) if splits else None,
        "count": len(embedded.tiles),
        "dtype": "float16" if float16 else "float32",
        "extent": _extent(embedded.tiles),
        "index": os.fspath(Path(index.root).resolve()),
        "index_digest": tiles_digest(embedded.tiles),
        # The rasters the tiles were cut from: registration against the map reads them.
        "inputs": index.meta.get("inputs"),
        "model_sha256": model_sha256(engine),
        "faiss": None,
        **({} if calibration is None else {"calibration": calibration.to_dict()}),
    }
    faiss_index = None
    if faiss_kind is not None:
        faiss_index = build_faiss(features, faiss_kind)
        recall, queries = recall_at_1(faiss_index, features)
        meta["faiss"] = {"kind": faiss_kind, "candidates": FAISS_CANDIDATES,
                         "recall@1_vs_exact": recall, "recall_queries": queries,
                         "recall_noise_norm": RECALL_NOISE_NORM}
    with staged_folder(out, "g2cl gallery build", inputs, overwrite=overwrite) as staging:
        np.save(staging / EMBEDDINGS, features.astype(np.float16 if float16 else np.float32))
        tile_table(embedded.tiles).to_csv(staging / TILES, index=False)
        if faiss_index is not None:
            import faiss

            faiss.write_index(faiss_index, os.fspath(staging / FAISS_FILE))
        meta["sha256"] = {name: file_sha256(staging / name) for name in
                          (EMBEDDINGS, TILES, *([FAISS_FILE] if faiss_index is not None else []))}
        (staging / META).write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def _read_meta(folder: Path) -> tuple[dict, ModelCard]:
    """gallery.json and the card in it (format 1: the card's fields at its top level)."""
    meta_path = folder / META
    if not meta_path.is_file():
        raise InputError(folder, f"not a gallery (no {META}); make one with g2cl gallery build")
    try:
        meta = json.loads(meta_path.read_text())
    except (ValueError, UnicodeError) as exc:
        raise InputError(meta_path, f"corrupt gallery metadata (not JSON: {exc})") from None
    meta = checked_meta(meta, meta_path, READABLE_FORMATS, FAISS_KINDS)
    card_values = meta[CARD_KEY] if CARD_KEY in meta else {
        **{key: meta.get(key) for key in ("checkpoint_sha256", "backbone", "image_size",
                                          "embed_dim", "tau", "north_up")},
        "selection": meta.get("selection")}
    return meta, ModelCard.from_dict(card_values, meta_path)


def read_gallery(folder: str | os.PathLike) -> Gallery:
    """A gallery folder, checked (:mod:`g2cl.search.gallery_checks`): every field's type, every
    file's sha256, shapes and finite values. Every fault is an InputError naming the file."""
    folder = Path(folder)
    meta, card = _read_meta(folder)
    count, dim = meta["count"], card.embed_dim
    for name, digest in meta["sha256"].items():
        path = folder / name
        if not path.is_file():
            raise InputError(path, "gallery file missing")
        if file_sha256(path) != digest:
            raise InputError(path, "gallery file is damaged (its sha256 differs from the one "
                                   "recorded when the gallery was built)")
    try:
        embeddings = np.load(folder / EMBEDDINGS, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise InputError(folder / EMBEDDINGS, f"corrupt gallery embeddings ({exc})") from None
    if embeddings.shape != (count, dim) or embeddings.dtype != np.dtype(meta["dtype"]):
        raise InputError(folder / EMBEDDINGS, f"holds {embeddings.dtype} {embeddings.shape}, "
                                              f"the gallery says {meta['dtype']} ({count}, {dim})")
    for start in range(0, count, 65536):
        if not np.isfinite(embeddings[start:start + 65536]).all():
            raise InputError(folder / EMBEDDINGS, "holds NaN or infinite values")
    try:
        tiles = pd.read_csv(folder / TILES, dtype={"tile_id": str, "location_id": str,
                                                   "epoch": str, "footprint_wkt": str},
                            keep_default_na=False,
                            na_values={"lon": [""], "lat": [""], "scale": [""]})
    except (ValueError, UnicodeError) as exc:  # pandas' ParserError is a ValueError
        raise InputError(folder / TILES, f"not a readable CSV table ({str(exc)[:120]})") from None
    tiles = checked_tiles(tiles, count, folder / TILES)
    faiss_index = None
    if meta.get("faiss"):
        import faiss

        try:
            faiss_index = faiss.read_index(os.fspath(folder / FAISS_FILE))
        except RuntimeError as exc:
            raise InputError(folder / FAISS_FILE, f"unreadable faiss index "
                                                  f"({str(exc).splitlines()[0][:120]})") from None
        if (faiss_index.ntotal, faiss_index.d) != (count, dim):
            raise InputError(folder / FAISS_FILE, f"indexes {faiss_index.ntotal} vectors of "
                                                  f"{faiss_index.d}, the gallery {count} of {dim}")
    gallery = Gallery(folder, meta, card, tiles, embeddings, faiss_index)
    _ = gallery.calibration  # checked now: a damaged one is refused on read, not on first use
    return gallery
