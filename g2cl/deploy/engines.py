"""One interface to embed image files with a trained encoder, through torch or onnxruntime.

A model argument is a checkpoint, a training run folder, a pipeline run folder or an exported
``.onnx`` file (:func:`g2cl.model.checkpoint.model_file`); the file says which engine runs it: an
``.onnx`` file runs under onnxruntime (no torch is imported), a checkpoint under torch. Each
carries the model's card (:mod:`g2cl.model.card`): the settings inference needs and the
checkpoint's sha256, which ties a gallery to the network that embedded it. A checkpoint asked to
run under onnxruntime is exported to a temporary file first (a few seconds); export once with
``g2cl export`` to skip that.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from geotiles.errors import InputError

from ..model.card import VIEWS, ModelCard
from ..model.checkpoint import is_onnx, model_file

if TYPE_CHECKING:  # torch loads with a checkpoint, never with an ONNX model
    from numpy.typing import ArrayLike

    from ..model.encoder import Encoder

ENGINES = ("torch", "onnx")


@dataclass
class Engine:
    """A loaded encoder: its card, what runs it (``kind``: "torch" or "onnx"; ``runner``: the
    torch Encoder or a :class:`g2cl.deploy.onnx.OnnxEncoder`), on which ``device``, and the
    model file it came from (None for an encoder held in memory)."""

    kind: str
    card: ModelCard
    runner: object
    device: str = "cpu"
    source: Path | None = None

    @classmethod
    def from_encoder(cls, encoder: Encoder, card: ModelCard, device: str = "cpu") -> Engine:
        """An engine of a torch encoder held in memory (a notebook, a test), with its card."""
        return cls("torch", card, encoder, device)

    def embed_files(self, paths: Iterable[str | os.PathLike], *, headings: ArrayLike | None = None,
                    batch_size: int = 64, progress: bool = False,
                    view: str | None = None) -> np.ndarray:
        """(N, D) float32 embeddings of image files, each decoded and resized exactly as in
        training (:func:`g2cl.model.images.load_resized`), turned north-up by its heading (NaN:
        as is). ``view``: what the files are, "satellite" (tiles) or "uav" (photos, frames); a
        model with per-view batch norm needs it, the others embed both alike."""
        size = self.card.image_size
        if self.kind == "torch":
            from ..model.embed import embed_images

            return embed_images(self.runner, paths, image_size=size, headings=headings,
                                batch_size=batch_size, device=self.device,
                                progress=progress, view=view).numpy()
        from tqdm import tqdm

        from ..model.images import load_resized_rows

        paths = list(paths)
        headings = np.full(len(paths), np.nan) if headings is None else np.asarray(headings, float)
        chunks = [np.empty((0, self.card.embed_dim), np.float32)]
        for start in tqdm(range(0, len(paths), batch_size), disable=not progress, desc="embed",
                          leave=False):
            rows = range(start, min(start + batch_size, len(paths)))
            chunks.append(self.runner.embed(load_resized_rows(
                [paths[row] for row in rows], size, headings[rows]), view=view))
        return np.concatenate(chunks)


def load_engine(model: str | os.PathLike, kind: str | None = None, *, device: str = "cpu",
                image_size: int | None = None, threads: int | None = None) -> Engine:
    """The encoder of ``model`` (a checkpoint, a training or pipeline run folder, or an .onnx
    export) under ``kind``: by default onnxruntime for an .onnx file and torch otherwise; "onnx"
    with a checkpoint exports it first.

    ``image_size`` replaces a checkpoint's training size; an export has its size fixed in the
    graph, so another size is an error there. ``threads``: onnxruntime's intra-op threads.
    """
    if kind is not None and kind not in ENGINES:
        raise InputError(None, f"engine {kind!r} is not one of {', '.join(ENGINES)}")
    source = model_file(model)
    if is_onnx(source):
        if kind == "torch":
            raise InputError(source, "is an ONNX export, which runs under onnxruntime; give the "
                                     "checkpoint to run the model under torch")
        return _onnx_engine(source, image_size, threads)
    if kind == "onnx":
        return _exported_engine(source, image_size, threads)
    from ..model.checkpoint import load_model

    encoder, card = load_model(source, device=device)
    if image_size is not None:
        card = card.replace(image_size=int(image_size))
    return Engine("torch", card, encoder, device, source)


def _onnx_engine(source: Path, image_size: int | None, threads: int | None) -> Engine:
    from .onnx import OnnxEncoder

    runner = OnnxEncoder(source, threads=threads)
    if image_size is not None and image_size != runner.card.image_size:
        raise InputError(source, f"was exported for {runner.card.image_size} px images, not "
                                 f"{image_size}; export it again at that size")
    return Engine("onnx", runner.card, runner, "cpu", source)


def _exported_engine(source: Path, image_size: int | None, threads: int | None) -> Engine:
    """A checkpoint exported to ONNX in a temporary folder, then run by onnxruntime (one graph
    per view for a model with per-view batch norm)."""
    from ..model.checkpoint import checkpoint_card, read_checkpoint
    from .export import export_onnx

    # Only its batch-norm mode is read here (the sizes are the export's business).
    per_view = checkpoint_card(read_checkpoint(source), 1, 1).per_view
    with tempfile.TemporaryDirectory(prefix="g2cl-onnx-") as folder:
        # The sessions hold the models in memory, so the files may go with the folder.
        views = VIEWS if per_view else (None,)
        engines = {}
        for view in views:
            path = Path(folder) / f"{view or 'encoder'}.onnx"
            export_onnx(source, path, image_size=image_size, view=view)
            engines[view] = _onnx_engine(path, None, threads)
    engine = engines[VIEWS[1] if per_view else None]
    if per_view:
        engine = replace(engine, runner=ViewRunners({v: e.runner for v, e in engines.items()}))
    return replace(engine, source=source)


class ViewRunners:
    """The ONNX graphs of a per-view model, one per view, behind one ``embed``."""

    def __init__(self, runners: dict):
        self.runners = runners

    def embed(self, images: np.ndarray, view: str | None = None) -> np.ndarray:
        if view not in self.runners:
            raise InputError(None, "this model normalises tiles and photos apart (per-view batch "
                                   f"norm): embed with view one of {', '.join(self.runners)}")
        return self.runners[view].embed(images, view=view)
