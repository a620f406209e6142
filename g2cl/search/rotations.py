"""Retrieval under heading doubt: each view embedded at several bearings, each tile scored by its
best one. Nothing changes in the gallery: only the queries are embedded more than once.

The merge is exact: a tile in the top ``k`` by its best score is in the top ``k`` of the bearing
that gives that score, so searching each bearing for ``k`` and keeping each tile's best score
gives the same top ``k`` as scoring every tile at every bearing. Ties keep the search's own
order: higher score first, then the lower gallery row.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from .topk import SearchResult

if TYPE_CHECKING:
    from ..model.protocols import Embedder


def hypothesis_bias(log_weights: Sequence[np.ndarray], width: int,
                    temperature: float) -> np.ndarray:
    """(Q, width) score offsets from per-query log prior weights (padded bearings repeat the
    first's), at the softmax ``temperature`` the scores are read at."""
    out = np.zeros((len(log_weights), width))
    for row, weights in enumerate(log_weights):
        out[row, :len(weights)] = weights - np.max(weights)
        out[row, len(weights):] = out[row, 0]
    return out * temperature


def embed_hypotheses(engine: Embedder, paths: Sequence[str | os.PathLike],
                     bearings: Sequence[np.ndarray], *, batch_size: int = 64,
                     progress: bool = False, view: str = "uav") -> np.ndarray:
    """(N, R, D) embeddings of each image at each of its bearings (``bearings[i]``: image i's,
    NaN: as it is); images with fewer than R bearings repeat their first (a repeat never wins
    a maximum it would not win anyway). One embedding pass over all (image, bearing) pairs."""
    counts = np.array([len(b) for b in bearings])
    rows = np.repeat(np.arange(len(paths)), counts)
    flat = np.concatenate([np.asarray(b, np.float64) for b in bearings]) if len(paths) else (
        np.empty(0))
    features = engine.embed_files([paths[row] for row in rows], headings=flat,
                                  batch_size=batch_size, progress=progress, view=view)
    width = int(counts.max()) if len(counts) else 1
    out = np.empty((len(paths), width, features.shape[1]), np.float32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for image, (start, count) in enumerate(zip(starts, counts)):
        out[image, :count] = features[start:start + count]
        out[image, count:] = features[start]
    return out


def search_hypotheses(search: Callable[[np.ndarray, int], SearchResult], features: np.ndarray,
                      k: int, bias: np.ndarray | None = None) -> tuple[SearchResult, np.ndarray]:
    """Top-``k`` of each query scored by its best bearing. ``search(queries, k)``: any top-k
    search of (Q, D) queries (exact, faiss, within a radius); ``features`` (Q, R, D); ``bias``
    (Q, R): added to every score of that query at that bearing (a log prior times the
    temperature), 0 by default.

    Returns (the merged result, (Q,) the bearing index that gave each query's top-1)."""
    found = [search(np.ascontiguousarray(features[:, r]), k) for r in range(features.shape[1])]
    if len(found) == 1:
        return found[0], np.zeros(len(features), np.int64)
    if bias is None:
        bias = np.zeros(features.shape[:2])
    indices = np.concatenate([f.indices for f in found], axis=1)
    scores = np.concatenate([f.scores + np.asarray(bias, np.float32)[:, [r]]
                             for r, f in enumerate(found)], axis=1).astype(np.float32)
    bearing = np.repeat(np.arange(len(found)), [f.indices.shape[1] for f in found])
    depth = min(k, found[0].indices.shape[1])
    out_indices = np.empty((len(features), depth), np.int64)
    out_scores = np.empty((len(features), depth), np.float32)
    best = np.empty(len(features), np.int64)
    for q in range(len(features)):
        order = np.lexsort((indices[q], -scores[q]))  # best score first, then lower row
        rows = indices[q][order]
        _, first = np.unique(rows, return_index=True)  # each tile's best entry
        keep = order[np.sort(first)][:depth]
        out_indices[q], out_scores[q] = indices[q][keep], scores[q][keep]
        best[q] = bearing[keep[0]]
    return SearchResult(out_indices, out_scores), best


def candidate_rows(search: Callable[[np.ndarray, int], SearchResult], features: np.ndarray,
                   k: int, bias: np.ndarray | None = None) -> np.ndarray:
    """(Q, C) gallery rows to register each query against, -1 where a row has fewer: its top
    ``k`` by the best bearing (:func:`search_hypotheses`), then the top ``ceil(k / 2)`` of each
    bearing its prior doubts (a bias below the query's best: a reversed compass) that are not
    among them. Registration decides the heading, so a doubted bearing still proposes its own
    best tiles rather than only those that beat the prior's penalty."""
    merged, _ = search_hypotheses(search, features, k, bias)
    if features.shape[1] == 1 or bias is None:
        return merged.indices
    bias = np.asarray(bias)
    doubted = bias < bias.max(axis=1, keepdims=True)
    extra = -(-k // 2)
    found = {r: search(np.ascontiguousarray(features[:, r]), extra).indices
             for r in range(features.shape[1]) if doubted[:, r].any()}
    out = np.full((len(features), k + extra * len(found)), -1, np.int64)
    for q in range(len(features)):
        rows = list(merged.indices[q])
        for r, top in found.items():
            if doubted[q, r]:
                rows += [row for row in top[q] if row not in rows]
        out[q, :len(rows)] = rows
    return out


def best_over_hypotheses(similarities: Callable[[np.ndarray], np.ndarray],
                         features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elementwise best of ``similarities(features[:, r])`` ((Q, N) scores) over the bearings
    r; returns (the best scores, (Q, N) the bearing index giving each)."""
    best = similarities(np.ascontiguousarray(features[:, 0]))
    which = np.zeros(best.shape, np.int64)
    for r in range(1, features.shape[1]):
        scores = similarities(np.ascontiguousarray(features[:, r]))
        better = scores > best
        best = np.where(better, scores, best)
        which[better] = r
    return best, which
