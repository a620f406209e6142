"""The torch implementation of exact top-K retrieval (:func:`g2cl.search.retrieval.search`):
chunked matrix products on any device, unique 64-bit keys for ties, and the full-ranking
positions of each query's positives for AP. See :mod:`g2cl.search.retrieval` for the rules."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from .topk import SearchResult, check_features, check_search

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

_LOW_32 = 0xFFFFFFFF
_MAGNITUDE_BITS = 0x7FFFFFFF


def _as_tensor(features, name: str) -> torch.Tensor:
    tensor = torch.as_tensor(features)
    check_features(name, tuple(tensor.shape), tensor.is_floating_point(), tensor.dtype)
    return tensor


def _score_keys(scores: torch.Tensor, gallery_index: torch.Tensor) -> torch.Tensor:
    """Unique int64 keys whose order is (score descending, gallery index ascending)."""
    # Adding +0.0 turns -0.0 into +0.0, which would otherwise get a key below +0.0.
    bits = (scores + 0.0).contiguous().view(torch.int32)
    ordered = torch.where(bits < 0, bits ^ _MAGNITUDE_BITS, bits).to(torch.int64)
    return (ordered << 32) | (_LOW_32 - gallery_index)


def _decode_keys(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    ordered = (keys >> 32).to(torch.int32)
    bits = torch.where(ordered < 0, ordered ^ _MAGNITUDE_BITS, ordered)
    return _LOW_32 - (keys & _LOW_32), bits.view(torch.float32)


def _normalised(features: torch.Tensor, name: str, rows, device) -> torch.Tensor:
    """Rows scaled to unit length in float32 on ``device``; a row without a finite norm is an error.

    Checking the norms rather than every element costs nothing extra (the norms are needed
    anyway) and still catches NaN and infinity, which make the norm non-finite. ``rows`` gives
    the row numbers of ``features`` in the caller's array, for the message: the first row's
    number when they are consecutive, else a tensor of them.
    """
    features = features.to(device=device, dtype=torch.float32)
    norms = torch.linalg.vector_norm(features, dim=1, keepdim=True)
    finite = torch.isfinite(norms).flatten()
    if not bool(finite.all()):
        bad = int(torch.nonzero(~finite)[0, 0])
        row = rows + bad if isinstance(rows, int) else int(rows[bad])
        raise ValueError(f"{name} row {row} holds NaN or infinite values (or overflows float32)")
    # torch's F.normalize floor: an all-zero row stays zero and scores 0 against everything.
    return features / norms.clamp_min(1e-12)


def search_torch(query_features: np.ndarray | torch.Tensor,
                 gallery_features: np.ndarray | torch.Tensor, k: int = 100, *,
                 positives: ArrayLike | None = None, query_chunk: int = 2048,
                 gallery_chunk: int = 32768,
                 device: str | torch.device | None = None) -> SearchResult:
    """:func:`g2cl.search.retrieval.search` on torch: ``device`` (default: the gallery's) runs
    the products, a gallery held on the CPU moving to it one chunk at a time."""
    queries = _as_tensor(query_features, "query_features")
    gallery = _as_tensor(gallery_features, "gallery_features")
    check_search(queries.shape, gallery.shape, k, query_chunk, gallery_chunk)
    query_count, gallery_count = queries.shape[0], gallery.shape[0]
    device = torch.device(device) if device is not None else gallery.device
    k = min(k, gallery_count)

    queries = _normalised(queries, "query_features", 0, device)
    counter = None
    if positives is not None:
        counter = _Positions(queries, gallery, positives, query_chunk, device)

    best = torch.empty((query_count, 0), dtype=torch.int64, device=device)
    # One block buffer for the whole pass: a fresh allocation per block pays page faults that
    # cost about a third of the matrix product itself on a CPU.
    block_buffer = torch.empty(min(query_chunk, query_count) * min(gallery_chunk, gallery_count),
                               dtype=torch.float32, device=device)
    for g0 in range(0, gallery_count, gallery_chunk):
        g1 = min(g0 + gallery_chunk, gallery_count)
        block_gallery = _normalised(gallery[g0:g1], "gallery_features", g0, device)
        merged = []
        for q0 in range(0, query_count, query_chunk):
            q1 = min(q0 + query_chunk, query_count)
            scores = block_buffer[: (q1 - q0) * (g1 - g0)].view(q1 - q0, g1 - g0)
            torch.mm(queries[q0:q1], block_gallery.T, out=scores)
            if counter is not None:
                counter.add_block(scores, q0, q1, g0)
            candidates = torch.cat([best[q0:q1], _block_top_keys(scores, k, g0)], dim=1)
            merged.append(candidates.topk(min(k, candidates.shape[1]), dim=1).values)
        best = torch.cat(merged, dim=0) if merged else best

    best = best.sort(dim=1, descending=True).values
    indices, scores = _decode_keys(best)
    return SearchResult(
        indices.cpu().numpy(),
        scores.cpu().numpy(),
        None if counter is None else counter.result(),
    )


def _block_top_keys(scores: torch.Tensor, k: int, g0: int) -> torch.Tensor:
    """Keys of the block's top-k items (fewer when the block is narrower), ties by index."""
    width = scores.shape[1]
    gallery_index = torch.arange(g0, g0 + width, device=scores.device, dtype=torch.int64)
    if width <= k:
        return _score_keys(scores, gallery_index)
    values, columns = scores.topk(k + 1, dim=1)
    keys = _score_keys(values[:, :k], columns[:, :k] + g0)
    tied = torch.nonzero(values[:, k - 1] == values[:, k]).flatten()
    if tied.numel():
        keys[tied] = _score_keys(scores[tied], gallery_index).topk(k, dim=1).values
    return keys


def _count_above(scores: torch.Tensor, threshold: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per row, how many ``scores`` exceed the row's ``threshold`` (a column), using ``mask``.

    On a CPU numpy's broadcast comparison and row count are several times faster than torch's.
    """
    if scores.device.type == "cpu":
        np.greater(scores.numpy(), threshold.numpy(), out=mask.numpy())
        return torch.from_numpy(np.count_nonzero(mask.numpy(), axis=1))
    torch.gt(scores, threshold, out=mask)
    return torch.count_nonzero(mask, dim=1)


class _Positions:
    """Running 0-based positions of each query's positives in its full ranking."""

    def __init__(self, queries, gallery, positives, query_chunk, device):
        query_count, gallery_count = queries.shape[0], gallery.shape[0]
        index = torch.as_tensor(np.asarray(positives, dtype=np.int64)).to(device)
        if index.ndim != 2 or index.shape[0] != query_count:
            raise ValueError(f"positives must be a ({query_count}, P) array, "
                             f"not {tuple(index.shape)}")
        if bool(((index < -1) | (index >= gallery_count)).any()):
            raise ValueError(f"positives must be gallery indices in [0, {gallery_count}) or -1")
        self.index = index
        self.scores = torch.full(index.shape, -torch.inf, device=device)
        for q0 in range(0, query_count, query_chunk):
            q1 = min(q0 + query_chunk, query_count)
            rows, columns = torch.nonzero(index[q0:q1] >= 0, as_tuple=True)
            items = index[q0:q1][rows, columns]
            vectors = _normalised(gallery[items.to(gallery.device)], "gallery_features", items,
                                  device)
            self.scores[q0 + rows, columns] = (queries[q0 + rows] * vectors).sum(dim=1)
        # An item ahead of the positive either scores above it or ties with a lower index, i.e.
        # scores at least the next float below it: one comparison, whichever side it lies on.
        self.scores_or_below = torch.nextafter(self.scores, torch.tensor(-torch.inf, device=device))
        self.positions = torch.zeros(index.shape, dtype=torch.int64, device=device)
        self.mask_buffer = torch.empty(0, dtype=torch.bool, device=device)

    def add_block(self, scores: torch.Tensor, q0: int, q1: int, g0: int) -> None:
        """Count block items ahead of each positive, after writing the positives' own scores."""
        g1 = g0 + scores.shape[1]
        index = self.index[q0:q1]
        inside = (index >= g0) & (index < g1)
        rows, columns = torch.nonzero(inside, as_tuple=True)
        scores[rows, index[rows, columns] - g0] = self.scores[q0:q1][rows, columns]
        if self.mask_buffer.numel() < scores.numel():
            self.mask_buffer = torch.empty(scores.numel(), dtype=torch.bool, device=scores.device)
        mask = self.mask_buffer[: scores.numel()].view(scores.shape)
        for column in range(index.shape[1]):
            # Every item of a block wholly before the positive is ahead on a tie; wholly after, not.
            before = (index[:, column] >= g1).unsqueeze(1)
            threshold = torch.where(before, self.scores_or_below[q0:q1, column : column + 1],
                                    self.scores[q0:q1, column : column + 1])
            counts = _count_above(scores, threshold, mask)
            for row in torch.nonzero(inside[:, column]).flatten().tolist():
                # The block holds this positive: items left of it win ties, items right do not.
                split = int(index[row, column]) - g0
                ties_ahead = scores[row, :split] == self.scores[q0 + row, column]
                counts[row] += int(torch.count_nonzero(ties_ahead))
            self.positions[q0:q1, column] += counts

    def result(self) -> np.ndarray:
        positions = self.positions.clone()
        positions[self.index < 0] = -1
        return positions.cpu().numpy()
