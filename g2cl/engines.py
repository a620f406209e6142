"""One interface to embed image files with a trained encoder, through torch or onnxruntime.

A model argument is a checkpoint (a file or a run directory) or an exported ``.onnx`` file
(:mod:`g2cl.onnx_export`). Both carry the checkpoint's sha256, which ties a gallery to the
network that embedded it, and the settings inference needs (image size, temperature, north-up).
A checkpoint asked to run under onnxruntime is exported to a temporary file first (a few
seconds); export once with ``g2cl export`` to skip that.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from geotiles.errors import InputError

from .queries import Selection

ENGINES = ("torch", "onnx")


@dataclass
class Engine:
    """A loaded encoder: what it is and how to run it."""

    kind: str  # "torch" | "onnx"
    checkpoint_sha256: str
    backbone: str
    image_size: int
    embed_dim: int
    tau: float
    north_up: bool
    selection: Selection  # the tiles and views the model was trained and validated on
    runner: object  # the torch Encoder or a g2cl.onnx_export.OnnxEncoder
    device: str = "cpu"

    def embed_files(self, paths, *, headings=None, batch_size: int = 64,
                    progress: bool = False, view: str | None = None) -> np.ndarray:
        """(N, D) float32 embeddings of image files, each decoded and resized exactly as in
        training (:func:`g2cl.data.load_resized`), turned north-up by its heading (NaN: as is).
        ``view``: what the files are, "satellite" (tiles) or "uav" (photos, frames); a model
        with per-view batch norm needs it, the others embed both alike (exports are of those)."""
        if self.kind == "torch":
            from .data import embed_images

            return embed_images(self.runner, paths, image_size=self.image_size, headings=headings,
                                batch_size=batch_size, device=self.device,
                                progress=progress, view=view).numpy()
        from tqdm import tqdm

        from .data import load_resized

        paths = list(paths)
        headings = np.full(len(paths), np.nan) if headings is None else np.asarray(headings, float)
        chunks = [np.empty((0, self.embed_dim), np.float32)]
        for start in tqdm(range(0, len(paths), batch_size), disable=not progress, desc="embed",
                          leave=False):
            rows = range(start, min(start + batch_size, len(paths)))
            chunks.append(self.runner.embed(np.stack(
                [load_resized(paths[row], self.image_size, headings[row]) for row in rows]),
                view=view))
        return np.concatenate(chunks)


def load_engine(model: str | os.PathLike, kind: str = "torch", *, device: str = "cpu",
                image_size: int | None = None, threads: int | None = None) -> Engine:
    """The encoder of ``model`` (checkpoint, run directory or .onnx export) under ``kind``.

    ``image_size`` overrides a checkpoint's training size; an export has its size fixed in the
    graph, so another size is an error there. ``threads``: onnxruntime's intra-op threads.
    """
    from .onnx_export import OnnxEncoder, checkpoint_file, export_onnx, file_sha256

    if kind not in ENGINES:
        raise InputError(None, f"engine {kind!r} is not one of {', '.join(ENGINES)}")
    model = Path(model)
    if model.suffix.lower() == ".onnx":
        if kind != "onnx":
            raise InputError(model, "is an ONNX export: use --engine onnx, or give the checkpoint")
        if not model.is_file():
            raise InputError(model, "ONNX model not found")
        runner = OnnxEncoder(model, threads=threads)
        meta = runner.metadata
        if image_size is not None and image_size != meta["image_size"]:
            raise InputError(model, f"was exported for {meta['image_size']} px images, not "
                                    f"{image_size}; export again with --image-size {image_size}")
        return Engine("onnx", meta["checkpoint_sha256"], meta["backbone"], int(meta["image_size"]),
                      int(meta["embed_dim"]), float(meta["tau"]), bool(meta["north_up"]),
                      Selection(meta["setting"], _tuple(meta["scales"]), _tuple(meta["altitudes"])),
                      runner)
    if kind == "onnx":
        from .checkpoint import load_checkpoint
        from .model import VIEWS

        per_view = load_checkpoint(checkpoint_file(model))["config"].batch_norm == "per-view"
        with tempfile.TemporaryDirectory(prefix="g2cl-onnx-") as folder:
            # The sessions hold the models in memory, so the files may go with the folder.
            if not per_view:
                export_onnx(model, Path(folder) / "encoder.onnx", image_size=image_size)
                return load_engine(Path(folder) / "encoder.onnx", "onnx", threads=threads)
            engines = {}
            for view in VIEWS:  # one graph per view
                export_onnx(model, Path(folder) / f"{view}.onnx", image_size=image_size, view=view)
                engines[view] = load_engine(Path(folder) / f"{view}.onnx", "onnx", threads=threads)
            return replace(engines["uav"],
                           runner=ViewRunners({view: e.runner for view, e in engines.items()}))
    from .checkpoint import load_encoder

    source = checkpoint_file(model)
    encoder, config = load_encoder(source, device=device)
    size = image_size or config.image_size or encoder.input_size
    return Engine("torch", file_sha256(source), config.backbone, int(size), int(encoder.embed_dim),
                  float(config.tau), bool(config.north_up), Selection.of(config), encoder, device)


class ViewRunners:
    """The ONNX graphs of a per-view model, one per view, behind one ``embed``."""

    def __init__(self, runners: dict):
        self.runners = runners

    def embed(self, images: np.ndarray, view: str | None = None) -> np.ndarray:
        if view not in self.runners:
            raise InputError(None, "this model normalises tiles and photos apart (per-view batch "
                                   f"norm): embed with view one of {', '.join(self.runners)}")
        return self.runners[view].embed(images, view=view)


def _tuple(values):
    return None if values is None else tuple(values)
