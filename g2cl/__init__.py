"""g2cl: Geographic-information-guided contrastive learning for UAV self-positioning.

The names a notebook needs, imported on first use (so ``import g2cl`` and ``g2cl --help`` stay
light; torch loads with the first of them)::

    import g2cl
    encoder, config = g2cl.load_run("runs/banepa")                  # a run folder or a .pt
    table = g2cl.localise_images(encoder, index, photos, image_size=config.image_size,
                                 temperature=config.tau)
    engine = g2cl.load_engine("runs/banepa", "onnx")               # or an exported .onnx
    g2cl.build_gallery(engine, index, "galleries/banepa")
    table, warnings = g2cl.localise_in_gallery(engine, g2cl.read_gallery("galleries/banepa"), photos)

``index`` is :func:`geotiles.index.read_index` of a dataset folder. ``notebooks/quickstart.ipynb``
walks through the whole chain.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> "module:attribute"; names differ from the submodules' (g2cl.localise is a module)
PUBLIC = {
    "TrainConfig": "g2cl.config:TrainConfig",
    "Selection": "g2cl.queries:Selection",
    "RegionJob": "g2cl.pipeline:RegionJob",
    "run_region": "g2cl.pipeline:run_region",
    "load_run": "g2cl.checkpoint:load_encoder",
    "load_engine": "g2cl.engines:load_engine",
    "build_gallery": "g2cl.gallery:build_gallery",
    "read_gallery": "g2cl.gallery:read_gallery",
    "localise_images": "g2cl.localise:localise",
    "localise_in_gallery": "g2cl.localise:localise_in_gallery",
    "RegisterConfig": "g2cl.register:RegisterConfig",
    "TrackConfig": "g2cl.track:TrackConfig",
    "track_sequences": "g2cl.track:track_sequences",
    "index_sequences": "g2cl.sequences:index_sequences",
    "photo_sequence": "g2cl.sequences:photo_sequence",
    "csv_sequence": "g2cl.sequences:csv_sequence",
}
__all__ = sorted(PUBLIC)


def __getattr__(name: str):
    if name not in PUBLIC:
        raise AttributeError(f"module 'g2cl' has no attribute {name!r}")
    module, attribute = PUBLIC[name].split(":")
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__():
    return sorted([*globals(), *PUBLIC])
