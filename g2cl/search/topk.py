"""What a top-K search returns (:class:`SearchResult`), the positives it may be asked to place
(:func:`positives_from_labels`), and the checks every backend of :mod:`g2cl.search.retrieval`
makes before any work."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the numpy backend runs without torch
    import torch
    from numpy.typing import ArrayLike


@dataclass
class SearchResult:
    """Top-K answer of :func:`search`, as numpy arrays.

    ``indices`` (Q, K) int64 gallery indices and ``scores`` (Q, K) float32 cosine similarities,
    best first. ``positive_positions`` (Q, P) int64: for each query's positives (as passed to
    :func:`search`, -1 padding kept as -1) the 0-based position in the query's full ranking of
    the whole gallery, i.e. how many gallery items rank before it; ``None`` when no positives
    were given.
    """

    indices: np.ndarray
    scores: np.ndarray
    positive_positions: np.ndarray | None = None


def positives_from_labels(query_labels: ArrayLike, gallery_labels: ArrayLike) -> np.ndarray:
    """Gallery indices sharing each query's label, as a (Q, P) int64 array padded with -1.

    P is the largest number of gallery items of any one label among the queries; each row lists
    its positives in increasing gallery index. A query whose label is not in the gallery gets a
    row of -1 only. Labels may be integers or strings (location ids), anything np.unique sorts.
    """
    query_labels = np.asarray(query_labels)
    labels, gallery_codes = np.unique(np.asarray(gallery_labels), return_inverse=True)
    if len(labels) == 0:
        return np.full((len(query_labels), 0), -1, dtype=np.int64)
    grouped = np.argsort(gallery_codes, kind="stable")  # gallery indices by label, ascending
    counts = np.bincount(gallery_codes, minlength=len(labels))
    starts = np.cumsum(counts) - counts
    code = np.minimum(np.searchsorted(labels, query_labels), len(labels) - 1)
    row_counts = np.where(labels[code] == query_labels, counts[code], 0)
    width = int(row_counts.max(initial=0))
    column = np.arange(width)
    take = np.minimum(starts[code][:, None] + column, len(grouped) - 1)
    return np.where(column < row_counts[:, None], grouped[take], -1).astype(np.int64)


def check_features(name: str, shape: tuple[int, ...], floating: bool,
                   dtype: np.dtype | torch.dtype) -> None:
    """Refuse features that are not a 2-D (items, dimensions) array of floats."""
    if len(shape) != 2:
        raise ValueError(f"{name} must be a 2-D (items, dimensions) array, not {tuple(shape)}")
    if not floating:
        raise ValueError(f"{name} must hold floating-point features, not {dtype}")


def check_search(query_shape: tuple[int, ...], gallery_shape: tuple[int, ...], k: int,
                 query_chunk: int, gallery_chunk: int) -> None:
    """The checks both backends make before any work."""
    if k < 1:
        raise ValueError(f"k must be at least 1, not {k}")
    if query_chunk < 1 or gallery_chunk < 1:
        raise ValueError("query_chunk and gallery_chunk must be at least 1")
    if query_shape[1] != gallery_shape[1]:
        raise ValueError(f"query features have {query_shape[1]} dimensions, gallery features "
                         f"{gallery_shape[1]}")
    if gallery_shape[0] == 0:
        raise ValueError("the gallery is empty")
    if gallery_shape[0] > 0xFFFFFFFF:
        raise ValueError(f"a gallery of {gallery_shape[0]} items exceeds the 2**32 - 1 keys can "
                         "hold")
