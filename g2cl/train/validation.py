"""Validation during training: the 'val' views against every satellite tile."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..model.embed import embed_arrays
from ..model.encoder import Encoder
from ..search.metrics import recall_at_k, sdm_at_k
from ..search.retrieval import search
from .pairs import PairTables

VALIDATION_BATCH = 64


def validation_metrics(encoder: Encoder, tables: PairTables, cache: np.ndarray,
                       device: torch.device, progress: bool = False) -> dict[str, float]:
    """Recall@1, Recall@5 and SDM@1 of the validation UAV views (``tables.validates_on``)
    against every satellite tile of every location (distractors included), as DenseUAV's
    protocol ranks them."""
    queries = embed_arrays(encoder, cache, indices=tables.query_images, view="uav",
                           batch_size=VALIDATION_BATCH, device=device, progress=progress)
    gallery = embed_arrays(encoder, cache, indices=tables.gallery_images, view="satellite",
                           batch_size=VALIDATION_BATCH, device=device, progress=progress)
    depth = min(5, len(tables.gallery_images))
    found = search(queries, gallery, k=depth, device=device)
    ranked_rows = tables.gallery_rows[found.indices]
    recall = recall_at_k(ranked_rows, tables.query_rows, ks=sorted({1, depth}))
    sdm = sdm_at_k(tables.lonlat[ranked_rows], tables.lonlat[tables.query_rows], ks=(1,))
    return {"val_recall_1": recall[1], "val_recall_5": recall[depth] if depth == 5 else math.nan,
            "val_sdm_1": sdm[1]}
