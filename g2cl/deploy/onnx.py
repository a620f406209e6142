"""An exported encoder under onnxruntime, with no torch: what a flight computer runs.

The graph (:mod:`g2cl.deploy.export` writes it) takes what a camera pipeline has at hand, uint8
RGB images in NHWC layout ``(N, S, S, 3)`` already squeezed to ``S x S`` as
:func:`g2cl.model.images.resized_array` makes them, and does the rest inside: the cast to float,
the backbone's mean/std normalisation, the network and the L2 normalisation. The batch dimension
is dynamic; ``S`` is fixed, the training image size.

The file's metadata (``metadata_props``) holds the model's card (:mod:`g2cl.model.card`, with
the checkpoint's sha256 that ties a gallery to it), the one view a per-view model's graph embeds,
and the normalisation constants (informative only: they are inside the graph). Exports made
before the card carried its fields as separate keys; they are read too.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from geotiles.errors import InputError

from ..model.card import CARD_KEY, VIEWS, ModelCard

INPUT_NAME, OUTPUT_NAME = "images", "embeddings"
# Keys besides the card; "view" is null where the views share their batch-norm statistics and
# the graph embeds both alike.
EXTRA_KEYS = ("view", "mean", "std", "input")
# The keys of exports made before the card, and those added to them later (absent: none).
FORMER_KEYS = ("checkpoint_sha256", "backbone", "image_size", "embed_dim", "tau", "north_up",
               "setting")
FORMER_OPTIONAL = ("scales", "altitudes", "photometric")


def parse_metadata(props: dict[str, str], path: str | os.PathLike | None) -> dict:
    """The g2cl metadata of an export from its string properties: ``card`` (a
    :class:`ModelCard`) and :data:`EXTRA_KEYS`; InputError naming ``path`` otherwise."""
    try:
        values = {key: json.loads(value) for key, value in props.items()}
    except ValueError:
        raise InputError(path, "not a g2cl encoder export (its metadata is not JSON)") from None
    if CARD_KEY in values:
        card = ModelCard.from_dict(values[CARD_KEY], path)
    else:
        missing = [key for key in FORMER_KEYS if key not in values]
        if missing:
            raise InputError(path, f"not a g2cl encoder export (metadata {missing[0]!r} missing)")
        card = ModelCard.from_dict({
            **{key: values[key] for key in FORMER_KEYS if key != "setting"},
            "photometric": values.get("photometric") or "none",
            "selection": {"setting": values["setting"], "scales": values.get("scales"),
                          "altitudes": values.get("altitudes")},
            "batch_norm": "per-view" if values.get("view") else "shared",
        }, path)
    return {"card": card, **{key: values.get(key) for key in EXTRA_KEYS}}


def read_onnx_metadata(path: str | os.PathLike) -> dict:
    """The g2cl metadata of an exported encoder (:func:`parse_metadata`)."""
    return OnnxEncoder(path).metadata


class OnnxEncoder:
    """An exported encoder under onnxruntime: :meth:`embed` of uint8 NHWC batches."""

    def __init__(self, path: str | os.PathLike, *, threads: int | None = None):
        import onnxruntime

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(path, "ONNX model not found")
        options = onnxruntime.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
        try:
            self.session = onnxruntime.InferenceSession(
                os.fspath(path), options, providers=["CPUExecutionProvider"])
            props = dict(self.session.get_modelmeta().custom_metadata_map)
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own untyped errors
            raise InputError(path, f"not a readable ONNX model "
                                   f"({str(exc).splitlines()[0][:160] or type(exc).__name__})"
                             ) from None
        self.metadata = parse_metadata(props, path)
        self.card: ModelCard = self.metadata["card"]
        self._check_graph()

    def _check_graph(self) -> None:
        """The graph's own sizes and view must be the card's: metadata edited apart from the
        graph would have galleries record a model that is not the one that ran."""
        if self.metadata["view"] not in (None, *VIEWS):
            raise InputError(self.path, f"metadata view must be one of {', '.join(VIEWS)} or null")
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        names = ([i.name for i in inputs], [o.name for o in outputs])
        if INPUT_NAME not in names[0] or OUTPUT_NAME not in names[1]:
            raise InputError(self.path, f"not a g2cl encoder export (no {INPUT_NAME!r} input or "
                                        f"{OUTPUT_NAME!r} output)")
        side = inputs[names[0].index(INPUT_NAME)].shape
        width = outputs[names[1].index(OUTPUT_NAME)].shape
        size = self.card.image_size
        if len(side) != 4 or any(isinstance(n, int) and n != want
                                 for n, want in zip(side[1:], (size, size, 3))):
            raise InputError(self.path, f"model card: image_size {size} is not the graph's input "
                                        f"{side}")
        if len(width) != 2 or (isinstance(width[1], int) and width[1] != self.card.embed_dim):
            raise InputError(self.path, f"model card: embed_dim {self.card.embed_dim} is not the "
                                        f"graph's output {width}")

    @property
    def view(self) -> str | None:
        """The one view this graph embeds (an export of a per-view model), else None."""
        return self.metadata["view"]

    def embed(self, images: np.ndarray, view: str | None = None) -> np.ndarray:
        """(N, D) float32 embeddings of uint8 (N, S, S, 3) images, of ``view`` where the caller
        knows it: an export of one view (a per-view model's) refuses the other."""
        if self.view is not None and view is not None and view != self.view:
            raise InputError(self.path, f"embeds {self.view} images only (one view of a per-view "
                                        f"model); export the {view} view for these")
        images = np.ascontiguousarray(images, dtype=np.uint8)
        return self.session.run([OUTPUT_NAME], {INPUT_NAME: images})[0]

