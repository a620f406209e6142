"""Approximate search for galleries of millions of tiles: a faiss index proposes candidates, which
are re-scored exactly; its Recall@1 against exact search is measured when it is built."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from geotiles.errors import InputError

from .retrieval import SearchResult, search

if TYPE_CHECKING:  # faiss loads only where a gallery has an index
    import faiss

FAISS_KINDS = ("ivfpq", "hnsw")
FAISS_CANDIDATES = 100
RECALL_QUERIES = 1000
# Noise added to gallery vectors to make the recall queries: a norm of 0.5 puts the true tile at
# a cosine of about 0.9, the range where a trained encoder's UAV views meet their tiles.
RECALL_NOISE_NORM = 0.5


def build_faiss(features: np.ndarray, kind: str, *, seed: int = 0) -> faiss.Index:
    """An approximate inner-product index of the unit rows of ``features`` (float32)."""
    import faiss

    count, dim = features.shape
    if kind == "hnsw":
        index = faiss.IndexHNSWFlat(dim, 32, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = 80
        index.hnsw.efSearch = 128
    elif kind == "ivfpq":
        # sqrt(G) lists (1,000 for a million tiles), trained on 64 points per list: faiss'
        # k-means cost grows with lists x sample, and 4 sqrt(G) lists trained on 256 points each
        # took far too long on two CPU cores. Sub-quantizers of 8 bits over 16 dimensions each
        # (1280-D -> 80 bytes a vector); candidates are re-scored exactly, so PQ only ranks them.
        lists = int(max(1, min(np.sqrt(count), count // 39)))
        parts = next(m for m in (dim // 16, dim // 8, dim // 4, dim // 2, dim, 1) if m and dim % m == 0)
        bits = 8 if count >= 39 * 256 else max(1, int(np.log2(max(2, count // 39))))
        quantizer = faiss.IndexFlatIP(dim)
        index = faiss.IndexIVFPQ(quantizer, dim, lists, parts, bits, faiss.METRIC_INNER_PRODUCT)
        rng = np.random.default_rng(seed)
        sample = features[np.sort(rng.choice(count, min(count, max(64 * lists, 10_000)),
                                             replace=False))]
        index.train(np.ascontiguousarray(sample, dtype=np.float32))
        index.nprobe = min(lists, 32)
    else:
        raise InputError(None, f"faiss index {kind!r} is not one of {', '.join(FAISS_KINDS)}")
    for start in range(0, count, 100_000):
        index.add(np.ascontiguousarray(features[start:start + 100_000], dtype=np.float32))
    return index


def faiss_candidates(index: faiss.Index, queries: np.ndarray, depth: int) -> np.ndarray:
    """(Q, depth) gallery rows proposed by faiss, -1 where it found fewer."""
    _, rows = index.search(np.ascontiguousarray(queries, dtype=np.float32), depth)
    return rows


def rescore(queries: np.ndarray, embeddings: np.ndarray, candidates: np.ndarray,
            k: int) -> SearchResult:
    """The top ``k`` of each query's candidates by exact cosine (ties: lower gallery row first)."""
    queries = queries / np.linalg.norm(queries, axis=1, keepdims=True).clip(1e-12)
    valid = candidates >= 0
    rows = np.where(valid, candidates, 0)
    vectors = embeddings[rows].astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=2, keepdims=True).clip(1e-12)
    scores = np.einsum("qd,qcd->qc", queries.astype(np.float32), vectors)
    scores = np.where(valid, scores, -np.inf)
    order = np.lexsort((rows, -scores), axis=1)[:, :k]
    top_rows = np.take_along_axis(rows, order, axis=1)
    return SearchResult(top_rows.astype(np.int64), np.take_along_axis(scores, order, axis=1))


def recall_at_1(index: faiss.Index, features: np.ndarray, *, queries: int = RECALL_QUERIES,
                seed: int = 0) -> tuple[float, int]:
    """Recall@1 of the faiss index (after exact re-scoring) against exact search, on
    ``queries`` gallery vectors with noise of norm RECALL_NOISE_NORM: (recall, query count)."""
    rng = np.random.default_rng(seed)
    count, dim = features.shape
    picked = np.sort(rng.choice(count, min(count, queries), replace=False))
    noise = rng.standard_normal((len(picked), dim)).astype(np.float32)
    noise *= RECALL_NOISE_NORM / np.linalg.norm(noise, axis=1, keepdims=True)
    probe = features[picked].astype(np.float32) + noise
    exact = search(probe, features, 1).indices[:, 0]
    approximate = rescore(probe, features, faiss_candidates(index, probe, FAISS_CANDIDATES), 1)
    return float(np.mean(approximate.indices[:, 0] == exact)), len(picked)
