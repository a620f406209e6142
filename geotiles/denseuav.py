"""The DenseUAV benchmark read in place into an index, and the paper's satellite settings.

Layout (as DenseUAV publishes it): ``train/drone/<id>/H80.JPG H90.JPG H100.JPG``, ``train/satellite/<id>/``
with ``H80.tif H90.tif H100.tif`` and their ``_old`` twins, the same under ``test/query_drone``
and ``test/gallery_satellite``, and GPS lines ``<path> E<lon> N<lat> [<altitude>]`` in
``Dense_GPS_train.txt`` / ``Dense_GPS_test.txt``. Folder names are the location ids.

Choices recorded here because DenseUAV does not publish them:
- Epochs are years, '2022' for the current images and '2020' for ``_old`` (the paper's dates),
  so that sorting epoch labels puts the newest last, as it does for the ISO dates of other
  datasets; :func:`select_setting` relies on that.
- Footprints: DenseUAV gives none. Every image gets a nominal north-up square centred on its GPS
  position whose side in metres is its height label (H80 -> 80 m), and ``scale`` holds that side.
  The squares order the three scales correctly and make overlap bookkeeping between locations
  (20 m apart) meaningful; they are not pixel-accurate ground extents.
- The gallery folder ``test/gallery_satellite`` repeats the training locations' satellite images;
  each location is indexed once, from ``train/satellite`` for training locations.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import geopandas as gpd

from .errors import InputError
from .index import IMAGE_ROOTS, make_locations, make_tiles, write_index
from .outputs import check_destination, staged_folder
from .photo_pose import ground_rectangle

HEIGHTS = (80, 90, 100)
EPOCH_LABELS = {"": "2022", "_old": "2020"}  # satellite file suffix -> epoch
GPS_FILES = {"train": "Dense_GPS_train.txt", "test": "Dense_GPS_test.txt"}
FOLDERS = {  # split -> (drone folder, satellite folder)
    "train": ("train/drone", "train/satellite"),
    "test": ("test/query_drone", "test/gallery_satellite"),
}
SETTINGS = range(1, 7)


@dataclass
class DenseUavImport:
    locations: gpd.GeoDataFrame
    tiles: gpd.GeoDataFrame
    skipped: list[str] = field(default_factory=list)


@dataclass
class _GpsFile:
    location_position: dict[str, tuple[float, float]]  # folder id -> location centre
    image_position: dict[str, tuple[float, float]]  # image path (as written) -> position


def _parse_gps_line(line: str, path: Path, number: int) -> tuple[list[str], float, float]:
    """(image path parts, lon, lat) of one line, or InputError naming the file and line.

    The line itself is never quoted, only described: the file may be anything (a symlink to a
    system file), and its contents do not belong in a message that logs and users pass on."""
    fields = line.split()
    where = f"line {number}"
    if len(fields) not in (3, 4):
        raise InputError(path, f"{where}: expected '<path> E<lon> N<lat> [<altitude>]', found "
                               f"{len(fields)} field(s)")
    image, east, north = fields[:3]
    parts = image.replace("\\", "/").split("/")
    if len(parts) < 3:
        raise InputError(path, f"{where}: its image path is not <split>/<kind>/<id>/<file>")
    if not (east[:1].upper() == "E" and north[:1].upper() == "N"):
        raise InputError(path, f"{where}: longitude must start with E and latitude with N")
    try:
        lon, lat = float(east[1:]), float(north[1:])
        if len(fields) == 4:
            float(fields[3])
    except ValueError:
        raise InputError(path, f"{where}: its longitude, latitude or altitude is not a "
                               "number") from None
    if any(part in ("", ".", "..") for part in parts):
        raise InputError(path, f"{where}: its image path has an empty, '.' or '..' part")
    if not (-180 <= lon <= 180 and -90 <= lat <= 90):
        raise InputError(path, f"{where}: its position is outside the globe (longitude beyond "
                               "180 degrees or latitude beyond 90)")
    return parts, lon, lat


def _decode_line(raw: bytes, path: Path, number: int) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"line {number} is not UTF-8 text (byte {raw[exc.start]:#04x} at "
                               f"column {exc.start + 1})") from None


def read_gps_file(path: Path, skipped: list[str] | None = None) -> _GpsFile:
    """Positions from a Dense_GPS file; a malformed line raises, or is listed in ``skipped``."""
    try:
        lines = path.read_bytes().splitlines()
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from exc
    result = _GpsFile({}, {})
    for number, raw in enumerate(lines, start=1):
        try:
            line = _decode_line(raw, path, number)
            if not line.strip():
                continue
            parts, lon, lat = _parse_gps_line(line, path, number)
        except InputError as exc:
            if skipped is None:
                raise
            skipped.append(str(exc))
            continue
        folder = parts[-2]
        # A satellite crop is centred on its location, so its line is the location's centre;
        # otherwise the folder's first line is.
        if "satellite" in parts[-3]:
            result.location_position[folder] = (lon, lat)
        else:
            result.location_position.setdefault(folder, (lon, lat))
        result.image_position["/".join(parts)] = (lon, lat)
    return result


def _location_tiles(root, out_dir, split, location_id, position, images) -> list[tuple]:
    """Tile rows and footprints for one location; InputError for a missing folder or image.

    ``root`` and ``out_dir`` come resolved, so the image paths are joined, not resolved one by
    one (tens of thousands of system calls on the full dataset).
    """
    drone_folder, satellite_folder = (Path(folder) / location_id for folder in FOLDERS[split])
    for folder in (drone_folder, satellite_folder):
        if not (root / folder).is_dir():
            raise InputError(root / folder, f"missing folder for location {location_id}")
    rows, footprints = [], {}  # the two epochs of a scale share one footprint

    def add(relative: Path, **columns):
        if not (root / relative).is_file():
            raise InputError(root / relative, f"missing image of location {location_id}")
        lon, lat = images.get(relative.as_posix(), position)
        side = columns.get("scale") or columns["altitude_m"]
        if (lon, lat, side) not in footprints:
            footprints[lon, lat, side] = ground_rectangle(lon, lat, side, side)
        row = {
            "location_id": location_id, "lon": lon, "lat": lat,
            "location": os.path.relpath(root / relative, out_dir),
            **columns,
        }
        rows.append((row, footprints[lon, lat, side]))

    for height in HEIGHTS:
        add(drone_folder / f"H{height}.JPG", tile_id=f"{location_id}_uav_H{height}",
            platform="uav", altitude_m=float(height))
    for height in HEIGHTS:
        for suffix, epoch in EPOCH_LABELS.items():
            add(satellite_folder / f"H{height}{suffix}.tif",
                tile_id=f"{location_id}_sat_H{height}{suffix}", platform="satellite",
                scale=height, epoch=epoch)
    return rows


def read_denseuav(
    root: str | os.PathLike, out_dir: str | os.PathLike, *, skip_bad: bool = False
) -> DenseUavImport:
    """Locations (split 'train'/'test') and tiles of a DenseUAV tree; paths relative to out_dir."""
    root, out_dir = Path(root), Path(out_dir)
    if not root.is_dir():
        raise InputError(root, "not a directory")
    skipped: list[str] = []
    gps = {}
    for split, name in GPS_FILES.items():
        if not (root / name).is_file():
            raise InputError(root / name, "missing GPS file of the DenseUAV layout")
        gps[split] = read_gps_file(root / name, skipped if skip_bad else None)
    both = sorted(set(gps["train"].location_position) & set(gps["test"].location_position))
    if both:
        raise InputError(root / GPS_FILES["test"], f"location(s) {', '.join(both[:5])} are also in "
                         f"{GPS_FILES['train']}: DenseUAV folder names are unique across splits")
    for folder in {f for pair in FOLDERS.values() for f in pair}:
        if not (root / folder).is_dir():
            raise InputError(root / folder, "missing folder of the DenseUAV layout")

    known = set(gps["train"].location_position) | set(gps["test"].location_position)
    for folders in FOLDERS.values():
        for folder in folders:
            entries = (root / folder).iterdir()
            for orphan in sorted(p for p in entries if p.is_dir() and p.name not in known):
                fault = InputError(orphan, "folder without a line in the GPS files")
                if not skip_bad:
                    raise fault
                skipped.append(str(fault))

    ids, lon, lat, splits, rows = [], [], [], [], []
    for split in FOLDERS:
        for location_id, position in sorted(gps[split].location_position.items()):
            try:
                location_rows = _location_tiles(
                    root.resolve(), out_dir.resolve(), split, location_id, position,
                    gps[split].image_position,
                )
            except InputError as exc:
                if not skip_bad:
                    raise
                skipped.append(str(exc))
                continue
            ids.append(location_id)
            lon.append(position[0])
            lat.append(position[1])
            splits.append(split)
            rows.extend(location_rows)
    if not ids:
        raise InputError(root, "no usable location")
    tiles = make_tiles([row for row, _ in rows], [footprint for _, footprint in rows])
    return DenseUavImport(make_locations(ids, lon, lat, splits), tiles, skipped)


def select_setting(tiles: gpd.GeoDataFrame, setting: int) -> gpd.GeoDataFrame:
    """The tiles of one of the paper's Table 1 settings; UAV views are always all kept.

    Scales rank from small to big and epoch labels sort oldest to newest, so this works on any
    index: 1-3 = the small, middle or big scale in every epoch (needs exactly three scales),
    4 = every scale of the newest epoch, 5 = everything, 6 = the biggest scale of the newest epoch.
    """
    if setting not in SETTINGS:
        raise InputError(None, f"setting must be 1 to 6, not {setting}")
    satellite = tiles["platform"] == "satellite"
    scales = sorted(tiles.loc[satellite, "scale"].dropna().unique())
    epochs = sorted(tiles.loc[satellite, "epoch"].unique())
    if not scales:
        raise InputError(None, "no satellite tiles with a scale to select a setting from")
    if setting <= 3 and len(scales) != 3:
        raise InputError(None, f"setting {setting} picks one of three scales, but the index has "
                         f"{len(scales)}: {', '.join(str(s) for s in scales)}")
    scale, epoch = tiles["scale"], tiles["epoch"]
    if setting <= 3:
        chosen = scale == scales[setting - 1]
    elif setting == 4:
        chosen = epoch == epochs[-1]
    elif setting == 5:
        chosen = satellite
    else:
        chosen = (scale == scales[-1]) & (epoch == epochs[-1])
    keep = ~satellite | chosen.fillna(False).astype(bool)
    return tiles[keep]


def import_denseuav(
    root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    setting: int | None = None,
    skip_bad: bool = False,
    overwrite: bool = False,
) -> DenseUavImport:
    """Write the index of a DenseUAV tree into ``out_dir`` without copying any image."""
    out_dir = check_destination(out_dir, [root], overwrite=overwrite,
                                command="geotiles import-denseuav")
    result = read_denseuav(root, out_dir, skip_bad=skip_bad)
    if setting is not None:
        result.tiles = select_setting(result.tiles, setting)
    meta = {
        "source": "DenseUAV",
        "denseuav_root": os.fspath(Path(root).resolve()),
        "setting": setting,
        "epochs": {"current": EPOCH_LABELS[""], "_old": EPOCH_LABELS["_old"]},
        "footprints": "nominal north-up squares, side in metres = height label (H80 -> 80 m)",
        "skipped": len(result.skipped),
    }
    meta[IMAGE_ROOTS] = [os.fspath(Path(root).resolve())]
    with staged_folder(out_dir, "geotiles import-denseuav", [root], overwrite=overwrite) as staging:
        write_index(staging, result.locations, result.tiles, meta)
    return result
