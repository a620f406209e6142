"""Real drone photos as UAV views: their pose from EXIF and DJI XMP, and their place in an index.

The EXIF reader here walks the JPEG segments and TIFF directories itself instead of going through
an imaging library: it needs a handful of tags, reads no pixels, and keeps the position arithmetic
(degrees, minutes, seconds as rationals) in one place that tests can check against PIL's parse.

A photo sits at the camera's true position, which is usually between grid locations; it joins the
index as a UAV view of its nearest location, with the distance to that location as ``offset_m``.
"""

from __future__ import annotations

import os
import re
import struct
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyproj
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from .errors import InputError
from .geodesy import haversine_m, unit_vectors
from .index import index_path, make_tiles, read_index, update_index

PHOTO_SUFFIXES = {".jpg", ".jpeg"}
TILE_PREFIX = "photo_"

# The 35 mm equivalent focal length is defined on the 43.27 mm diagonal of a 36 x 24 mm frame.
# Drone cameras have 4:3 sensors and record wider formats (16:9) as crops of the full width, so
# the image width spans 4/5 of that diagonal.
EQUIVALENT_FRAME_WIDTH_MM = 43.27 * 0.8

_WGS84 = pyproj.Geod(ellps="WGS84")
_DJI_NS = "http://www.dji.com/drone-dji/1.0/"
_EXIF_HEADER = b"Exif\x00\x00"
_XMP_HEADER = b"http://ns.adobe.com/xap/1.0/\x00"
# Start-of-frame markers carry the image size; C4 (Huffman tables), C8 and CC are not frames.
_SOF_MARKERS = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_TIFF_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8, 11: 4, 12: 8}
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


def _jpeg_segments(data: bytes, path: Path):
    """Yield (marker, payload) for the header segments of a JPEG, up to the compressed data."""
    if data[:2] != b"\xff\xd8":
        raise InputError(path, "not a JPEG file")
    position = 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            raise InputError(path, f"corrupt JPEG: no segment marker at byte {position}")
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte before a marker
            position += 1
            continue
        if marker == 0xDA:  # start of scan: no more metadata
            return
        (length,) = struct.unpack(">H", data[position + 2 : position + 4])
        yield marker, data[position + 4 : position + 2 + length]
        position += 2 + length


class _Tiff:
    """Reads the directories of the TIFF structure inside an EXIF segment."""

    def __init__(self, data: bytes, path: Path):
        self.data, self.path = data, path
        order = data[:2]
        if order not in (b"II", b"MM"):
            raise InputError(path, "corrupt EXIF: unknown byte order")
        self.order = "<" if order == b"II" else ">"
        magic, self.first_ifd = self._unpack("HI", 2)
        if magic != 42:
            raise InputError(path, "corrupt EXIF: bad TIFF header")

    def _unpack(self, fmt: str, offset: int):
        try:
            return struct.unpack_from(self.order + fmt, self.data, offset)
        except struct.error as exc:
            raise InputError(self.path, f"corrupt EXIF: directory runs past the segment ({exc})")

    def directory(self, offset: int) -> dict[int, object]:
        """Tag -> value (a tuple for numbers, str for ASCII, bytes for undefined)."""
        (count,) = self._unpack("H", offset)
        entries = {}
        for entry in range(offset + 2, offset + 2 + 12 * count, 12):
            tag, kind, n = self._unpack("HHI", entry)
            size = _TIFF_TYPE_SIZES.get(kind)
            if size is None:
                continue
            start = entry + 8 if n * size <= 4 else self._unpack("I", entry + 8)[0]
            entries[tag] = self._value(kind, n, start)
        return entries

    def _value(self, kind: int, n: int, start: int):
        raw = self.data[start : start + n * _TIFF_TYPE_SIZES[kind]]
        if len(raw) < n * _TIFF_TYPE_SIZES[kind]:
            raise InputError(self.path, "corrupt EXIF: value runs past the segment")
        if kind == 2:
            return raw.split(b"\x00", 1)[0].decode("ascii", "replace").strip()
        if kind == 7:
            return raw
        if kind in (5, 10):
            parts = struct.unpack(self.order + ("I" if kind == 5 else "i") * (2 * n), raw)
            return tuple(
                num / den if den else float("nan") for num, den in zip(parts[::2], parts[1::2])
            )
        code = {1: "B", 3: "H", 4: "I", 9: "i", 11: "f", 12: "d"}[kind]
        return struct.unpack(self.order + code * n, raw)


def _degrees(dms, ref: str, path: Path, name: str) -> float:
    if not isinstance(dms, tuple) or len(dms) != 3 or not all(np.isfinite(dms)):
        raise InputError(path, f"EXIF GPS {name} is not three valid rationals")
    value = dms[0] + dms[1] / 60 + dms[2] / 3600
    return -value if ref.upper() in ("S", "W") else value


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
                    values[key[len(prefix) :]] = float(text)
                except ValueError:
                    pass
    return values


def read_pose(path: str | os.PathLike) -> PhotoPose:
    """The pose of one JPEG photo: EXIF GPS position, DJI XMP height above ground and heading."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from exc
    gps, exif, xmp, size = None, {}, {}, None
    for marker, payload in _jpeg_segments(data, path):
        if marker == 0xE1 and payload.startswith(_EXIF_HEADER) and gps is None:
            tiff = _Tiff(payload[len(_EXIF_HEADER) :], path)
            first = tiff.directory(tiff.first_ifd)
            gps = tiff.directory(first[_GPS_IFD][0]) if _GPS_IFD in first else {}
            exif = tiff.directory(first[_EXIF_IFD][0]) if _EXIF_IFD in first else {}
        elif marker == 0xE1 and payload.startswith(_XMP_HEADER):
            xmp = _dji_values(payload[len(_XMP_HEADER) :], path)
        elif marker in _SOF_MARKERS and len(payload) >= 5:
            height_px, width_px = struct.unpack(">HH", payload[1:5])
            size = (width_px, height_px)
    if not gps or 2 not in gps or 4 not in gps:
        raise InputError(path, "no GPS position in EXIF")
    if size is None or 0 in size:
        raise InputError(path, "corrupt JPEG: no image size")
    lat = _degrees(gps[2], str(gps.get(1, "N")), path, "latitude")
    lon = _degrees(gps[4], str(gps.get(3, "E")), path, "longitude")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise InputError(path, f"EXIF GPS position ({lon}, {lat}) is outside the globe")
    altitude = None
    if 6 in gps and np.isfinite(gps[6][0]):
        below_sea = isinstance(gps.get(5), bytes) and gps[5][:1] == b"\x01"
        altitude = -gps[6][0] if below_sea else gps[6][0]
    # The gimbal carries the camera, so its yaw is the image's heading; the airframe's is a
    # fallback for cameras fixed to the body.
    heading = xmp.get("GimbalYawDegree", xmp.get("FlightYawDegree"))
    focal = exif.get(_FOCAL_35MM)
    date = exif.get(_DATE_ORIGINAL)
    return PhotoPose(
        path=path,
        lon=lon,
        lat=lat,
        width_px=size[0],
        height_px=size[1],
        altitude_msl_m=altitude,
        height_above_ground_m=xmp.get("RelativeAltitude"),
        heading_deg=None if heading is None else heading % 360.0,
        focal_length_35mm=float(focal[0]) if focal and focal[0] else None,
        date=date[:10].replace(":", "-") if isinstance(date, str) and len(date) >= 10 else None,
        taken_at=_taken_at(date, exif.get(_SUBSEC_ORIGINAL)),
    )


def _taken_at(date, subsec) -> str | None:
    """'YYYY:MM:DD HH:MM:SS' (+ sub-second digits) as ISO 8601; None when absent or malformed
    (cameras without a set clock write blanks or zeros)."""
    if not isinstance(date, str):
        return None
    try:
        moment = datetime.strptime(date[:19], "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    if isinstance(subsec, str) and subsec.isdigit():
        moment = moment.replace(microsecond=int(subsec[:6].ljust(6, "0")))
    return moment.isoformat()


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
            poses.append(read_pose(photo))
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
        raise InputError(
            index_path(dataset_dir),
            f"already holds {int(clash.sum())} of these photos ({names} ...); use --overwrite",
        )
    tiles = pd.concat([existing[~clash], result.tiles], ignore_index=True)
    update_index(
        dataset_dir,
        tiles=gpd.GeoDataFrame(tiles, geometry="geometry", crs=existing.crs),
        meta={"photos": {"source": os.fspath(photo_dir), "count": len(result.tiles)}},
    )
    return result
