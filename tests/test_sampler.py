"""Geography-aware batches, checked by brute force on a grid of locations whose neighbours are
worked out independently here (plain Euclidean distance on the grid, which for a few hundred
metres orders points as haversine does)."""

from __future__ import annotations

import numpy as np
import pytest

from g2cl.train.sampler import cluster_batches, draw_pairs, epoch_rng, location_clusters

SIDE = 12  # a 12 x 12 grid of locations
K = 8


def grid_neighbours(side: int = SIDE, k: int = K) -> np.ndarray:
    """(side^2, k) nearest other grid points, brute force, ties broken by row number."""
    y, x = np.divmod(np.arange(side * side), side)
    distance = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
    np.fill_diagonal(distance, np.inf)
    return np.argsort(distance, axis=1, kind="stable")[:, :k]


def neighbour_coverage(batches: np.ndarray, neighbour_index: np.ndarray) -> float:
    """Share of batch members with at least one of their neighbours in the same batch."""
    covered = [np.isin(neighbour_index[row], batch).any() for batch in batches for row in batch]
    return float(np.mean(covered))


def test_every_training_location_once_and_only_training_locations():
    neighbours = grid_neighbours()
    train_rows = np.flatnonzero(np.arange(SIDE * SIDE) % 7 != 0)  # every 7th is test
    batches = cluster_batches(train_rows, neighbours, locations_per_batch=16, cluster_size=8,
                              seed=3, epoch=1)
    assert batches.shape == (len(train_rows) // 16, 16)
    flat = batches.ravel()
    assert len(np.unique(flat)) == len(flat)  # distinct within and across batches
    assert set(flat) <= set(train_rows)
    assert len(train_rows) - len(flat) < 16  # only the incomplete last batch is dropped


def test_clusters_are_connected_through_the_neighbour_table():
    neighbours = grid_neighbours()
    train_rows = np.arange(SIDE * SIDE)
    clusters = location_clusters(train_rows, neighbours, cluster_size=6,
                                 rng=np.random.default_rng(0))
    assert sorted(np.concatenate(clusters)) == list(train_rows)
    assert max(len(c) for c in clusters) == 6
    for cluster in clusters:
        # every member after the seed is in the neighbour set of an earlier member
        for position in range(1, len(cluster)):
            assert np.isin(cluster[position], neighbours[cluster[:position]])
    # The first seed finds everything unused, so its cluster is itself and its 5 nearest.
    first = clusters[0]
    assert list(first[1:]) == list(neighbours[first[0]][:5])


def test_batches_hold_far_more_neighbours_than_random_batches():
    neighbours = grid_neighbours()
    train_rows = np.arange(SIDE * SIDE)
    batches = cluster_batches(train_rows, neighbours, locations_per_batch=16, cluster_size=8,
                              seed=0, epoch=1)
    random_batches = np.random.default_rng(0).permutation(train_rows)[:len(batches) * 16]
    random_coverage = neighbour_coverage(random_batches.reshape(-1, 16), neighbours)
    clustered = neighbour_coverage(batches, neighbours)
    assert clustered > 0.9
    assert clustered > random_coverage + 0.3


def test_batches_depend_only_on_seed_and_epoch():
    neighbours = grid_neighbours()
    rows = np.arange(SIDE * SIDE)
    kwargs = dict(locations_per_batch=16, cluster_size=8)
    first = cluster_batches(rows, neighbours, seed=1, epoch=2, **kwargs)
    assert np.array_equal(first, cluster_batches(rows, neighbours, seed=1, epoch=2, **kwargs))
    assert not np.array_equal(first, cluster_batches(rows, neighbours, seed=1, epoch=3, **kwargs))
    assert not np.array_equal(first, cluster_batches(rows, neighbours, seed=2, epoch=2, **kwargs))


def test_too_few_locations_for_one_batch_gives_no_batch():
    neighbours = grid_neighbours()
    batches = cluster_batches(np.arange(10), neighbours, locations_per_batch=16, cluster_size=8,
                              seed=0, epoch=1)
    assert batches.shape == (0, 16)


def test_pairs_use_distinct_tiles_and_views_where_a_location_has_enough():
    satellite_of = [np.array([0, 1, 2]), np.array([3])]
    uav_of = [np.array([10, 11]), np.array([12])]
    satellite, uav, rows = draw_pairs(np.array([0, 1]), satellite_of, uav_of, 2,
                                      epoch_rng(0, 1, 1))
    assert list(rows) == [0, 0, 1, 1]
    assert len(set(satellite[:2])) == 2 and set(satellite[:2]) <= {0, 1, 2}
    assert set(uav[:2]) == {10, 11}
    assert list(satellite[2:]) == [3, 3] and list(uav[2:]) == [12, 12]


@pytest.mark.parametrize("stream", [0, 1, 2])
def test_epoch_streams_are_independent(stream):
    draws = epoch_rng(5, 1, stream).random(4)
    others = [epoch_rng(5, 1, s).random(4) for s in range(3) if s != stream]
    assert all(not np.allclose(draws, other) for other in others)
    assert np.array_equal(draws, epoch_rng(5, 1, stream).random(4))
