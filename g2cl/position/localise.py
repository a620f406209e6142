"""Where a UAV image was taken: its estimated position, the best-matching locations, a confidence.

The images are embedded by an engine (:mod:`g2cl.deploy.engines`) and searched in a map
(:class:`g2cl.search.map.SearchMap`: the tiles of an index embedded now, or a saved gallery);
the estimate and its confidence are :func:`g2cl.search.positions.estimates`' (the top-1 tile's
centre by default). With a registration config each image is also registered against its
retrieved tiles (:mod:`g2cl.position.register`), and the fix says which stage gave it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from ..search.calibration import Calibration, fix_stages
from ..search.map import SearchMap
from ..search.positions import CONFIDENCE_K, estimates, position_errors
from ..search.retrieval import search
from ..search.rotations import search_hypotheses
from .flight_headings import PriorSettings, hypothesis_features, ranked_rows
from .photos import (
    check_image_paths,
    extent_warnings,
    index_headings,
    photo_poses,
    query_headings,
    with_photo_columns,
)

if TYPE_CHECKING:
    import torch
    from numpy.typing import ArrayLike

    from ..model.protocols import Embedder
    from .settings import RegisterConfig


def localise_features(query_features: np.ndarray | torch.Tensor,
                      gallery_features: np.ndarray | torch.Tensor, gallery: pd.DataFrame, *,
                      temperature: float, top_k: int = 5, refine_k: int = 1,
                      confidence_k: int = CONFIDENCE_K,
                      device: str | torch.device | None = None) -> pd.DataFrame:
    """Position, top locations and confidence of each query from its features (no images, no
    engine); ``temperature`` is the confidence's (:mod:`g2cl.search.positions`).

    ``gallery``: ``tile_id, location_id, lon, lat`` of each row of ``gallery_features``.
    Returns one row per query: ``lon, lat`` (the estimate), ``top1_tile_id``, ``top1_lon``,
    ``top1_lat``, ``confidence`` and ``location_1, score_1 ... location_{top_k}, score_{top_k}``.
    """
    found = search(query_features, gallery_features, max(top_k, refine_k, confidence_k),
                   device=device)
    return estimates(found, gallery, temperature=temperature, refine_k=refine_k,
                     confidence_k=confidence_k, top_k=top_k)


def localise(engine: Embedder, search_map: SearchMap, image_paths: Iterable[str | os.PathLike], *,
             headings: ArrayLike | None = None, heading_sigmas: ArrayLike | None = None,
             prior: PriorSettings = PriorSettings(), unrotated: bool = False,
             near: tuple[float, float] | None = None, radius_m: float | None = None,
             use_faiss: bool = True, top_k: int = 5, refine_k: int = 1,
             confidence_k: int = CONFIDENCE_K, batch_size: int = 64, progress: bool = False,
             register: RegisterConfig | None = None,
             calibration: Calibration | None = None) -> tuple[pd.DataFrame, list[str]]:
    """Localise each image in ``search_map`` with ``engine`` (which must be the map's model),
    as :func:`localise_features` describes. ``near`` (lon, lat) with ``radius_m`` searches
    only the tiles within that radius (a last fix, an INS estimate).

    Returns (table, warnings): ``image`` first; with EXIF GPS, ``gps_lon``, ``gps_lat`` and
    ``error_m``. A model trained north-up turns each image north-up by its heading
    (:func:`g2cl.position.photos.query_headings`: ``headings`` per image, else its DJI XMP yaw,
    else the map's index's heading of a view it holds; ``unrotated``: images with none are
    north-up already). Each heading is a prior
    (:mod:`g2cl.position.heading`) of ``heading_sigmas`` (per image, NaN: ``prior.sigma_deg``)
    made as ``prior`` (a :class:`g2cl.position.flight_headings.PriorSettings`) says: the image
    is embedded at each of its prior's bearings and every tile scored by its best; columns
    ``heading_deg`` (the prior's mean), ``heading_sigma_deg``, ``heading_prior``,
    ``retrieval_heading_deg`` (the top-1's bearing). Warnings: photos whose GPS is off the map.

    ``register`` (a :class:`g2cl.position.register.RegisterConfig`): also register each image
    against its top-k tiles (the map needs its index, whose tile images are matched); adds the
    ``registered_*`` columns. ``calibration`` (a :class:`g2cl.search.calibration.Calibration`)
    adds ``calibrated_p5m``, ``calibrated_p20m``, ``confident``. The fix: ``stage``
    (:func:`g2cl.search.calibration.fix_stages`), ``fix_lon``, ``fix_lat`` (NaN for ``none``:
    ``lon, lat`` stay the retrieval's guess), ``fix_error_m``; a warning when uncalibrated.
    """
    search_map.check_engine(engine)
    image_paths = [Path(p) for p in image_paths]
    check_image_paths(image_paths)
    poses, times = photo_poses(image_paths)
    priors = _priors(engine, search_map, image_paths, poses, headings, heading_sigmas, prior,
                     unrotated)
    warnings = extent_warnings(image_paths, poses, search_map.extent(),
                               search_map.tiles[["lon", "lat"]].to_numpy(np.float64))
    features, bias = hypothesis_features(engine, image_paths, priors, batch_size=batch_size,
                                         progress=progress)

    def top(queries, k):
        return search_map.search(queries, k, near=near, radius_m=radius_m, use_faiss=use_faiss,
                                 device=engine.device)

    found, best = search_hypotheses(top, features, max(top_k, refine_k, confidence_k), bias)
    table = estimates(found, search_map.tiles, temperature=engine.card.temperature,
                      refine_k=refine_k, confidence_k=confidence_k, top_k=top_k)
    table = with_photo_columns(table, image_paths, poses, priors.turned_by(), times)
    _heading_columns(table, priors, best)
    if register is not None:
        ranked = ranked_rows(features, bias, search_map, register.k, engine.device, near=near,
                             radius_m=radius_m)
        _register(table, image_paths, priors, ranked, search_map, register, progress=progress)
    warnings += _fix_columns(table, calibration, poses[:, :2])
    return table, warnings


def _fix_columns(table: pd.DataFrame, calibration: Calibration | None,
                 gps: np.ndarray) -> list[str]:
    """The calibration's columns and the fix (:func:`localise`), in place; the warning of an
    uncalibrated run whose retrievals are therefore no fixes."""
    warnings = []
    if calibration is not None:
        for name, values in calibration.columns(table["confidence"].to_numpy()).items():
            table[name] = values
    registered = table["registered"].to_numpy(bool) if "registered" in table else np.zeros(
        len(table), bool)
    confident = table["confident"].to_numpy(bool) if calibration is not None else np.zeros(
        len(table), bool)
    if calibration is None and not registered.all():
        warnings.append(f"no calibration: {int((~registered).sum())} of {len(table)} images "
                        "rest on retrieval alone and get no fix (stage none); give "
                        "--calibration EVAL/calibration.json (written by g2cl evaluate) to "
                        "accept confident retrievals")
    table.insert(1, "stage", fix_stages(registered, confident))
    lon, lat = (("registered_lon", "registered_lat") if "registered_lon" in table else
                ("lon", "lat"))
    table["fix_lon"] = np.where(registered, table[lon], np.where(confident, table["lon"], np.nan))
    table["fix_lat"] = np.where(registered, table[lat], np.where(confident, table["lat"], np.nan))
    table["fix_error_m"] = np.nan
    known = np.isfinite(gps).all(axis=1) & (table["stage"] != "none").to_numpy()
    if known.any():
        table.loc[known, "fix_error_m"] = position_errors(
            table.loc[known, ["fix_lon", "fix_lat"]].to_numpy(), gps[known])
    return warnings


def _heading_columns(table: pd.DataFrame, priors, best: np.ndarray) -> None:
    """The prior of each image and the bearing its top-1 was retrieved at, in place."""
    table["heading_sigma_deg"] = np.where(priors.wide(), np.nan, priors.sigma_deg)
    table["heading_prior"] = np.where(priors.as_is(), "none (as is)",
                                      np.where(priors.wide(), "unknown", "prior"))
    table["retrieval_heading_deg"] = [b[i] for b, i in zip(priors.hypotheses(), best)]


def _priors(engine, search_map, image_paths, poses, headings, sigmas, prior: PriorSettings,
            unrotated: bool):
    """The heading prior of each image (see :func:`localise`)."""
    if not engine.card.north_up or prior.unknown:
        return prior.priors(np.full(len(image_paths), np.nan), sigmas,
                            north_up=engine.card.north_up)
    if search_map.index is not None:  # views the index holds (this toolkit's) carry theirs
        from_index = index_headings(search_map.index, image_paths)
        given = np.full(len(image_paths), np.nan) if headings is None else np.asarray(
            headings, dtype=np.float64)
        headings = np.where(np.isfinite(given), given,
                            np.where(np.isfinite(poses[:, 2]), np.nan, from_index))
    headings = query_headings(image_paths, poses, headings, north_up=True, unrotated=unrotated)
    return prior.priors(headings, sigmas, north_up=True)


def _register(table, image_paths, priors, ranked, search_map: SearchMap, config, *,
              progress) -> None:
    """The registration columns of :func:`localise`'s table, filled in place."""
    from .map_targets import registration_targets
    from .views import photo_views, register_queries

    gallery = search_map.tiles
    targets = registration_targets(search_map.index, gallery, config, where=search_map.where,
                                   meta=None if search_map.gallery is None else
                                   search_map.gallery.meta)
    registered = register_queries(photo_views(image_paths, priors.turned_by()), targets, ranked,
                                  priors=priors, depth=ranked.shape[1], progress=progress)
    ok = registered["registered"].to_numpy(bool)
    winner = registered["tile_row"].to_numpy()
    table["registered"] = ok
    table["registered_lon"], table["registered_lat"] = registered["lon"], registered["lat"]
    table["registered_tile_id"] = np.where(ok, gallery["tile_id"].to_numpy()[winner], "")
    for column in ("heading_correction_deg", "corrected_heading_deg", "scale", "inliers",
                   "inlier_share", "failure"):
        table[f"registered_{column}"] = registered[column].to_numpy()
    table["registered_altitude_m"] = registered["altitude_m"].to_numpy()
