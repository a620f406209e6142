"""Chunked top-K search against a brute-force float64 ranking of the full similarity matrix."""

import numpy as np
import pytest
import torch

from g2cl.search.retrieval import positives_from_labels, search
from g2cl.search.retrieval_torch import _decode_keys, _score_keys

torch.set_num_threads(1)


def brute_force_order(queries, gallery):
    """Full ranking of every query: cosine descending, then gallery index ascending."""
    q = queries.astype(np.float64)
    g = gallery.astype(np.float64)
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    similarity = q @ g.T
    index = np.broadcast_to(np.arange(len(gallery)), similarity.shape)
    return similarity, np.lexsort((index, -similarity), axis=1)


def brute_force_positions(order, positives):
    position_of = np.argsort(order, axis=1)
    found = np.take_along_axis(position_of, np.maximum(positives, 0), 1)
    return np.where(positives >= 0, found, -1)


def tie_vectors(rng, count, dims=8):
    """Unit vectors with four entries of +-0.5: every dot product is an exact multiple of 1/4,
    so scores tie often and exactly, with no rounding to blur them."""
    vectors = np.zeros((count, dims), np.float32)
    for row in vectors:
        row[rng.choice(dims, 4, replace=False)] = rng.choice([-0.5, 0.5], 4)
    return vectors


@pytest.mark.parametrize("query_chunk,gallery_chunk", [(7, 13), (2, 3), (37, 101), (5, 1000)])
def test_random_features_match_brute_force(query_chunk, gallery_chunk):
    rng = np.random.default_rng(1)
    queries = rng.standard_normal((37, 16)).astype(np.float32)
    gallery = rng.standard_normal((101, 16)).astype(np.float32) * 3  # unnormalised on purpose
    positives = positives_from_labels(rng.integers(0, 22, 37), rng.integers(0, 20, 101))
    similarity, order = brute_force_order(queries, gallery)

    result = search(queries, gallery, 10, positives=positives,
                    query_chunk=query_chunk, gallery_chunk=gallery_chunk)

    np.testing.assert_array_equal(result.indices, order[:, :10])
    np.testing.assert_allclose(result.scores, np.take_along_axis(similarity, order[:, :10], 1),
                               atol=1e-6)
    np.testing.assert_array_equal(result.positive_positions,
                                  brute_force_positions(order, positives))


@pytest.mark.parametrize("query_chunk,gallery_chunk", [(5, 7), (23, 61), (1, 1), (4, 9)])
def test_exact_ties_rank_lower_gallery_index_first(query_chunk, gallery_chunk):
    rng = np.random.default_rng(2)
    queries, gallery = tie_vectors(rng, 23), tie_vectors(rng, 61)
    positives = positives_from_labels(rng.integers(0, 10, 23), rng.integers(0, 9, 61))
    similarity, order = brute_force_order(queries, gallery)

    result = search(queries, gallery, 12, positives=positives,
                    query_chunk=query_chunk, gallery_chunk=gallery_chunk)

    # Multiples of 1/4 are exact in float32, so the scores must be equal, not merely close.
    expected_scores = np.take_along_axis(similarity, order[:, :12], 1).astype(np.float32)
    np.testing.assert_array_equal(result.scores, expected_scores)
    np.testing.assert_array_equal(result.indices, order[:, :12])
    np.testing.assert_array_equal(result.positive_positions,
                                  brute_force_positions(order, positives))


def test_duplicated_gallery_rows_tie_in_every_chunking():
    rng = np.random.default_rng(3)
    gallery = rng.standard_normal((40, 8)).astype(np.float32)
    gallery[[5, 17, 33]] = gallery[29]  # four identical items straddling chunk borders
    queries = gallery[[29, 0]] + 0.01 * rng.standard_normal((2, 8)).astype(np.float32)
    answers = [search(queries, gallery, 6, query_chunk=q, gallery_chunk=g).indices
               for q, g in [(1, 3), (2, 40), (1, 17), (2, 6)]]
    for answer in answers[1:]:
        np.testing.assert_array_equal(answer, answers[0])
    np.testing.assert_array_equal(answers[0][0, :4], [5, 17, 29, 33])


def test_keys_order_by_score_then_index_and_decode_back():
    scores = torch.tensor([0.5, -0.0, -1.0, 1e-40, 0.0, -1e-40, 1.0, -0.5, 0.5, -0.0],
                          dtype=torch.float32)
    index = torch.arange(len(scores)) * 1000 + 7
    keys = _score_keys(scores, index)
    # -0.0 and +0.0 are the same score, so only the index may order them.
    expected = np.lexsort((index.numpy(), -(scores.numpy() + 0.0)))
    np.testing.assert_array_equal(torch.argsort(keys, descending=True).numpy(), expected)
    decoded_index, decoded_scores = _decode_keys(keys)
    np.testing.assert_array_equal(decoded_index.numpy(), index.numpy())
    np.testing.assert_array_equal(decoded_scores.numpy(), scores.numpy())


def test_k_larger_than_gallery_returns_the_whole_gallery_and_inputs_may_be_tensors():
    rng = np.random.default_rng(4)
    queries = rng.standard_normal((3, 5))
    gallery = rng.standard_normal((4, 5))
    _, order = brute_force_order(queries, gallery)
    result = search(torch.from_numpy(queries), torch.from_numpy(gallery), 100, gallery_chunk=3)
    assert result.indices.shape == (3, 4) and result.scores.dtype == np.float32
    np.testing.assert_array_equal(result.indices, order)
    assert result.positive_positions is None


def test_positives_from_labels_lists_matching_gallery_indices():
    gallery_labels = np.array(["b", "a", "b", "c", "b", "a"])
    positives = positives_from_labels(["a", "b", "z", "c"], gallery_labels)
    np.testing.assert_array_equal(positives, [[1, 5, -1], [0, 2, 4], [-1, -1, -1], [3, -1, -1]])


def test_bad_inputs_are_reported():
    gallery = np.ones((5, 4), np.float32)
    gallery[3, 2] = np.nan
    with pytest.raises(ValueError, match="gallery_features row 3"):
        search(np.ones((2, 4), np.float32), gallery, 2, gallery_chunk=2)
    with pytest.raises(ValueError, match="dimensions"):
        search(np.ones((2, 3), np.float32), np.ones((5, 4), np.float32))
    with pytest.raises(ValueError, match="gallery indices"):
        search(np.ones((2, 4), np.float32), np.ones((5, 4), np.float32), positives=[[5], [0]])


@pytest.mark.parametrize("seed", range(6))
def test_the_numpy_backend_ranks_as_torch_and_as_brute_force_on_exact_ties(seed):
    """Scores that are exact in float32 (one-hot queries against scaled one-hot tiles): many
    ties, which both backends break by the lower gallery index, in any chunking."""
    rng = np.random.default_rng(seed)
    dim, count = 6, int(rng.integers(1, 300))
    gallery = (np.eye(dim, dtype=np.float32)[rng.integers(0, dim, count)]
               * rng.choice([1.0, 2.0, 4.0], (count, 1)).astype(np.float32))
    queries = np.eye(dim, dtype=np.float32)[rng.integers(0, dim, int(rng.integers(1, 40)))]
    k = int(rng.integers(1, 20))
    scores = queries @ (gallery / np.linalg.norm(gallery, axis=1, keepdims=True)).T
    expected = np.lexsort((np.broadcast_to(np.arange(count), scores.shape), -scores), axis=1)
    for backend in ("numpy", "torch"):
        found = search(queries, gallery, k, backend=backend, query_chunk=int(rng.integers(1, 30)),
                       gallery_chunk=int(rng.integers(1, 90)))
        np.testing.assert_array_equal(found.indices, expected[:, :min(k, count)])


def test_the_numpy_backend_refuses_what_torch_refuses():
    with pytest.raises(ValueError, match="row 1 holds NaN"):
        search(np.ones((2, 3)), np.array([[1.0, 0, 0], [np.nan, 0, 0]]), 1, backend="numpy")
    with pytest.raises(ValueError, match="2-D"):
        search(np.ones(3), np.ones((2, 3)), 1, backend="numpy")
    with pytest.raises(ValueError, match="positions of positives"):
        search(np.ones((1, 3)), np.ones((2, 3)), 1, backend="numpy", positives=np.zeros((1, 1)))
