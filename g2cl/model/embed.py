"""Embedding images with a torch encoder: normalisation, batches on a device, files decoded in a
thread while the encoder works."""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch import Tensor

from .backbones import autocast_dtype
from .encoder import Encoder
from .folding import inference_module
from .images import _headings, check_image_files, load_resized_rows


def normalise(images: Tensor, mean: Sequence[float], std: Sequence[float]) -> Tensor:
    """uint8 (N, 3, S, S) or float in [0, 1] -> float normalised with the backbone's statistics."""
    if images.dtype == torch.uint8:
        images = images.float() / 255.0
    mean_t = torch.tensor(mean, dtype=images.dtype, device=images.device)[:, None, None]
    std_t = torch.tensor(std, dtype=images.dtype, device=images.device)[:, None, None]
    return (images - mean_t) / std_t


def _device_autocast(device: torch.device, encoder: Encoder):
    dtype = autocast_dtype(device, encoder.backbone_name)
    return torch.autocast(device.type, dtype=dtype, enabled=dtype is not None)


@torch.no_grad()
def embed_arrays(encoder: Encoder, images: np.ndarray, *, batch_size: int = 64,
                 device: str | torch.device = "cpu", indices: np.ndarray | None = None,
                 progress: bool = False, view: str | None = None) -> Tensor:
    """Embeddings (N, D) float32 on the CPU of uint8 (M, S, S, 3) images (``indices`` of them),
    all of one ``view`` (g2cl.model.encoder.VIEWS; needed by an encoder with per-view batch norm).
    Embedded by the encoder's copy with its batch norms folded (:mod:`g2cl.model.folding`)."""
    from tqdm import tqdm

    device = torch.device(device)
    was_training = encoder.training
    encoder.eval()
    runner = inference_module(encoder, view)
    order = np.arange(len(images)) if indices is None else np.asarray(indices)
    chunks = []
    try:
        for start in tqdm(range(0, len(order), batch_size), disable=not progress, desc="embed",
                          leave=False):
            batch = torch.from_numpy(np.ascontiguousarray(images[order[start:start + batch_size]]))
            batch = normalise(batch.to(device).permute(0, 3, 1, 2), encoder.mean, encoder.std)
            with _device_autocast(device, encoder):
                chunks.append(runner(batch, view=view).float().cpu())
    finally:
        encoder.train(was_training)
    if not chunks:
        return torch.empty((0, encoder.embed_dim))
    return torch.cat(chunks)


@torch.no_grad()
def embed_images(encoder: Encoder, paths: Sequence[str | os.PathLike], *, image_size: int | None,
                 headings: Sequence[float] | None = None, batch_size: int = 64,
                 device: str | torch.device = "cpu", progress: bool = False,
                 view: str | None = None) -> Tensor:
    """Embeddings (N, D) float32 on the CPU of image files, in eval mode; decoding the next
    batch (in a thread) overlaps the encoder's work on this one. ``headings``: per image, the
    bearing to turn it north-up by (NaN: as it is). ``view``: as :func:`embed_arrays`."""
    from tqdm import tqdm

    size = image_size or encoder.input_size
    paths = list(paths)
    headings = _headings(headings, len(paths))
    batches = [range(start, min(start + batch_size, len(paths))) for start in range(0, len(paths), batch_size)]
    if not batches:
        return torch.empty((0, encoder.embed_dim))

    def decode(rows):
        return load_resized_rows([paths[row] for row in rows], size, headings[rows], checked=True)

    def submit(pool, rows):
        # Here, not in the thread: a FIFO opened there would block it, and the pool's exit
        # would wait for it forever (SIGTERM and Ctrl-C included).
        check_image_files(paths[row] for row in rows)
        return pool.submit(decode, rows)

    chunks = []
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = submit(pool, batches[0])
        for number in tqdm(range(len(batches)), disable=not progress, desc="embed", leave=False):
            arrays = pending.result()
            if number + 1 < len(batches):
                pending = submit(pool, batches[number + 1])
            chunks.append(embed_arrays(encoder, arrays, batch_size=batch_size, device=device,
                                       view=view))
    return torch.cat(chunks)
