"""A trained encoder written as one ONNX file for onnxruntime (:mod:`g2cl.deploy.onnx` runs it).

The graph is the encoder behind its preprocessing (:class:`UInt8Encoder`): uint8 NHWC images in,
unit-norm embeddings out. The export's metadata holds the model's card, so the file is a model
on its own: a gallery built with it, or with its checkpoint, is the same gallery.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import nn

from geotiles.errors import InputError
from geotiles.outputs import atomic_file

from ..model.card import CARD_KEY, VIEWS
from ..model.checkpoint import load_model
from .onnx import INPUT_NAME, OUTPUT_NAME

if TYPE_CHECKING:
    from ..model.encoder import Encoder

OPSET = 17


class UInt8Encoder(nn.Module):
    """uint8 (N, S, S, 3) RGB -> unit-norm float32 embeddings, the preprocessing in the graph."""

    def __init__(self, encoder: Encoder, view: str | None = None):
        super().__init__()
        self.encoder = encoder
        self.view = view
        mean = torch.tensor(encoder.mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(encoder.std, dtype=torch.float32).view(1, 3, 1, 1)
        # (x / 255 - mean) / std as one multiply-add: x * (1 / (255 std)) - mean / std.
        self.register_buffer("scale", 1.0 / (255.0 * std))
        self.register_buffer("offset", mean / std)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).to(torch.float32)
        # standardise, backbone (its batch norms at the view's statistics), projection, L2
        return self.encoder(x * self.scale - self.offset, view=self.view)


def export_onnx(checkpoint: str | os.PathLike, out: str | os.PathLike, *,
                image_size: int | None = None, view: str | None = None) -> dict:
    """Write the encoder of ``checkpoint`` (a file or a run folder) to ``out`` (atomically);
    returns the metadata written (the card as a dict under ``model_card``).

    ``view``: for a model with per-view batch norm, the view the graph embeds ("uav" for a UAV's
    photos, "satellite" for map tiles), one graph per view; a shared model embeds both alike and
    needs none. ``image_size`` replaces the training size (the card records the one exported)."""
    import onnx

    if view is not None and view not in VIEWS:  # before loading and tracing
        raise InputError(None, f"view {view!r} is not one of {', '.join(VIEWS)}")
    encoder, card = load_model(checkpoint, device="cpu")
    if not card.per_view:
        view = None  # one graph serves both views
    elif view is None:
        raise InputError(checkpoint, "keeps batch-norm statistics per view: export one view at "
                                     "a time (view='uav' for photos, 'satellite' for map tiles)")
    card = card.replace(image_size=int(image_size or card.image_size))
    metadata = {
        CARD_KEY: card.to_dict(),
        "view": view,
        "mean": list(encoder.mean),
        "std": list(encoder.std),
        "input": "uint8 RGB NHWC (N, S, S, 3), resized as g2cl.model.images.resized_array; "
                 "normalisation (x / 255 - mean) / std, then g2cl.model.encoder.standardise, "
                 "inside the graph",
    }
    size = card.image_size
    wrapper = UInt8Encoder(encoder, view).eval()
    example = torch.zeros((1, size, size, 3), dtype=torch.uint8)
    with atomic_file(Path(out)) as temporary:
        with torch.no_grad(), warnings.catch_warnings():
            # The TorchScript exporter: it needs neither onnxscript nor a network connection,
            # and mobilenet/efficientnet/convnext trace without data-dependent control flow.
            # torch warns that it is deprecated; the parity test says whether it still works.
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(wrapper, (example,), temporary, input_names=[INPUT_NAME],
                              output_names=[OUTPUT_NAME], opset_version=OPSET,
                              dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
                              dynamo=False)
        model = onnx.load(temporary)
        for key, value in metadata.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, json.dumps(value)
        onnx.checker.check_model(model)
        onnx.save(model, temporary)
    return metadata
