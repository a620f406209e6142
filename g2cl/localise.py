"""Where a UAV image was taken: its estimated position, the best-matching locations, a confidence.

The images are embedded and searched against the gallery of an index (:mod:`g2cl.queries`) or
a saved gallery (:mod:`g2cl.gallery`); the estimate and its confidence are
:func:`g2cl.estimates.estimates`' (the top-1 tile's centre by default).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.geodesy import haversine_m
from geotiles.photos import read_heading, read_pose

from .estimates import CONFIDENCE_K, estimates
from .metrics import localisation_errors
from .queries import Selection, gallery_tiles
from .retrieval import search


def localise_features(
    query_features,
    gallery_features,
    gallery: pd.DataFrame,
    *,
    temperature: float,
    top_k: int = 5,
    refine_k: int = 1,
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
    return localise_ranked(found, gallery, temperature=temperature, top_k=top_k,
                           refine_k=refine_k, confidence_k=confidence_k)


def localise_ranked(found, gallery: pd.DataFrame, *, temperature: float, top_k: int = 5,
                    refine_k: int = 1, confidence_k: int = CONFIDENCE_K) -> pd.DataFrame:
    """:func:`localise_features` from a search already made (``found``: a
    :class:`g2cl.retrieval.SearchResult` of gallery rows), e.g. in a saved gallery."""
    return estimates(found, gallery, temperature=temperature, refine_k=refine_k,
                     confidence_k=confidence_k, top_k=top_k)


# What a folder of frames holds; a GeoTIFF beside them is more likely the map than a frame.
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}
# Columns of photo_poses.
POSE_COLUMNS = ("gps_lon", "gps_lat", "heading_deg", "altitude_m", "hfov_deg")


def image_files(arguments) -> list[Path]:
    """The images named on a command line: files as given, folders as their images (sorted)."""
    images = []
    for argument in map(Path, arguments):
        if argument.is_dir():
            found = sorted(p for p in argument.iterdir()
                           if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise InputError(argument, f"no images here ({', '.join(sorted(IMAGE_SUFFIXES))})")
            images.extend(found)
        elif argument.is_file():
            images.append(argument)
        else:
            raise InputError(argument, "no such image file")
    return images


def photo_poses(image_paths) -> np.ndarray:
    """(N, 5) per image, as POSE_COLUMNS: lon, lat, heading, height above ground and horizontal
    field of view from its EXIF GPS and DJI XMP, NaN where absent.

    A simulated view or a screenshot has no GPS and is still localised; only its error is
    unknown. The heading (the camera's yaw, which a UAV knows from its compass without GPS, so
    it is read from photos without GPS too) turns the photo north-up for a model trained that
    way.
    """
    poses = np.full((len(image_paths), len(POSE_COLUMNS)), np.nan)
    for row, path in enumerate(image_paths):
        try:
            pose = read_pose(path)
        except InputError:  # no GPS (a GPS-denied frame) or not a JPEG: the heading may remain
            try:
                heading = read_heading(path)
            except InputError:
                heading = None
            poses[row, 2] = np.nan if heading is None else heading
            continue
        fov = pose.horizontal_fov_deg()
        poses[row] = (pose.lon, pose.lat, np.nan if pose.heading_deg is None else pose.heading_deg,
                      np.nan if pose.height_above_ground_m is None else pose.height_above_ground_m,
                      np.nan if fov is None else fov)
    return poses


def query_headings(image_paths, poses: np.ndarray, headings=None, *, north_up: bool,
                   unrotated: bool = False) -> np.ndarray:
    """The bearing each image is turned north-up by: ``headings`` (per image, NaN for none)
    where given, else its DJI XMP yaw. For a model trained north-up an image with neither is
    an error, unless ``unrotated`` says such images are north-up already (used as they are)."""
    if not north_up:
        return np.full(len(image_paths), np.nan)
    used = poses[:, 2].copy()
    if headings is not None:
        given = np.asarray(headings, dtype=np.float64)
        used = np.where(np.isfinite(given), given, used)
    missing = np.flatnonzero(~np.isfinite(used))
    if len(missing) and not unrotated:
        raise InputError(image_paths[missing[0]], "no usable heading (no DJI XMP yaw) and the "
                         "model was trained north-up; give it with --heading DEG, or pass "
                         "--unrotated if the image is north-up already")
    return used


def with_photo_columns(table: pd.DataFrame, image_paths, poses: np.ndarray,
                       used_headings: np.ndarray) -> pd.DataFrame:
    """``image`` first; then the heading used, the EXIF pose and, with GPS, the error."""
    table.insert(0, "image", [os.fspath(p) for p in image_paths])
    table["stage"] = "retrieval"
    gps = poses[:, :2]
    table["heading_deg"] = used_headings
    table["gps_lon"], table["gps_lat"] = gps[:, 0], gps[:, 1]
    table["altitude_m"], table["hfov_deg"] = poses[:, 3], poses[:, 4]
    known = np.isfinite(gps).all(axis=1)
    table["error_m"] = np.nan
    if known.any():
        table.loc[known, "error_m"] = localisation_errors(
            table.loc[known, ["lon", "lat"]].to_numpy(), gps[known])
    return table


def outside_extent(poses: np.ndarray, extent) -> np.ndarray:
    """Rows whose EXIF GPS lies outside the (west, south, east, north) extent of the gallery."""
    west, south, east, north = extent
    lon, lat = poses[:, 0], poses[:, 1]
    known = np.isfinite(lon) & np.isfinite(lat)
    return np.flatnonzero(known & ~((lon >= west) & (lon <= east) & (lat >= south) & (lat <= north)))


def extent_warnings(image_paths, poses: np.ndarray, extent, tile_lonlat: np.ndarray) -> list[str]:
    """One line per photo whose EXIF GPS lies outside the gallery: probably the wrong map."""
    lines = []
    for row in outside_extent(poses, extent):
        nearest = haversine_m(tile_lonlat[:, 0], tile_lonlat[:, 1], poses[row, 0], poses[row, 1]).min()
        away = f"{nearest / 1000:.1f} km" if nearest >= 1000 else f"{nearest:.0f} m"
        lines.append(f"{image_paths[row]}: its EXIF GPS {poses[row, 0]:.6f},{poses[row, 1]:.6f} "
                     f"lies outside the gallery's extent, {away} from its nearest tile")
    return lines


def localise(
    encoder,
    index,
    image_paths,
    *,
    image_size: int,
    temperature: float,
    north_up: bool = True,
    headings=None,
    unrotated: bool = False,
    selection: Selection | None = None,
    gallery_splits=None,
    top_k: int = 5,
    refine_k: int = 1,
    confidence_k: int = CONFIDENCE_K,
    batch_size: int = 64,
    device: str = "cpu",
    progress: bool = False,
    register=None,
) -> pd.DataFrame:
    """Localise each image against the satellite gallery of ``index``, as
    :func:`localise_features` describes; the estimate is the top-1 tile's centre by default
    (``refine_k`` 1).

    Adds ``image`` first and, for photos with EXIF GPS (real drone photos, as `geotiles photos`
    reads them), ``gps_lon``, ``gps_lat`` and ``error_m``: the haversine distance from the GPS
    position to the estimate.

    ``north_up`` (the model's ``TrainConfig.north_up``): each image is turned north-up by its
    heading, see :func:`query_headings`; ``heading_deg`` says which was used.

    ``register`` (a :class:`g2cl.register.RegisterConfig`): also register each image against its
    top-k tiles; adds the ``registered_*`` columns and the fix (``fix_lon``, ``fix_lat``,
    ``fix_source``: the registered position, else the retrieval estimate, said as such).
    """
    from .data import embed_images

    image_paths = [Path(p) for p in image_paths]
    for path in image_paths:
        if not path.is_file():
            raise InputError(path, "no such image file")
    gallery = gallery_tiles(index, selection, splits=gallery_splits)
    poses = photo_poses(image_paths)
    used_headings = query_headings(image_paths, poses, headings, north_up=north_up,
                                   unrotated=unrotated)
    embed = dict(image_size=image_size, batch_size=batch_size, device=device, progress=progress)
    gallery_features = embed_images(
        encoder, [index.image_path(p) for p in gallery["location"]], view="satellite", **embed)
    query_features = embed_images(encoder, image_paths, headings=used_headings, view="uav", **embed)
    table = localise_features(
        query_features, gallery_features, gallery, temperature=temperature, top_k=top_k,
        refine_k=refine_k, confidence_k=confidence_k, device=device,
    )
    table = with_photo_columns(table, image_paths, poses, used_headings)
    if register is not None:
        _register(table, image_paths, used_headings, query_features, gallery_features, gallery,
                  index, register, poses[:, :2], device=device, progress=progress)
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
    table["stage"] = table["fix_source"]
    known = np.isfinite(gps).all(axis=1)
    table["fix_error_m"] = np.nan
    if known.any():
        table.loc[known, "fix_error_m"] = localisation_errors(
            table.loc[known, ["fix_lon", "fix_lat"]].to_numpy(), gps[known])


def localise_in_gallery(
    engine,
    gallery,
    image_paths,
    *,
    headings=None,
    unrotated: bool = False,
    near: tuple[float, float] | None = None,
    radius_m: float | None = None,
    use_faiss: bool = True,
    top_k: int = 5,
    refine_k: int = 1,
    confidence_k: int = CONFIDENCE_K,
    batch_size: int = 64,
    progress: bool = False,
) -> tuple[pd.DataFrame, list[str]]:
    """Localise each image in a saved gallery (:mod:`g2cl.gallery`), embedding only the images.

    ``engine`` (:func:`g2cl.engines.load_engine`) must be the gallery's model. ``near`` (lon,
    lat) with ``radius_m`` searches only the tiles within that radius (a last fix, an INS
    estimate). Returns the table of :func:`localise` and one warning per photo whose EXIF GPS
    lies outside the gallery's extent.
    """
    from .gallery import search_gallery

    gallery.check_engine(engine)
    image_paths = [Path(p) for p in image_paths]
    poses = photo_poses(image_paths)
    used_headings = query_headings(image_paths, poses, headings, north_up=engine.north_up,
                                   unrotated=unrotated)
    warnings = extent_warnings(image_paths, poses, gallery.extent(),
                               gallery.tiles[["lon", "lat"]].to_numpy(np.float64))
    features = engine.embed_files(image_paths, headings=used_headings, batch_size=batch_size,
                                  progress=progress, view="uav")
    found = search_gallery(gallery, features, max(top_k, refine_k, confidence_k), near=near,
                           radius_m=radius_m, use_faiss=use_faiss)
    table = localise_ranked(found, gallery.tiles, temperature=engine.tau, top_k=top_k,
                            refine_k=refine_k, confidence_k=confidence_k)
    return with_photo_columns(table, image_paths, poses, used_headings), warnings
