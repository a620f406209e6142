"""Real drone photos as UAV views: their pose from EXIF and DJI XMP, and their place in an index.

EXIF is read by Pillow (headers only, no pixels); every value is then checked for its type, count
and range here, since a malformed file can hold anything. The DJI XMP packet is parsed here.

A photo sits at the camera's true position, which is usually between grid locations; it joins the
index as a UAV view of its nearest location, with the distance to that location as ``offset_m``.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import warnings
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyproj
from PIL import Image
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from .errors import InputError
from .geodesy import haversine_m, unit_vectors
from .index import IMAGE_ROOTS, index_path, make_tiles, read_index, update_index
from .outputs import OutputExists, holds_lock

PHOTO_SUFFIXES = {".jpg", ".jpeg"}
MIN_MAX_OFFSET_M = 50.0
TILE_PREFIX = "photo_"

# The 35 mm equivalent focal length is defined on the 43.27 mm diagonal of a 36 x 24 mm frame.
# Drone cameras have 4:3 sensors and record wider formats (16:9) as crops of the full width, so
# the image width spans 4/5 of that diagonal.
EQUIVALENT_FRAME_WIDTH_MM = 43.27 * 0.8

_WGS84 = pyproj.Geod(ellps="WGS84")
_DJI_NS = "http://www.dji.com/drone-dji/1.0/"
_GPS_IFD, _EXIF_IFD = 0x8825, 0x8769
_FOCAL_35MM, _DATE_ORIGINAL, _SUBSEC_ORIGINAL = 0xA405, 0x9003, 0x9291


@dataclass(frozen=True)
class PhotoPose:
    """Where and how a photo was taken; optional fields are None when the file does not say."""

    path: Path
    lon: float
    lat: float
    width_px: int
    height_px: int
    altitude_msl_m: float | None = None
    height_above_ground_m: float | None = None
    heading_deg: float | None = None
    focal_length_35mm: float | None = None
    date: str | None = None
    # EXIF DateTimeOriginal as ISO 8601 local time (EXIF has no zone), with SubSecTimeOriginal.
    taken_at: str | None = None

    def seconds_since(self, earlier: "PhotoPose") -> float | None:
        """Seconds from ``earlier``'s shot to this one, or None when either lacks a time."""
        if self.taken_at is None or earlier.taken_at is None:
            return None
        return (datetime.fromisoformat(self.taken_at)
                - datetime.fromisoformat(earlier.taken_at)).total_seconds()

    def ground_size_m(self) -> tuple[float, float] | None:
        """Width and height on the ground of a nadir shot, or None without height or lens."""
        if not self.height_above_ground_m or not self.focal_length_35mm:
            return None
        width = self.height_above_ground_m * EQUIVALENT_FRAME_WIDTH_MM / self.focal_length_35mm
        return width, width * self.height_px / self.width_px

    def horizontal_fov_deg(self) -> float | None:
        """The camera's horizontal field of view from the 35 mm equivalent focal length, or None."""
        if not self.focal_length_35mm:
            return None
        return math.degrees(2.0 * math.atan(EQUIVALENT_FRAME_WIDTH_MM / (2.0 * self.focal_length_35mm)))

    def footprint(self) -> Polygon | None:
        """The ground rectangle of a nadir shot, image top towards the heading (else north)."""
        size = self.ground_size_m()
        if size is None:
            return None
        return ground_rectangle(self.lon, self.lat, size[0], size[1], self.heading_deg or 0.0)


def ground_rectangle(lon, lat, width_m, height_m, heading_deg=0.0) -> Polygon:
    """A WGS84 polygon of ``width_m`` x ``height_m`` ground metres centred on (lon, lat).

    ``height_m`` runs along ``heading_deg`` (clockwise from north). Corners are placed with
    geodesic forward steps on the WGS84 ellipsoid, so the sides are true ground metres at any
    latitude.
    """
    heading = np.radians(heading_deg)
    right = np.array([1, 1, -1, -1]) * width_m / 2
    forward = np.array([-1, 1, 1, -1]) * height_m / 2
    east = right * np.cos(heading) + forward * np.sin(heading)
    north = -right * np.sin(heading) + forward * np.cos(heading)
    azimuth = np.degrees(np.arctan2(east, north))
    corner_lon, corner_lat, _ = _WGS84.fwd(
        np.full(4, lon, dtype=float), np.full(4, lat, dtype=float), azimuth, np.hypot(east, north)
    )
    return Polygon(zip(corner_lon, corner_lat))


def _number(value) -> float | None:
    """A finite float from an EXIF number (int, float or Pillow's IFDRational), else None."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    try:
        number = float(value)
    except (ValueError, ZeroDivisionError, OverflowError):
        return None
    return number if math.isfinite(number) else None


def _degrees(dms, ref, path: Path, name: str, limit: float) -> float:
    """Degrees from EXIF's (degrees, minutes, seconds) rationals and its N/S or E/W reference."""
    parts = [_number(v) for v in dms] if isinstance(dms, tuple) and len(dms) == 3 else [None]
    if None in parts or min(parts) < 0 or parts[1] >= 60 or parts[2] >= 60 + 1e-6:
        raise InputError(path, f"EXIF GPS {name} is not three valid rationals ({dms!r:.60})")
    value = parts[0] + parts[1] / 60 + parts[2] / 3600
    if value > limit:
        raise InputError(path, f"EXIF GPS {name} {value:g} is beyond {limit:g} degrees")
    if isinstance(ref, bytes):
        ref = ref.decode("ascii", "replace")
    ref = ref.strip("\x00 ").upper() if isinstance(ref, str) else ""
    return -value if ref in ("S", "W") else value


def _ifd(exif, tag: int) -> dict:
    """A sub-directory of the EXIF data as a dict ({} when absent)."""
    directory = exif.get_ifd(tag)
    return dict(directory) if directory else {}


def _dji_values(xmp: bytes, path: Path) -> dict[str, float]:
    """Numeric drone-dji properties, written either as attributes or as elements in the XMP."""
    # The packet wraps the metadata in <?xpacket?> instructions and padding; parse only the core.
    match = re.search(rb"<x:xmpmeta.*?</x:xmpmeta>", xmp, re.S)
    if match is None:
        return {}
    try:
        root = ElementTree.fromstring(match.group(0))
    except ElementTree.ParseError as exc:
        raise InputError(path, f"unreadable XMP packet ({exc})") from exc
    values = {}
    prefix = "{" + _DJI_NS + "}"
    for element in root.iter():
        pairs = list(element.attrib.items())
        if element.tag.startswith(prefix) and element.text:
            pairs.append((element.tag, element.text))
        for key, text in pairs:
            if key.startswith(prefix):
                try:
                    number = float(text)
                except ValueError:
                    continue
                if math.isfinite(number):
                    values[key[len(prefix) :]] = number
    return values


def _headers(path: Path):
    """(width, height, GPS directory, EXIF directory, XMP packet) read by Pillow, no pixels."""
    try:
        with warnings.catch_warnings():
            # Pillow warns about each malformed tag; read_pose judges the values instead.
            warnings.simplefilter("ignore")
            with Image.open(path) as image:
                if image.format not in ("JPEG", "MPO"):  # DJI writes MPO: JPEG plus a preview
                    raise InputError(path, f"not a JPEG file ({image.format or 'unknown'} format)")
                exif = image.getexif()
                return (*image.size, _ifd(exif, _GPS_IFD), _ifd(exif, _EXIF_IFD),
                        image.info.get("xmp", b""))
    except InputError:
        raise
    except Image.DecompressionBombError as exc:
        raise InputError(path, str(exc).split(", could be")[0]) from None
    except OSError as exc:  # not found, unreadable, UnidentifiedImageError
        raise InputError(path, f"cannot read the photo ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 - malformed EXIF makes Pillow raise many types
        raise InputError(path, f"corrupt EXIF or JPEG header ({type(exc).__name__}: {exc})"
                         ) from None


def _heading(xmp: dict[str, float]) -> float | None:
    # The gimbal carries the camera, so its yaw is the image's heading; the airframe's is a
    # fallback for cameras fixed to the body.
    return xmp.get("GimbalYawDegree", xmp.get("FlightYawDegree"))


def read_heading(path: str | os.PathLike) -> float | None:
    """The DJI XMP heading of a JPEG photo, in [0, 360), or None: with or without GPS, since a
    UAV whose GPS is lost still knows its heading from its compass."""
    path = Path(path)
    *_, xmp_packet = _headers(path)
    heading = _heading(_dji_values(xmp_packet if isinstance(xmp_packet, bytes) else b"", path))
    return None if heading is None else heading % 360.0


def read_pose(path: str | os.PathLike) -> PhotoPose:
    """The pose of one JPEG photo: EXIF GPS position, DJI XMP height above ground and heading.

    Every value is checked for its type and range, so a malformed file gives one InputError
    naming it, never a wrong pose or another exception.
    """
    path = Path(path)
    width_px, height_px, gps, exif, xmp_packet = _headers(path)
    if width_px < 1 or height_px < 1:
        raise InputError(path, "corrupt JPEG: no image size")
    if 2 not in gps or 4 not in gps:
        raise InputError(path, "no GPS position in EXIF")
    lat = _degrees(gps[2], gps.get(1, "N"), path, "latitude", 90.0)
    lon = _degrees(gps[4], gps.get(3, "E"), path, "longitude", 180.0)
    altitude = _number(gps.get(6))
    if altitude is not None:
        reference = gps.get(5)
        below_sea = reference in (1, b"\x01") or (isinstance(reference, bytes) and reference[:1] == b"\x01")
        altitude = -altitude if below_sea else altitude
    xmp = _dji_values(xmp_packet if isinstance(xmp_packet, bytes) else b"", path)
    heading = _heading(xmp)
    height = xmp.get("RelativeAltitude")
    focal = _number(exif.get(_FOCAL_35MM))
    date = exif.get(_DATE_ORIGINAL)
    return PhotoPose(
        path=path,
        lon=lon,
        lat=lat,
        width_px=width_px,
        height_px=height_px,
        altitude_msl_m=altitude,
        height_above_ground_m=height if height is not None and height > 0 else None,
        heading_deg=None if heading is None else heading % 360.0,
        focal_length_35mm=focal if focal is not None and focal > 0 else None,
        date=_exif_date(date),
        taken_at=_taken_at(date, exif.get(_SUBSEC_ORIGINAL)),
    )


def _exif_date(value) -> str | None:
    """'YYYY-MM-DD' from EXIF's 'YYYY:MM:DD HH:MM:SS', or None when it is not that."""
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str):
        return None
    found = re.match(r"(\d{4}):(\d{2}):(\d{2})", value.strip())
    return "-".join(found.groups()) if found else None


def _taken_at(date, subsec) -> str | None:
    """'YYYY:MM:DD HH:MM:SS' (+ sub-second digits) as ISO 8601; None when absent or malformed
    (cameras without a set clock write blanks or zeros)."""
    if not isinstance(date, str):
        return None
    try:
        moment = datetime.strptime(date[:19], "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    if isinstance(subsec, str) and subsec.strip().isdigit():
        moment = moment.replace(microsecond=int(subsec.strip()[:6].ljust(6, "0")))
    return moment.isoformat()


def check_decodes(path: Path) -> None:
    """Decode the whole photo (at 1/8 scale, which still reads every byte of the scan) so a
    truncated or corrupt file is refused when it is added, not when it is first used."""
    try:
        with Image.open(path) as image:
            image.draft("RGB", (max(1, image.width // 8), max(1, image.height // 8)))
            image.load()
    except Image.DecompressionBombError as exc:
        raise InputError(path, str(exc).split(", could be")[0]) from None
    except Exception as exc:  # noqa: BLE001 - a decoder reports damage with many types
        raise InputError(path, f"the image data is damaged ({exc})") from None


def find_photos(directory: str | os.PathLike) -> list[Path]:
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(directory, "not a directory")
    photos = sorted(p for p in directory.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    if not photos:
        raise InputError(directory, "no .jpg/.jpeg photos here")
    return photos


@dataclass
class PhotoImport:
    tiles: gpd.GeoDataFrame  # the new UAV rows, as written
    skipped: list[str]  # one message per photo left out under skip_bad


def nearest_locations(locations: gpd.GeoDataFrame, lon, lat) -> tuple[np.ndarray, np.ndarray]:
    """Row of the nearest of ``locations`` for each point, and the distance to it in metres."""
    tree = cKDTree(unit_vectors(locations["lon"].to_numpy(), locations["lat"].to_numpy()))
    _, nearest = tree.query(unit_vectors(lon, lat))
    nearest = np.atleast_1d(nearest)
    distance = haversine_m(
        lon, lat, locations["lon"].to_numpy()[nearest], locations["lat"].to_numpy()[nearest]
    )
    return nearest, np.atleast_1d(distance)


def photo_tiles(
    photos: list[Path],
    locations: gpd.GeoDataFrame,
    root: Path,
    *,
    skip_bad: bool = False,
    max_offset_m: float | None = None,
) -> PhotoImport:
    """UAV tile rows for ``photos`` attached to their nearest of ``locations``.

    Image paths are stored relative to ``root`` (the index directory); the photos are not copied.
    """
    poses, skipped = [], []
    for photo in photos:
        try:
            pose = read_pose(photo)
            check_decodes(pose.path)
            poses.append(pose)
        except InputError as exc:
            if not skip_bad:
                raise
            skipped.append(str(exc))
    if not poses:
        return PhotoImport(make_tiles([], []), skipped)
    lon = np.array([p.lon for p in poses])
    lat = np.array([p.lat for p in poses])
    nearest, offset = nearest_locations(locations, lon, lat)
    records, footprints = [], []
    for pose, where, distance in zip(poses, nearest, offset):
        if max_offset_m is not None and distance > max_offset_m:
            fault = InputError(
                pose.path,
                f"{distance:.1f} m from the nearest location (limit {max_offset_m:g} m): "
                "the photo lies outside the dataset's area",
            )
            if not skip_bad:
                raise fault
            skipped.append(str(fault))
            continue
        size = pose.ground_size_m()
        records.append(
            {
                "tile_id": TILE_PREFIX + pose.path.stem,
                "location_id": locations["location_id"].iloc[where],
                "platform": "uav",
                "epoch": pose.date or "",
                "altitude_m": pose.height_above_ground_m,
                "heading_deg": pose.heading_deg,
                "gsd_m": np.nan if size is None else size[0] / pose.width_px,
                "lon": pose.lon,
                "lat": pose.lat,
                "nodata_fraction": 0.0,
                "location": os.path.relpath(pose.path.resolve(), root.resolve()),
                "offset_m": float(distance),
            }
        )
        footprints.append(pose.footprint())
    return PhotoImport(make_tiles(records, footprints), skipped)


def default_max_offset_m(locations: gpd.GeoDataFrame) -> float:
    """How far from its nearest location a photo of the dataset's area can be: twice the
    median spacing of the locations, at least MIN_MAX_OFFSET_M (a photo 11,000 km away is a
    mistake, not a view)."""
    if len(locations) < 2:
        return MIN_MAX_OFFSET_M
    points = unit_vectors(locations["lon"].to_numpy(), locations["lat"].to_numpy())
    _, nearest = cKDTree(points).query(points, k=2)
    lon, lat = locations["lon"].to_numpy(), locations["lat"].to_numpy()
    spacing = np.median(haversine_m(lon, lat, lon[nearest[:, 1]], lat[nearest[:, 1]]))
    return max(MIN_MAX_OFFSET_M, 2.0 * float(spacing))


@holds_lock("dataset_dir")
def add_photos(
    photo_dir: str | os.PathLike,
    dataset_dir: str | os.PathLike,
    *,
    skip_bad: bool = False,
    max_offset_m: float | None = None,
    overwrite: bool = False,
) -> PhotoImport:
    """Add every JPEG in ``photo_dir`` to the index of ``dataset_dir`` as a UAV view."""
    index = read_index(dataset_dir)
    if index.locations.empty:
        raise InputError(index_path(dataset_dir), "the index has no locations to attach photos to")
    if max_offset_m is None:
        max_offset_m = default_max_offset_m(index.locations)
    result = photo_tiles(
        find_photos(photo_dir), index.locations, index.root,
        skip_bad=skip_bad, max_offset_m=max_offset_m,
    )
    if result.tiles.empty:
        raise InputError(photo_dir, "no usable photo (all were skipped)")
    existing = index.tiles
    clash = existing["tile_id"].isin(result.tiles["tile_id"])
    if clash.any() and not overwrite:
        names = ", ".join(existing.loc[clash, "tile_id"].head(3))
        raise OutputExists(index_path(dataset_dir),
                           f"already holds {int(clash.sum())} of these photos ({names} ...)")
    tiles = pd.concat([existing[~clash], result.tiles], ignore_index=True)
    update_index(
        dataset_dir,
        tiles=gpd.GeoDataFrame(tiles, geometry="geometry", crs=existing.crs),
        meta={"photos": {"source": os.fspath(photo_dir), "count": len(result.tiles)},
              IMAGE_ROOTS: sorted({*index.meta.get(IMAGE_ROOTS, []),
                                   os.fspath(Path(photo_dir).resolve())})},
    )
    return result
