"""A drone photo's pose from its headers: EXIF GPS position and time, DJI XMP height above
ground and heading, with its ground footprint.

Two parts of it serve two purposes. The camera's own record (its time, its height above ground,
its heading, its lens) is what positioning uses, and a UAV keeps all of it when its GPS is lost
or jammed. The EXIF GPS position is the truth a fix is measured against, where there is one: it
is required only where a photo is placed by it (``geotiles photos``), never to position one.

EXIF is read by Pillow (headers only, no pixels); every value is then checked for its type, count
and range here, since a malformed file can hold anything. The DJI XMP packet is parsed here.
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

import numpy as np
import pyproj
from PIL import Image, UnidentifiedImageError
from shapely.geometry import Polygon

from .errors import InputError
from .ownership import special_kind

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
    """Where and how a photo was taken; optional fields are None when the file does not say
    (``lon`` and ``lat`` too, for a photo without GPS read with ``require_gps=False``)."""

    path: Path
    lon: float | None
    lat: float | None
    width_px: int
    height_px: int
    altitude_msl_m: float | None = None
    height_above_ground_m: float | None = None
    heading_deg: float | None = None
    focal_length_35mm: float | None = None
    date: str | None = None
    # EXIF DateTimeOriginal as ISO 8601 local time (EXIF has no zone), with SubSecTimeOriginal.
    taken_at: str | None = None

    def seconds_since(self, earlier: PhotoPose) -> float | None:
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
        if size is None or self.lon is None or self.lat is None:
            return None
        return ground_rectangle(self.lon, self.lat, size[0], size[1], self.heading_deg or 0.0)


def ground_rectangle(lon: float, lat: float, width_m: float, height_m: float,
                     heading_deg: float = 0.0) -> Polygon:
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
        raise InputError(path, f"EXIF GPS {name} is not three valid rationals (degrees, "
                               "minutes, seconds)")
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


def refuse_special(path: str | os.PathLike, what: str = "a photo") -> None:
    """Refuse a device, FIFO or socket (or a link to one) standing for an image, before
    anything opens it: opening a FIFO waits for a writer forever, a device never ends. One
    stat; a regular file, a folder or nothing passes (the opener then says what is wrong)."""
    kind = special_kind(path)
    if kind is not None:
        raise InputError(path, f"is {kind}, not {what}")


def _headers(path: Path):
    """(format, width, height, GPS directory, EXIF directory, XMP packet) read by Pillow, no
    pixels. A file Pillow cannot identify is refused as not an image."""
    refuse_special(path)
    try:
        with warnings.catch_warnings():
            # Pillow warns about each malformed tag; read_pose judges the values instead.
            warnings.simplefilter("ignore")
            with Image.open(path) as image:
                exif = image.getexif()
                return (image.format, *image.size, _ifd(exif, _GPS_IFD), _ifd(exif, _EXIF_IFD),
                        image.info.get("xmp", b""))
    except Image.DecompressionBombError as exc:
        raise InputError(path, str(exc).split(", could be")[0]) from None
    except UnidentifiedImageError:
        raise InputError(path, "not an image (no image format Pillow knows)") from None
    except OSError as exc:  # not found, unreadable
        raise InputError(path, f"cannot read the photo ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 - malformed EXIF makes Pillow raise many types
        raise InputError(path, f"corrupt EXIF or image header ({type(exc).__name__}: {exc})"
                         ) from None


def _heading(xmp: dict[str, float]) -> float | None:
    # The gimbal carries the camera, so its yaw is the image's heading; the airframe's is a
    # fallback for cameras fixed to the body.
    return xmp.get("GimbalYawDegree", xmp.get("FlightYawDegree"))


def read_pose(path: str | os.PathLike, *, require_gps: bool = True) -> PhotoPose:
    """The pose of one photo: EXIF GPS position and time, DJI XMP height above ground and
    heading, the 35 mm equivalent focal length.

    ``require_gps`` (``geotiles photos``, which places a photo by its GPS): a JPEG whose EXIF
    has no valid GPS position is an InputError. Without it (positioning, where the GPS is only
    the truth): any image Pillow reads, with ``lon`` and ``lat`` None when its GPS is absent or
    unusable (a receiver without a fix writes empty or zero rationals); the rest is read alike.

    Every value is checked for its type and range, so a malformed file gives one InputError
    naming it, never a wrong pose or another exception; a file that is not an image is one.
    """
    path = Path(path)
    image_format, width_px, height_px, gps, exif, xmp_packet = _headers(path)
    if require_gps and image_format not in ("JPEG", "MPO"):  # DJI writes MPO: JPEG + preview
        raise InputError(path, f"not a JPEG file ({image_format or 'unknown'} format)")
    if width_px < 1 or height_px < 1:
        raise InputError(path, "corrupt image: no image size")
    try:
        lon, lat, altitude = _gps_position(gps, path)
    except InputError:
        if require_gps:
            raise
        lon = lat = altitude = None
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


def _gps_position(gps: dict, path: Path) -> tuple[float, float, float | None]:
    """(lon, lat, altitude above sea level or None) of the EXIF GPS directory."""
    if 2 not in gps or 4 not in gps:
        raise InputError(path, "no GPS position in EXIF")
    lat = _degrees(gps[2], gps.get(1, "N"), path, "latitude", 90.0)
    lon = _degrees(gps[4], gps.get(3, "E"), path, "longitude", 180.0)
    altitude = _number(gps.get(6))
    if altitude is not None:
        reference = gps.get(5)
        below_sea = reference in (1, b"\x01") or (isinstance(reference, bytes) and reference[:1] == b"\x01")
        altitude = -altitude if below_sea else altitude
    return lon, lat, altitude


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
    refuse_special(path)
    try:
        with Image.open(path) as image:
            image.draft("RGB", (max(1, image.width // 8), max(1, image.height // 8)))
            image.load()
    except Image.DecompressionBombError as exc:
        raise InputError(path, str(exc).split(", could be")[0]) from None
    except Exception as exc:  # noqa: BLE001 - a decoder reports damage with many types
        raise InputError(path, f"the image data is damaged ({exc})") from None


PHOTO_SUFFIXES = {".jpg", ".jpeg"}


def find_photos(directory: str | os.PathLike) -> list[Path]:
    """The photos of a folder (.jpg, .jpeg), sorted by name. A FIFO or a device among them is
    listed too, not passed over: :func:`read_pose` refuses it before opening it."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(directory, "not a directory")
    photos = sorted(p for p in directory.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    if not photos:
        raise InputError(directory, "no .jpg/.jpeg photos here")
    return photos
