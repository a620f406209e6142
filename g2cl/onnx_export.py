"""A trained encoder as one ONNX file that a flight computer runs with onnxruntime, no torch.

The graph takes what a camera pipeline has at hand, uint8 RGB images in NHWC layout
``(N, S, S, 3)`` already squeezed to ``S x S`` as :func:`g2cl.data.resized_array` makes them
(decoding, the north-up turn and the resize stay outside: they are PIL operations, not tensor
ones), and does the rest inside: the cast to float, the backbone's mean/std normalisation, the
network and the L2 normalisation. The batch dimension is dynamic; ``S`` is fixed, the training
image size, because the network was trained at that scale.

The model's metadata (``metadata_props``) records what a user of the file needs without the
checkpoint: the checkpoint's sha256 (a gallery is tied to it), the backbone, the image size, the
embedding dimension, the training temperature, whether it was trained north-up, the DenseUAV
setting, and the normalisation constants (informative only: they are inside the graph).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from geotiles.errors import InputError
from geotiles.outputs import atomic_file

INPUT_NAME, OUTPUT_NAME = "images", "embeddings"
OPSET = 17
# Metadata keys whose values are JSON, parsed back by :func:`read_onnx_metadata`.
METADATA_KEYS = ("checkpoint_sha256", "backbone", "image_size", "embed_dim", "tau", "north_up",
                 "setting", "mean", "std", "input")
# Added later: an export without them selected no scales or altitudes.
# "view": the one view a per-view model was exported for (g2cl.model.VIEWS); null where the
# views share their batch-norm statistics and the graph embeds both alike.
OPTIONAL_KEYS = ("scales", "altitudes", "photometric", "view")


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def checkpoint_file(path: str | os.PathLike) -> Path:
    """The file a checkpoint argument names: a run directory means its last.pt (as
    :func:`g2cl.checkpoint.load_checkpoint` reads it)."""
    path = Path(path)
    return path / "last.pt" if path.is_dir() else path


class UInt8Encoder(nn.Module):
    """uint8 (N, S, S, 3) RGB -> unit-norm float32 embeddings, the preprocessing in the graph."""

    def __init__(self, encoder, view: str | None = None):
        super().__init__()
        self.encoder = encoder
        self.view = view
        mean = torch.tensor(encoder.mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(encoder.std, dtype=torch.float32).view(1, 3, 1, 1)
        # (x / 255 - mean) / std as one multiply-add: x * (1 / (255 std)) - mean / std.
        self.register_buffer("scale", 1.0 / (255.0 * std))
        self.register_buffer("offset", mean / std)

    def forward(self, images):
        x = images.permute(0, 3, 1, 2).to(torch.float32)
        # standardise, backbone (its batch norms at the view's statistics), projection, L2
        return self.encoder(x * self.scale - self.offset, view=self.view)


def export_onnx(checkpoint: str | os.PathLike, out: str | os.PathLike, *,
                image_size: int | None = None, view: str | None = None) -> dict:
    """Write the encoder of ``checkpoint`` to ``out`` (atomically); returns the metadata written.

    ``view``: for a model with per-view batch norm, the view the graph embeds ("uav" for a UAV's
    photos, "satellite" for map tiles), one graph per view; a shared model embeds both alike and
    needs none."""
    import onnx

    from .checkpoint import load_encoder
    from .model import VIEWS

    if view is not None and view not in VIEWS:  # before loading and tracing
        raise InputError(None, f"view {view!r} is not one of {', '.join(VIEWS)}")
    source = checkpoint_file(checkpoint)
    encoder, config = load_encoder(source, device="cpu")
    if config.batch_norm == "shared":
        view = None  # one graph serves both views
    elif view is None:
        raise InputError(source, "keeps batch-norm statistics per view: export one view at a "
                                 "time, 'uav' for photos or 'satellite' for map tiles (--view)")
    size = image_size or config.image_size or encoder.input_size
    metadata = {
        "checkpoint_sha256": file_sha256(source),
        "backbone": config.backbone,
        "image_size": int(size),
        "embed_dim": int(encoder.embed_dim),
        "tau": float(config.tau),
        "north_up": bool(config.north_up),
        "setting": config.setting,
        "scales": None if config.scales is None else list(config.scales),
        "altitudes": None if config.altitudes is None else list(config.altitudes),
        "mean": list(encoder.mean),
        "std": list(encoder.std),
        "photometric": encoder.photometric,
        "view": view,
        "input": "uint8 RGB NHWC (N, S, S, 3), resized as g2cl.data.resized_array; "
                 "normalisation (x / 255 - mean) / std, then g2cl.model.standardise, inside the graph",
    }
    wrapper = UInt8Encoder(encoder, view).eval()
    example = torch.zeros((1, size, size, 3), dtype=torch.uint8)
    out = Path(out)
    with atomic_file(out) as temporary:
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


def read_onnx_metadata(path: str | os.PathLike) -> dict:
    """The g2cl metadata of an exported encoder; InputError for a file that is not one."""
    import onnx

    try:
        model = onnx.load(os.fspath(path), load_external_data=False)
        props = {entry.key: entry.value for entry in model.metadata_props}
        metadata = {key: json.loads(props[key]) for key in METADATA_KEYS}
        metadata.update({key: json.loads(props.get(key, "null")) for key in OPTIONAL_KEYS})
    except KeyError as exc:
        raise InputError(path, f"not a g2cl encoder export (metadata {exc} missing)") from None
    except Exception as exc:  # noqa: BLE001 - protobuf and onnx raise many types for damage
        raise InputError(path, f"not a readable ONNX model ({type(exc).__name__})") from None
    return metadata


class OnnxEncoder:
    """An exported encoder under onnxruntime: :meth:`embed` of uint8 NHWC batches."""

    def __init__(self, path: str | os.PathLike, *, threads: int | None = None):
        import onnxruntime

        self.path = Path(path)
        self.metadata = read_onnx_metadata(path)
        options = onnxruntime.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
        try:
            self.session = onnxruntime.InferenceSession(
                os.fspath(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own untyped errors
            raise InputError(path, f"onnxruntime cannot load it ({str(exc).splitlines()[0][:160]})"
                             ) from None

    @property
    def image_size(self) -> int:
        return int(self.metadata["image_size"])

    def embed(self, images: np.ndarray, view: str | None = None) -> np.ndarray:
        """(N, D) float32 embeddings of uint8 (N, S, S, 3) images, of ``view`` where the caller
        knows it: an export of one view (a per-view model's) refuses the other."""
        exported = self.metadata.get("view")
        if exported is not None and view is not None and view != exported:
            raise InputError(self.path, f"embeds {exported} images only (one view of a per-view "
                                        f"model); export the {view} view for these")
        images = np.ascontiguousarray(images, dtype=np.uint8)
        return self.session.run([OUTPUT_NAME], {INPUT_NAME: images})[0]
