"""Where a UAV image was taken: its estimated position, the best-matching locations, a confidence.

The estimate is the similarity-weighted mean of the centres of the ``refine_k`` best gallery
images, softmax weights at the training temperature (:func:`g2cl.metrics.refined_positions`;
``refine_k = 1`` is the plain top-1 centre).

Confidence is the probability of the top-1 location under a softmax, at the training
temperature tau, over the best score of each *distinct* location among the ``confidence_k``
best gallery images: ``1 / sum_j exp((s_j - s_1) / tau)``. It is 1 when one location clearly
wins and 1/L when L locations tie. Scores are grouped by location first because a location has
several gallery images (scales, epochs) that agree with each other; softmaxing over images
would let a location's own images compete and cap the confidence of a certain match near
1 / (images per location). tau is the scale the encoder was trained to separate scores at, so
the probability means what the loss meant by it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.photos import read_pose

from .metrics import localisation_errors, refined_positions
from .retrieval import search

CONFIDENCE_K = 10


def first_of_location(ranked_location_ids) -> np.ndarray:
    """(Q, R) mask: True where an image is the best-ranked image of its location in its row."""
    ranked = np.asarray(ranked_location_ids)
    earlier_same = ranked[:, :, None] == ranked[:, None, :]  # [q, i, j]: i and j share a location
    earlier_same &= np.tri(ranked.shape[1], k=-1, dtype=bool)[None]  # keep only j < i
    return ~earlier_same.any(axis=2)


def location_confidence(ranked_location_ids, scores, *, temperature: float,
                        k: int = CONFIDENCE_K) -> np.ndarray:
    """Confidence (Q,) of each query's top-1 location; see the module notes for the definition."""
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, not {temperature}")
    ranked = np.asarray(ranked_location_ids)[:, :k]
    scores = np.asarray(scores, dtype=np.float64)[:, :k]
    distinct = first_of_location(ranked)
    # Scores are sorted, so column 0 holds s_1 and every exponent is <= 0: no overflow.
    terms = np.where(distinct, np.exp((scores - scores[:, :1]) / temperature), 0.0)
    return 1.0 / terms.sum(axis=1)


def top_locations(ranked_location_ids, scores, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``k`` distinct locations of each row with their best score, (Q, k) each.

    Rows with fewer than ``k`` distinct locations are padded with '' and NaN.
    """
    ranked = np.asarray(ranked_location_ids)
    scores = np.asarray(scores, dtype=np.float64)
    distinct = first_of_location(ranked)
    ids = np.full((len(ranked), k), "", dtype=object)
    best = np.full((len(ranked), k), np.nan)
    for row in range(len(ranked)):
        columns = np.flatnonzero(distinct[row])[:k]
        ids[row, : len(columns)] = ranked[row, columns]
        best[row, : len(columns)] = scores[row, columns]
    return ids, best


def localise_features(
    query_features,
    gallery_features,
    gallery: pd.DataFrame,
    *,
    temperature: float,
    top_k: int = 5,
    refine_k: int = 5,
    confidence_k: int = CONFIDENCE_K,
    device=None,
) -> pd.DataFrame:
    """Position, top locations and confidence of each query from its features.

    ``gallery``: ``tile_id, location_id, lon, lat`` of each row of ``gallery_features``.
    Returns one row per query: ``lon, lat`` (the estimate), ``top1_tile_id``, ``top1_lon``,
    ``top1_lat``, ``confidence`` and ``location_1, score_1 ... location_{top_k}, score_{top_k}``.
    """
    depth = max(top_k, refine_k, confidence_k)
    found = search(query_features, gallery_features, depth, device=device)
    depth = found.indices.shape[1]  # a gallery smaller than asked for
    ranked = gallery[["tile_id", "location_id", "lon", "lat"]].iloc[found.indices.reshape(-1)]
    ranked_location = ranked["location_id"].to_numpy().reshape(found.indices.shape)
    ranked_lonlat = ranked[["lon", "lat"]].to_numpy(np.float64).reshape(*found.indices.shape, 2)
    estimate = refined_positions(ranked_lonlat, found.scores, min(refine_k, depth), temperature)
    table = pd.DataFrame({
        "lon": estimate[:, 0],
        "lat": estimate[:, 1],
        "top1_tile_id": ranked["tile_id"].to_numpy().reshape(found.indices.shape)[:, 0],
        "top1_lon": ranked_lonlat[:, 0, 0],
        "top1_lat": ranked_lonlat[:, 0, 1],
        "confidence": location_confidence(ranked_location, found.scores,
                                          temperature=temperature, k=confidence_k),
    })
    ids, best = top_locations(ranked_location, found.scores, top_k)
    for column in range(top_k):
        table[f"location_{column + 1}"] = ids[:, column]
        table[f"score_{column + 1}"] = best[:, column]
    return table


def photo_poses(image_paths) -> np.ndarray:
    """(N, 3) lon, lat and heading from each image's EXIF GPS and DJI XMP, NaN where absent.

    A simulated view or a screenshot has no GPS and is still localised; only its error is
    unknown. The heading (the camera's yaw, which a UAV knows from its compass without GPS)
    turns the photo north-up for a model trained that way.
    """
    poses = np.full((len(image_paths), 3), np.nan)
    for row, path in enumerate(image_paths):
        try:
            pose = read_pose(path)
        except InputError:
            continue
        poses[row] = pose.lon, pose.lat, np.nan if pose.heading_deg is None else pose.heading_deg
    return poses


def localise(
    encoder,
    index,
    image_paths,
    *,
    image_size: int,
    temperature: float,
    north_up: bool = True,
    headings=None,
    setting: int | None = None,
    gallery_splits=None,
    top_k: int = 5,
    refine_k: int = 5,
    confidence_k: int = CONFIDENCE_K,
    batch_size: int = 64,
    device: str = "cpu",
    progress: bool = False,
    register=None,
) -> pd.DataFrame:
    """Localise each image against the satellite gallery of ``index``, as
    :func:`localise_features` describes.

    Adds ``image`` first and, for photos with EXIF GPS (real drone photos, as `geotiles photos`
    reads them), ``gps_lon``, ``gps_lat`` and ``error_m``: the haversine distance from the GPS
    position to the estimate.

    ``north_up`` (the model's ``TrainConfig.north_up``): each image is turned north-up by its
    heading, from ``headings`` (degrees per image, NaN for none) where given, else from its DJI
    XMP yaw; an image with neither is used as it is, and ``heading_deg`` says which was used.

    ``register`` (a :class:`g2cl.register.RegisterConfig`): also register each image against its
    top-k tiles; adds the ``registered_*`` columns and the fix (``fix_lon``, ``fix_lat``,
    ``fix_source``: the registered position, else the retrieval estimate, said as such).
    """
    from .data import embed_images
    from .evaluate import gallery_tiles

    image_paths = [Path(p) for p in image_paths]
    for path in image_paths:
        if not path.is_file():
            raise InputError(path, "no such image file")
    gallery = gallery_tiles(index, setting=setting, splits=gallery_splits)
    embed = dict(image_size=image_size, batch_size=batch_size, device=device, progress=progress)
    gallery_features = embed_images(
        encoder, [index.image_path(p) for p in gallery["location"]], **embed)
    poses = photo_poses(image_paths)
    if headings is not None:
        given = np.asarray(headings, dtype=np.float64)
        poses[:, 2] = np.where(np.isfinite(given), given, poses[:, 2])
    used_headings = poses[:, 2] if north_up else np.full(len(image_paths), np.nan)
    query_features = embed_images(encoder, image_paths, headings=used_headings, **embed)
    table = localise_features(
        query_features, gallery_features, gallery, temperature=temperature, top_k=top_k,
        refine_k=refine_k, confidence_k=confidence_k, device=device,
    )
    table.insert(0, "image", [os.fspath(p) for p in image_paths])
    gps = poses[:, :2]
    table["heading_deg"] = used_headings
    table["gps_lon"], table["gps_lat"] = gps[:, 0], gps[:, 1]
    known = np.isfinite(gps).all(axis=1)
    table["error_m"] = np.nan
    if known.any():
        table.loc[known, "error_m"] = localisation_errors(
            table.loc[known, ["lon", "lat"]].to_numpy(), gps[known])
    if register is not None:
        _register(table, image_paths, used_headings, query_features, gallery_features, gallery,
                  index, register, gps, device=device, progress=progress)
    return table


def _register(table, image_paths, headings, query_features, gallery_features, gallery, index,
              config, gps, *, device, progress) -> None:
    """The registration columns of :func:`localise`'s table, filled in place."""
    from .register import TileCache, photo_views, register_queries

    found = search(query_features, gallery_features, config.k, device=device)
    registered = register_queries(photo_views(image_paths, headings),
                                  TileCache(index, gallery, config), found.indices,
                                  progress=progress)
    ok = registered["registered"].to_numpy(bool)
    winner = registered["tile_row"].to_numpy()
    table["registered"] = ok
    table["registered_lon"], table["registered_lat"] = registered["lon"], registered["lat"]
    table["registered_tile_id"] = np.where(ok, gallery["tile_id"].to_numpy()[winner], "")
    for column in ("heading_correction_deg", "scale", "inliers", "inlier_share", "failure"):
        table[f"registered_{column}"] = registered[column].to_numpy()
    table["registered_altitude_m"] = registered["altitude_m"].to_numpy()
    table["fix_lon"] = np.where(ok, registered["lon"], table["lon"])
    table["fix_lat"] = np.where(ok, registered["lat"], table["lat"])
    table["fix_source"] = np.where(ok, "registered", "retrieval")
    known = np.isfinite(gps).all(axis=1)
    table["fix_error_m"] = np.nan
    if known.any():
        table.loc[known, "fix_error_m"] = localisation_errors(
            table.loc[known, ["fix_lon", "fix_lat"]].to_numpy(), gps[known])
