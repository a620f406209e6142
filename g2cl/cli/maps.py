"""The map a localise or track command searches: a dataset's tiles embedded now, or a saved
gallery (with its index where the tiles' images are needed), and the engine that searches it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .model_options import open_engine, selection_of

if TYPE_CHECKING:
    from collections.abc import Callable

    from ..deploy.engines import Engine
    from ..search.map import SearchMap


def open_map(model: Path | None, index_dir: Path | None, gallery_dir: Path | None,
             engine: str | None, device: str, setting: int | None,
             gallery_splits: tuple[str, ...], image_size: int | None, batch_size: int,
             quiet: bool, register: bool = False,
             check: Callable[[Engine], None] | None = None) -> tuple[Engine, SearchMap]:
    """(engine, :class:`g2cl.search.map.SearchMap`). With a gallery and no model, the model
    the gallery names (where it was when the gallery was built). ``register``: the map must
    hold the tiles' images, which a gallery needs its index for. ``check``: called with the
    engine once it is loaded, before an index's tiles are embedded (after a gallery's own
    checks, which are cheap): what needs the model's card, such as a north-up model's
    headings."""
    from geotiles.cli import options
    from geotiles.errors import InputError
    from geotiles.index import read_index

    from ..search.gallery import read_gallery
    from ..search.map import SearchMap

    index = None if index_dir is None else read_index(index_dir)  # the cheap checks first
    if gallery_dir is None:
        from ..model.base import model_or_base

        engine = open_engine(model_or_base(model), engine, device, image_size)
        if check is not None:
            check(engine)
        return engine, SearchMap.from_index(
            engine, index, selection=selection_of(engine.card, setting), splits=gallery_splits,
            batch_size=batch_size, progress=options.show_progress(quiet))
    gallery = read_gallery(gallery_dir)
    if register and index is None:
        # The recorded path is named, not read: a gallery's files carry no promise about the
        # images now at the path it was built from, and every input is one the user names.
        raise InputError(gallery_dir, "holds no tile images, which registration matches views "
                                      f"against: give --index {gallery.meta['index']} (the index "
                                      "it was built from) too")
    if model is None:
        if gallery.model is None or not gallery.model.exists():
            raise InputError(gallery_dir, f"names its model {gallery.model}, which is not at "
                                          "hand: give the model with --checkpoint")
        model = gallery.model
    engine = open_engine(model, engine, device, image_size or gallery.card.image_size)
    search_map = SearchMap.from_gallery(gallery, engine, index)  # its own faults first
    if check is not None:
        check(engine)
    return engine, search_map
