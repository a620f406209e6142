"""What is searched: the satellite tiles of a map and their embeddings, from an index (embedded
now) or from a saved gallery (embedded once, :mod:`g2cl.search.gallery`), behind one search.

Localisation, tracking and evaluation all search a :class:`SearchMap`. The search is exact by
default (:func:`g2cl.search.retrieval.search`, chunked, bounded memory). A gallery's faiss index
proposes ``FAISS_CANDIDATES`` candidates per query and they are re-scored exactly from the
embeddings, so the scores are true cosines and only the candidate list is approximate. With a
prior (``near`` and ``radius_m``) the search is exact over the tiles whose centre lies within
the radius, found through a lon/lat cell index of the tile centres (:mod:`g2cl.search.cells`,
built on the first such query): a query reads only the rows of the cells near the prior, not
every tile of the map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from geotiles.errors import InputError

from ..model.card import ModelCard, Selection
from .approximate import FAISS_CANDIDATES, faiss_candidates, rescore
from .cells import LonLatCells
from .retrieval import SearchResult, search

if TYPE_CHECKING:  # geopandas and the index reader load only where footprints are needed
    import os
    from collections.abc import Collection

    import geopandas as gpd
    import torch
    from numpy.typing import ArrayLike

    from geotiles.index import Index

    from ..model.protocols import Embedder
    from .queries import SavedGallery


@dataclass
class SearchMap:
    """The satellite tiles (``tile_id``, ``location_id``, ``lon``, ``lat``, ``scale``,
    ``epoch``, and their footprints: a ``geometry`` in WGS84, or for a gallery read alone its
    ``footprint_wkt``, parsed by :meth:`footprints` when needed; with an index also its columns,
    ``location`` the image path) and their embeddings, row for row, and the card of the model
    that embedded them. ``index``: the dataset of the tiles' images, where one is at hand
    (registration and plots read those images, which a gallery alone lacks); ``gallery``: the
    saved gallery the map was read from, if any (its folder, extent and faiss index)."""

    tiles: pd.DataFrame
    embeddings: np.ndarray
    card: ModelCard
    index: Index | None = None
    gallery: SavedGallery | None = None
    _cells: LonLatCells | None = field(default=None, repr=False)

    @classmethod
    def from_index(cls, engine: Embedder, index: Index, *, selection: Selection | None = None,
                   splits: Collection[str] | None = None, batch_size: int = 64,
                   progress: bool = False) -> SearchMap:
        """The satellite tiles of ``index`` (:func:`g2cl.search.queries.gallery_tiles`:
        ``selection`` by default the model's, from its card; ``splits`` keeps only the locations
        of those splits), embedded now by ``engine`` (:func:`g2cl.deploy.engines.load_engine`)."""
        from .queries import gallery_tiles

        selection = engine.card.selection if selection is None else selection
        tiles = gallery_tiles(index, selection, splits=splits)
        embeddings = engine.embed_files([index.image_path(p) for p in tiles["location"]],
                                        batch_size=batch_size, progress=progress,
                                        view="satellite")
        return cls(tiles, embeddings, engine.card, index)

    @classmethod
    def from_gallery(cls, gallery: SavedGallery, engine: Embedder | None = None,
                     index: Index | None = None) -> SearchMap:
        """A saved gallery (:func:`g2cl.search.gallery.read_gallery`) as the map: nothing is
        embedded but a few of its tiles, whose stored embeddings must be what ``engine`` makes
        of them (:mod:`g2cl.search.gallery_checks`). ``engine``, when given, must be the
        gallery's model; ``index``, when given, must be the gallery's own, its tiles as they
        were, and the gallery's ``tiles.csv`` must list them in the order they were embedded,
        with the index's ids, locations, centres, scales and epochs (their images then serve
        registration and plots). Without ``index``, the same holds of the index recorded at
        build time where it is still there and holds the gallery's tiles as they were."""
        from .gallery_checks import (
            check_index_digest,
            check_saved_rows,
            recorded_index_tiles,
            verify_rows,
        )
        from .queries import saved_tiles

        if engine is not None:
            gallery.check_engine(engine)
        tiles = gallery.tiles
        if index is not None:
            gallery.check_index(index)
            tiles = saved_tiles(index, gallery)
            check_index_digest(gallery, tiles, index)
            check_saved_rows(gallery, tiles, index)
        if engine is not None:
            # The embeddings against the model, wherever the tiles' images are at hand.
            images = (index, tiles) if index is not None else recorded_index_tiles(gallery)
            if images is not None:
                verify_rows(gallery, engine, images[1], images[0])
        return cls(tiles, gallery.embeddings, gallery.card, index, gallery)

    def footprints(self) -> gpd.GeoDataFrame:
        """The tiles with their footprint polygons as a WGS84 ``geometry``."""
        import geopandas as gpd

        if isinstance(self.tiles, gpd.GeoDataFrame):
            return self.tiles
        return gpd.GeoDataFrame(self.tiles.drop(columns="footprint_wkt"), crs="EPSG:4326",
                                geometry=gpd.GeoSeries.from_wkt(self.tiles["footprint_wkt"]))

    @property
    def where(self) -> Path | None:
        """What to name in a message about the map: the gallery's folder or the index's root."""
        if self.gallery is not None:
            return self.gallery.folder
        return None if self.index is None else Path(self.index.root)

    def check_engine(self, engine: Embedder) -> None:
        """Refuse queries embedded by another model than the map's."""
        check_same_model(self.where, self.card, engine.card)

    def extent(self) -> tuple[float, float, float, float]:
        """(west, south, east, north) of the tiles' footprints."""
        if self.gallery is not None:
            return self.gallery.extent()
        return tuple(float(v) for v in self.footprints().geometry.total_bounds)

    def cells(self) -> LonLatCells:
        """The cell index of the tile centres, built once (about 1 s per 10M tiles)."""
        if self._cells is None:
            self._cells = LonLatCells(self.tiles["lon"].to_numpy(), self.tiles["lat"].to_numpy())
        return self._cells

    def within_radius(self, near: tuple[float, float], radius_m: float) -> np.ndarray:
        """Rows whose tile centre lies within ``radius_m`` of ``near`` (lon, lat), ascending."""
        return self.cells().within(near[0], near[1], radius_m)

    def search(self, queries: np.ndarray | torch.Tensor, k: int, *,
               near: tuple[float, float] | None = None, radius_m: float | None = None,
               use_faiss: bool = True, device: str | torch.device | None = None) -> SearchResult:
        """Top-``k`` rows of each query (see the module notes for exact, faiss and prior)."""
        if near is not None:
            rows = self.within_radius(near, radius_m)
            if len(rows) == 0:
                raise InputError(self.where, f"no gallery tile within {radius_m:g} m of "
                                             f"{near[0]:.6f},{near[1]:.6f}")
            found = search(queries, self.embeddings[rows], k, device=device)
            return SearchResult(rows[found.indices], found.scores)
        faiss_index = None if self.gallery is None else self.gallery.faiss_index
        if use_faiss and faiss_index is not None:
            depth = min(max(k, FAISS_CANDIDATES), len(self.tiles))
            queries = np.asarray(queries, dtype=np.float32)
            return rescore(queries, self.embeddings,
                           faiss_candidates(faiss_index, queries, depth), min(k, depth))
        return search(queries, self.embeddings, k, device=device)

    def state_centres(self, location_ids: ArrayLike) -> np.ndarray:
        """(N, 2) lon/lat of each location: the median of its tiles' centres, which is the
        location's own centre wherever its tiles are centred on it (`geotiles cut` tiles)."""
        centres = self.tiles.groupby("location_id")[["lon", "lat"]].median()
        return centres.loc[np.asarray(location_ids)].to_numpy(np.float64)


def check_same_model(where: str | os.PathLike | None, embedded: ModelCard,
                     running: ModelCard) -> None:
    """Refuse to search embeddings of one model (``embedded``) with another's queries."""
    if embedded.checkpoint_sha256 != running.checkpoint_sha256:
        def short(card):
            return f"{card.checkpoint_sha256[:12]}..." if card.checkpoint_sha256 else "unknown"

        raise InputError(where, f"was built with another model (checkpoint sha256 "
                                f"{short(embedded)}, this model {short(running)}); build a "
                                "gallery with this model")
    if embedded.image_size != running.image_size:
        raise InputError(where, f"was embedded at {embedded.image_size} px, the model runs at "
                                f"{running.image_size} px")
