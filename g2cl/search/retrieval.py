"""Exact top-K retrieval of query embeddings in a large gallery, in bounded memory.

The similarity is the cosine of L2-normalised embeddings (the same order as Euclidean distance).
The gallery is visited once, chunk by chunk, and each gallery chunk is scored against the
queries chunk by chunk, so memory holds one ``query_chunk x gallery_chunk`` block (plus the
running top-K of every query), never the full Q x G matrix. Everything is torch, so the same
code runs on a GPU by passing ``device="cuda"``.

Order and ties: higher score first and, among equal scores, the lower gallery index first,
whatever the chunk sizes or the device. Inside the search an item is a unique 64-bit key (the
float32 score mapped to an order-preserving integer in the high 32 bits, ``2**32 - 1 - index``
in the low 32), so merging partial top-K lists has one answer. Building keys for a whole block
costs several times a float ``topk``, so a block is reduced by a float ``topk`` of K + 1 and only
rows where the K-th and (K+1)-th scores tie, where ``topk`` may pick any of the tied items, are
re-ranked by keys.

Average precision needs every positive's 0-based position in the full ranking, which may lie far
beyond K: it is the number of gallery items ordered before the positive, counted block by block
(score above the positive's, or equal with a lower index). A positive's score is computed once,
before the pass, by a direct dot product and written over that pair's entry in every block,
because a matrix product of another shape may round the same dot product one ulp differently;
with one score per pair the top-K list and the positions cannot disagree.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

import numpy as np

from .topk import SearchResult, check_features, check_search, positives_from_labels

if TYPE_CHECKING:  # torch loads only where the torch backend runs
    import torch
    from numpy.typing import ArrayLike

__all__ = ["SearchResult", "positives_from_labels", "search"]


def search(
    query_features: np.ndarray | torch.Tensor,
    gallery_features: np.ndarray | torch.Tensor,
    k: int = 100,
    *,
    positives: ArrayLike | None = None,
    query_chunk: int = 2048,
    gallery_chunk: int = 32768,
    device: str | torch.device | None = None,
    backend: str | None = None,
) -> SearchResult:
    """Top-``k`` gallery items of every query by cosine similarity, exact, in bounded memory.

    ``query_features`` (Q, D) and ``gallery_features`` (G, D): numpy arrays or torch tensors
    (any float dtype; scored in float32). They are L2-normalised here, so raw embeddings are
    fine. ``k`` larger than G is reduced to G. ``positives`` (Q, P) int64 gallery indices padded
    with -1 (see :func:`positives_from_labels`) asks for their positions in the full ranking;
    each costs one comparison pass over every block (about a tenth of the matrix product on a
    CPU at D = 512).

    ``backend``: "torch" (:func:`g2cl.search.retrieval_torch.search_torch`: any ``device``, the
    positives) or "numpy" (the CPU, top-K only, no torch imported: the on-board path). By
    default torch wherever torch is already loaded, positives are asked for or a device is
    named, else numpy. The two agree on every rule above; their scores agree to float32
    rounding (about 1e-7), so an order can differ only between items whose scores tie that
    closely.

    Memory on ``device`` (default: the gallery's device) beyond the inputs: the normalised
    queries, one ``query_chunk x gallery_chunk`` float32 block (with positives, also a boolean
    mask of that shape), one normalised gallery chunk, and the running ``Q x k`` int64 keys:
    about 0.5 GB at the defaults for 10,000 queries. Raises ``ValueError`` for mismatched
    shapes, non-finite features or positives that are not gallery indices.
    """
    if backend is None:
        backend = "torch" if ("torch" in sys.modules or positives is not None
                              or (device is not None and str(device) != "cpu")) else "numpy"
    if backend == "torch":
        from .retrieval_torch import search_torch

        return search_torch(query_features, gallery_features, k, positives=positives,
                            query_chunk=query_chunk, gallery_chunk=gallery_chunk, device=device)
    if backend != "numpy":
        raise ValueError(f"backend must be 'torch' or 'numpy', not {backend!r}")
    if positives is not None:
        raise ValueError("the numpy backend gives no positions of positives: use torch")
    return _search_numpy(query_features, gallery_features, k, query_chunk, gallery_chunk)


def _as_array(features, name: str) -> np.ndarray:
    array = np.asarray(features)
    check_features(name, array.shape, np.issubdtype(array.dtype, np.floating), array.dtype)
    return array


def _unit_rows(features: np.ndarray, name: str, first_row: int) -> np.ndarray:
    """Rows scaled to unit length in float32; a row without a finite norm is an error."""
    rows = features.astype(np.float32)
    norms = np.linalg.norm(rows, axis=1, keepdims=True)
    finite = np.isfinite(norms).ravel()
    if not finite.all():
        row = first_row + int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{name} row {row} holds NaN or infinite values (or overflows float32)")
    return rows / np.maximum(norms, 1e-12)


def _best(scores: np.ndarray, items: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the ``k`` best (score descending, item ascending) of ``scores`` (R, W) whose
    items are ``items`` (R, W)."""
    if scores.shape[1] > k + 1:  # narrow to k + 1 candidates, then resolve ties exactly
        part = np.argpartition(-scores, k, axis=1)[:, : k + 1]
        narrowed = (np.take_along_axis(scores, part, 1), np.take_along_axis(items, part, 1))
        order = np.lexsort((narrowed[1], -narrowed[0]), axis=1)
        ranked = np.take_along_axis(narrowed[0], order, 1)
        tied = np.flatnonzero(ranked[:, k - 1] == ranked[:, k])
        top = [np.take_along_axis(column, order[:, :k], 1) for column in narrowed]
        for row in tied:  # the boundary score is shared: the lowest items among all ties win
            full = np.lexsort((items[row], -scores[row]))[:k]
            top[0][row], top[1][row] = scores[row, full], items[row, full]
        return top[0], top[1]
    order = np.lexsort((items, -scores), axis=1)[:, :k]
    return np.take_along_axis(scores, order, 1), np.take_along_axis(items, order, 1)


def _search_numpy(query_features, gallery_features, k: int, query_chunk: int,
                  gallery_chunk: int) -> SearchResult:
    queries = _as_array(query_features, "query_features")
    gallery = _as_array(gallery_features, "gallery_features")
    check_search(queries.shape, gallery.shape, k, query_chunk, gallery_chunk)
    k = min(k, len(gallery))
    queries = _unit_rows(queries, "query_features", 0)
    scores = np.empty((len(queries), 0), np.float32)
    items = np.empty((len(queries), 0), np.int64)
    for g0 in range(0, len(gallery), gallery_chunk):
        block = _unit_rows(gallery[g0:g0 + gallery_chunk], "gallery_features", g0)
        index = np.arange(g0, g0 + len(block), dtype=np.int64)
        for q0 in range(0, len(queries), query_chunk):
            rows = slice(q0, q0 + query_chunk)
            block_scores = queries[rows] @ block.T
            merged = _best(np.concatenate([scores[rows], block_scores], axis=1),
                           np.concatenate([items[rows], np.broadcast_to(index, block_scores.shape)],
                                          axis=1), k)
            if q0 == 0:
                new_scores, new_items = (np.empty((len(queries), merged[0].shape[1]), np.float32),
                                         np.empty((len(queries), merged[0].shape[1]), np.int64))
            new_scores[rows], new_items[rows] = merged
        scores, items = new_scores, new_items
    return SearchResult(items, scores)
