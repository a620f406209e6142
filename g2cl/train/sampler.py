"""Geography-aware batches: clusters of neighbouring locations, each location once per epoch.

InfoNCE wants the locations of a batch distinct (another location's view is a true negative),
while the geographic loss acts only when an anchor's hardest negative is one of its neighbours,
which in a batch of random locations spread over a region almost never happens. So a batch is
made of clusters, as Sample4Geo's GPS sampling does: a random seed location and its nearest
locations not used yet this epoch, grown breadth-first through the neighbour table (the seed's
neighbours nearest first, then theirs), until ``cluster_size`` locations or none left nearby.
Clusters are laid end to end in the seed order and cut into batches; the last, incomplete batch
is dropped so that every step has the same batch size (which InfoNCE's difficulty depends on)
and every DDP rank the same share. Which locations it drops changes from epoch to epoch.

Everything is drawn from generators seeded by (seed, epoch), so an epoch's batches do not
depend on what ran before it, which is what makes a resumed run continue exactly.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

SAMPLER_STREAM, PAIR_STREAM, AUGMENT_STREAM = 0, 1, 2


def epoch_rng(seed: int, epoch: int, stream: int) -> np.random.Generator:
    """An independent generator for one purpose (``stream``) of one epoch."""
    return np.random.default_rng([seed, epoch, stream])


def location_clusters(train_rows: np.ndarray, neighbour_index: np.ndarray, *, cluster_size: int,
                      rng: np.random.Generator) -> list[np.ndarray]:
    """Every training row exactly once, in clusters of up to ``cluster_size`` neighbours.

    ``neighbour_index`` (L, K) holds rows of the whole index, nearest first (-1 for none);
    neighbours that are not training rows (test, buffer) are passed over.
    """
    available = np.zeros(len(neighbour_index), dtype=bool)
    available[train_rows] = True
    clusters = []
    for seed_row in rng.permutation(train_rows):
        if not available[seed_row]:
            continue
        available[seed_row] = False
        cluster = [seed_row]
        frontier = deque([seed_row])
        while frontier and len(cluster) < cluster_size:
            for neighbour in neighbour_index[frontier.popleft()]:
                if neighbour >= 0 and available[neighbour]:
                    available[neighbour] = False
                    cluster.append(neighbour)
                    frontier.append(neighbour)
                    if len(cluster) == cluster_size:
                        break
        clusters.append(np.asarray(cluster, dtype=np.int64))
    return clusters


def cluster_batches(train_rows: np.ndarray, neighbour_index: np.ndarray, *,
                    locations_per_batch: int, cluster_size: int, seed: int,
                    epoch: int) -> np.ndarray:
    """(steps, locations_per_batch) location rows of one epoch's batches, all distinct."""
    rng = epoch_rng(seed, epoch, SAMPLER_STREAM)
    clusters = location_clusters(train_rows, neighbour_index, cluster_size=cluster_size, rng=rng)
    order = np.concatenate(clusters) if clusters else np.empty(0, dtype=np.int64)
    steps = len(order) // locations_per_batch
    return order[: steps * locations_per_batch].reshape(steps, locations_per_batch)


def draw_pairs(batch_rows: np.ndarray, satellite_of: Sequence[np.ndarray],
               uav_of: Sequence[np.ndarray], pairs_per_location: int,
               rng: np.random.Generator, image_epoch: np.ndarray | None = None,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(satellite image, UAV image, location row) of V pairs per location, location by location.

    The V pairs of a location use V different satellite tiles and V different UAV views where it
    has that many (a drawn subset of paper 3.1's every-tile-with-every-view product), so that the
    same-location positives L_GS and L_GU mine are other scales, epochs and altitudes rather
    than copies; a location with fewer repeats some.

    With ``image_epoch`` (an epoch code per image) the satellite tiles of a location are drawn
    epoch first: V distinct epochs where it has that many (each epoch equally likely whatever
    its number of scales), then a tile of each. So the satellite positive that L_GS mines is a
    tile of another date every time the location has one: cross-time change is learnt as a
    positive, not left to chance (with 4 epochs x 2 scales a uniform draw of 2 tiles shares the
    epoch 1 time in 7).
    """
    count = pairs_per_location
    satellite, uav = [], []
    for row in batch_rows:
        tiles, views = satellite_of[row], uav_of[row]
        if image_epoch is None:
            satellite.append(rng.choice(tiles, size=count, replace=len(tiles) < count))
        else:
            satellite.append(_epoch_first(tiles, image_epoch[tiles], count, rng))
        uav.append(rng.choice(views, size=count, replace=len(views) < count))
    return (np.concatenate(satellite), np.concatenate(uav),
            np.repeat(np.asarray(batch_rows, dtype=np.int64), count))


def _epoch_first(tiles: np.ndarray, epochs: np.ndarray, count: int,
                 rng: np.random.Generator) -> np.ndarray:
    """``count`` of ``tiles``: distinct epochs in a random order (cycled when there are fewer),
    within an epoch a tile not taken yet where one is left."""
    distinct = np.unique(epochs)
    order = np.resize(rng.permutation(distinct), count)
    taken: list[int] = []
    for epoch in order:
        members = tiles[epochs == epoch]
        fresh = members[~np.isin(members, taken)]
        taken.append(int(rng.choice(fresh if len(fresh) else members)))
    return np.asarray(taken, dtype=tiles.dtype)
