"""A gallery: the map embedded once, saved with its tile metadata and, optionally, a faiss index.

Folder layout (built in a staging folder and published whole, :func:`geotiles.outputs.staged_folder`):

- ``embeddings.npy``: (G, D) float32, or float16 with ``float16`` (half the size; search
  scores them in float32, and rankings move only where two tiles' scores lie within float16's
  rounding, about 1e-3 of each other);
- ``tiles.csv``: per row of the embeddings ``tile_id, location_id, lon, lat, scale, epoch,
  footprint_wkt`` (the footprint polygon in WGS84);
- ``faiss.index`` (optional): an approximate index for galleries of millions, IVF-PQ or HNSW
  on the inner product of the unit vectors;
- ``gallery.json``: the checkpoint's sha256 (a gallery is refused with any other model), the
  encoder's settings, the sha256 of the two data files (a damaged file is refused), the lon/lat
  extent of the footprints and, with faiss, its parameters and the Recall@1 against exact search
  measured when it was built.

Search: exact by default, with :func:`g2cl.retrieval.search` (chunked, bounded memory). A
faiss index proposes ``FAISS_CANDIDATES`` candidates per query and they are re-scored exactly
from the embeddings, so the scores are true cosines and only the candidate list is
approximate. With a prior (``near`` and ``radius_m``) the search is exact over the tiles whose
centre lies within the radius, found through a lon/lat cell index of the tile centres
(:mod:`g2cl.cells`, built on the first such query): a query reads only the rows of the cells
near the prior, not every tile of the map.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.outputs import check_destination, staged_folder

from .cells import LonLatCells
from .onnx_export import file_sha256
from .retrieval import SearchResult, search

GALLERY_FORMAT = 1
EMBEDDINGS, TILES, META, FAISS_FILE = "embeddings.npy", "tiles.csv", "gallery.json", "faiss.index"
TILE_COLUMNS = ("tile_id", "location_id", "lon", "lat", "scale", "epoch", "footprint_wkt")
FAISS_KINDS = ("ivfpq", "hnsw")
FAISS_CANDIDATES = 100
RECALL_QUERIES = 1000
# Noise added to gallery vectors to make the recall queries: a norm of 0.5 puts the true tile at
# a cosine of about 0.9, the range where a trained encoder's UAV views meet their tiles.
RECALL_NOISE_NORM = 0.5


@dataclass
class Gallery:
    folder: Path
    meta: dict
    tiles: pd.DataFrame
    embeddings: np.ndarray  # (G, D) float32 or float16, in memory
    faiss_index: object | None = None
    _cells: LonLatCells | None = field(default=None, repr=False)

    def cells(self) -> LonLatCells:
        """The cell index of the tile centres, built once (about 1 s per 10M tiles)."""
        if self._cells is None:
            self._cells = LonLatCells(self.tiles["lon"].to_numpy(), self.tiles["lat"].to_numpy())
        return self._cells

    def extent(self) -> tuple[float, float, float, float]:
        return tuple(self.meta["extent"])

    def check_model(self, checkpoint_sha256: str) -> None:
        """Refuse a model other than the one that embedded the gallery."""
        check_model(self.folder, self.meta, checkpoint_sha256)

    def check_engine(self, engine) -> None:
        """Refuse an engine (:class:`g2cl.engines.Engine`) of another model or image size."""
        self.check_model(engine.checkpoint_sha256)
        if engine.image_size != self.meta["image_size"]:
            raise InputError(self.folder, f"was embedded at {self.meta['image_size']} px, the "
                                          f"model runs at {engine.image_size} px")

    def check_index(self, index) -> None:
        """Refuse an index other than the one the gallery was built from: its tiles' images
        (registration, plots) and flights must be those of the gallery's tiles."""
        if self.meta["index"] != str(Path(index.root).resolve()):
            raise InputError(self.folder, f"was built from the index {self.meta['index']}, not "
                                          f"{index.root}")

    def load_engine(self, model, kind: str = "torch", *, device: str = "cpu",
                    image_size: int | None = None):
        """``model``'s engine (:func:`g2cl.engines.load_engine`) at the gallery's image size
        unless ``image_size`` overrides it, checked with :meth:`check_engine`."""
        from .engines import load_engine

        engine = load_engine(model, kind, device=device,
                             image_size=image_size or self.meta["image_size"])
        self.check_engine(engine)
        return engine


def check_model(folder: Path, meta: dict, checkpoint_sha256: str) -> None:
    if meta["checkpoint_sha256"] != checkpoint_sha256:
        raise InputError(folder, f"was built with another model (checkpoint sha256 "
                                 f"{meta['checkpoint_sha256'][:12]}..., this model "
                                 f"{checkpoint_sha256[:12]}...); build a gallery with this model")


# --- faiss --------------------------------------------------------------------------------------


def build_faiss(features: np.ndarray, kind: str, *, seed: int = 0):
    """An approximate inner-product index of the unit rows of ``features`` (float32)."""
    import faiss

    count, dim = features.shape
    if kind == "hnsw":
        index = faiss.IndexHNSWFlat(dim, 32, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = 80
        index.hnsw.efSearch = 128
    elif kind == "ivfpq":
        # sqrt(G) lists (1,000 for a million tiles), trained on 64 points per list: faiss'
        # k-means cost grows with lists x sample, and 4 sqrt(G) lists trained on 256 points each
        # took far too long on two CPU cores. Sub-quantizers of 8 bits over 16 dimensions each
        # (1280-D -> 80 bytes a vector); candidates are re-scored exactly, so PQ only ranks them.
        lists = int(max(1, min(np.sqrt(count), count // 39)))
        parts = next(m for m in (dim // 16, dim // 8, dim // 4, dim // 2, dim, 1) if m and dim % m == 0)
        bits = 8 if count >= 39 * 256 else max(1, int(np.log2(max(2, count // 39))))
        quantizer = faiss.IndexFlatIP(dim)
        index = faiss.IndexIVFPQ(quantizer, dim, lists, parts, bits, faiss.METRIC_INNER_PRODUCT)
        rng = np.random.default_rng(seed)
        sample = features[np.sort(rng.choice(count, min(count, max(64 * lists, 10_000)),
                                             replace=False))]
        index.train(np.ascontiguousarray(sample, dtype=np.float32))
        index.nprobe = min(lists, 32)
    else:
        raise InputError(None, f"faiss index {kind!r} is not one of {', '.join(FAISS_KINDS)}")
    for start in range(0, count, 100_000):
        index.add(np.ascontiguousarray(features[start:start + 100_000], dtype=np.float32))
    return index


def faiss_candidates(index, queries: np.ndarray, depth: int) -> np.ndarray:
    """(Q, depth) gallery rows proposed by faiss, -1 where it found fewer."""
    _, rows = index.search(np.ascontiguousarray(queries, dtype=np.float32), depth)
    return rows


def rescore(queries: np.ndarray, embeddings: np.ndarray, candidates: np.ndarray,
            k: int) -> SearchResult:
    """The top ``k`` of each query's candidates by exact cosine (ties: lower gallery row first)."""
    queries = queries / np.linalg.norm(queries, axis=1, keepdims=True).clip(1e-12)
    valid = candidates >= 0
    rows = np.where(valid, candidates, 0)
    vectors = embeddings[rows].astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=2, keepdims=True).clip(1e-12)
    scores = np.einsum("qd,qcd->qc", queries.astype(np.float32), vectors)
    scores = np.where(valid, scores, -np.inf)
    order = np.lexsort((rows, -scores), axis=1)[:, :k]
    top_rows = np.take_along_axis(rows, order, axis=1)
    return SearchResult(top_rows.astype(np.int64), np.take_along_axis(scores, order, axis=1))


def recall_at_1(index, features: np.ndarray, *, queries: int = RECALL_QUERIES,
                seed: int = 0) -> tuple[float, int]:
    """Recall@1 of the faiss index (after exact re-scoring) against exact search, on
    ``queries`` gallery vectors with noise of norm RECALL_NOISE_NORM: (recall, query count)."""
    rng = np.random.default_rng(seed)
    count, dim = features.shape
    picked = np.sort(rng.choice(count, min(count, queries), replace=False))
    noise = rng.standard_normal((len(picked), dim)).astype(np.float32)
    noise *= RECALL_NOISE_NORM / np.linalg.norm(noise, axis=1, keepdims=True)
    probe = features[picked].astype(np.float32) + noise
    exact = search(probe, features, 1).indices[:, 0]
    approximate = rescore(probe, features, faiss_candidates(index, probe, FAISS_CANDIDATES), 1)
    return float(np.mean(approximate.indices[:, 0] == exact)), len(picked)


# --- build and load -----------------------------------------------------------------------------


def tile_table(tiles) -> pd.DataFrame:
    """The per-tile metadata a gallery keeps, footprints as WKT."""
    table = pd.DataFrame({column: tiles[column].to_numpy() for column in TILE_COLUMNS[:-1]})
    table["footprint_wkt"] = tiles.geometry.to_wkt().to_numpy()
    return table


def _extent(tiles) -> list[float]:
    west, south, east, north = tiles.geometry.total_bounds
    return [float(west), float(south), float(east), float(north)]


def build_gallery(engine, index, out: str | os.PathLike, *, selection=None,
                  splits=None, float16: bool = False, faiss_kind: str | None = None,
                  batch_size: int = 64, overwrite: bool = False, inputs=(),
                  progress: bool = False) -> dict:
    """Embed the satellite tiles of ``index`` (as :func:`g2cl.queries.gallery_tiles` picks
    them; ``selection`` by default the engine's) with ``engine`` and write the gallery folder
    ``out``; returns its gallery.json."""
    from .queries import gallery_tiles

    check_destination(out, inputs, overwrite=overwrite)  # before minutes of embedding
    if faiss_kind is not None and faiss_kind not in FAISS_KINDS:
        raise InputError(None, f"faiss index {faiss_kind!r} is not one of {', '.join(FAISS_KINDS)}")
    selection = engine.selection if selection is None else selection
    tiles = gallery_tiles(index, selection, splits=splits)
    features = engine.embed_files([index.image_path(p) for p in tiles["location"]],
                                  batch_size=batch_size, progress=progress, view="satellite")
    meta = {
        "format": GALLERY_FORMAT,
        "checkpoint_sha256": engine.checkpoint_sha256,
        "backbone": engine.backbone,
        "image_size": engine.image_size,
        "embed_dim": engine.embed_dim,
        "tau": engine.tau,
        "north_up": engine.north_up,
        "setting": selection.setting,
        "selection": asdict(selection),
        "engine": engine.kind,
        "count": len(tiles),
        "dtype": "float16" if float16 else "float32",
        "extent": _extent(tiles),
        "index": os.fspath(Path(index.root).resolve()),
        "faiss": None,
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
        tile_table(tiles).to_csv(staging / TILES, index=False)
        if faiss_index is not None:
            import faiss

            faiss.write_index(faiss_index, os.fspath(staging / FAISS_FILE))
        meta["sha256"] = {name: file_sha256(staging / name) for name in
                          (EMBEDDINGS, TILES, *([FAISS_FILE] if faiss_index is not None else []))}
        (staging / META).write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def read_gallery(folder: str | os.PathLike, checkpoint_sha256: str | None = None) -> Gallery:
    """A gallery folder, checked: the model's hash (when given), every file's sha256, shapes
    and finite values. Every fault is an InputError naming the file."""
    folder = Path(folder)
    meta_path = folder / META
    if not meta_path.is_file():
        raise InputError(folder, f"not a gallery (no {META}); make one with g2cl gallery build")
    try:
        meta = json.loads(meta_path.read_text())
        if not isinstance(meta, dict) or meta.get("format") != GALLERY_FORMAT:
            raise ValueError(f"format {meta.get('format') if isinstance(meta, dict) else '?'}, "
                             f"this version reads {GALLERY_FORMAT}")
        digests = meta["sha256"]
        count, dim = int(meta["count"]), int(meta["embed_dim"])
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(meta_path, f"corrupt gallery metadata ({exc})") from None
    if checkpoint_sha256 is not None:
        check_model(folder, meta, checkpoint_sha256)
    for name, digest in digests.items():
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
    if embeddings.shape != (count, dim) or embeddings.dtype not in (np.float16, np.float32):
        raise InputError(folder / EMBEDDINGS, f"holds {embeddings.dtype} {embeddings.shape}, "
                                              f"the gallery says float ({count}, {dim})")
    for start in range(0, count, 65536):
        if not np.isfinite(embeddings[start:start + 65536]).all():
            raise InputError(folder / EMBEDDINGS, "holds NaN or infinite values")
    tiles = pd.read_csv(folder / TILES, dtype={"tile_id": str, "location_id": str, "epoch": str},
                        keep_default_na=False, na_values={"lon": [""], "lat": [""], "scale": [""]})
    if list(tiles.columns) != list(TILE_COLUMNS) or len(tiles) != count:
        raise InputError(folder / TILES, f"expected {count} rows of {', '.join(TILE_COLUMNS)}")
    faiss_index = None
    if meta.get("faiss"):
        import faiss

        try:
            faiss_index = faiss.read_index(os.fspath(folder / FAISS_FILE))
        except RuntimeError as exc:
            raise InputError(folder / FAISS_FILE, f"unreadable faiss index "
                                                  f"({str(exc).splitlines()[0][:120]})") from None
    return Gallery(folder, meta, tiles, embeddings, faiss_index)


def within_radius(gallery: Gallery, near: tuple[float, float], radius_m: float) -> np.ndarray:
    """Rows of the gallery whose tile centre lies within ``radius_m`` of ``near`` (lon, lat),
    ascending."""
    return gallery.cells().within(near[0], near[1], radius_m)


def search_gallery(gallery: Gallery, queries: np.ndarray, k: int, *, near=None,
                   radius_m: float | None = None, use_faiss: bool = True) -> SearchResult:
    """Top-``k`` gallery rows of each query (see the module notes for exact, faiss and prior)."""
    queries = np.asarray(queries, dtype=np.float32)
    if near is not None:
        rows = within_radius(gallery, near, radius_m)
        if len(rows) == 0:
            raise InputError(gallery.folder, f"no gallery tile within {radius_m:g} m of "
                                             f"{near[0]:.6f},{near[1]:.6f}")
        found = search(queries, gallery.embeddings[rows], k)
        return SearchResult(rows[found.indices], found.scores)
    if use_faiss and gallery.faiss_index is not None:
        depth = min(max(k, FAISS_CANDIDATES), len(gallery.tiles))
        return rescore(queries, gallery.embeddings,
                       faiss_candidates(gallery.faiss_index, queries, depth), min(k, depth))
    return search(queries, gallery.embeddings, k)
