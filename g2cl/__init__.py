"""g2cl: Geographic-information-guided contrastive learning for UAV self-positioning.

The names a notebook needs (``PUBLIC``: ``load_engine``, ``SearchMap``, ``localise``,
``build_gallery``, ``evaluate``, ``track_sequences``, ...), imported on first use, so
``import g2cl`` and ``g2cl --help`` stay light and torch loads with a torch model, never with an
ONNX one. The README's "Python" section shows them at work on the sample (the tests run it).

The engine carries the model's card (:class:`ModelCard`: image size, temperature, north-up,
batch-norm mode, the tiles it was trained on), so no call passes them by hand.
``notebooks/quickstart.ipynb`` walks through the whole chain.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> "module:attribute"
PUBLIC = {
    "TrainConfig": "g2cl.train.config:TrainConfig",
    "Selection": "g2cl.model.card:Selection",
    "ModelCard": "g2cl.model.card:ModelCard",
    "RegionJob": "g2cl.pipeline:RegionJob",
    "run_region": "g2cl.pipeline:run_region",
    "NewRegionJob": "g2cl.pipeline:NewRegionJob",
    "run_new_region": "g2cl.pipeline:run_new_region",
    "base_model": "g2cl.model.base:base_model",
    "load_model": "g2cl.model.checkpoint:load_model",
    "load_engine": "g2cl.deploy.engines:load_engine",
    "Engine": "g2cl.deploy.engines:Engine",
    "SearchMap": "g2cl.search.map:SearchMap",
    "build_gallery": "g2cl.search.gallery:build_gallery",
    "read_gallery": "g2cl.search.gallery:read_gallery",
    "evaluate": "g2cl.evaluation.evaluate:evaluate",
    "localise": "g2cl.position.localise:localise",
    "read_calibration": "g2cl.search.calibration:read_calibration",
    "RegisterConfig": "g2cl.position.settings:RegisterConfig",
    "TrackConfig": "g2cl.position.settings:TrackConfig",
    "track_sequences": "g2cl.position.track:track_sequences",
    "index_sequences": "g2cl.position.sequences:index_sequences",
    "photo_sequence": "g2cl.position.sequences:photo_sequence",
    "csv_sequence": "g2cl.position.sequences:csv_sequence",
    "write_fixes": "g2cl.deploy.fixes:write_fixes",
    "write_track": "g2cl.deploy.track_files:write_track",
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
