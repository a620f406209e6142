"""Ordered frames of a flight, from the three places they come from.

- a simulated flight in an index (`geotiles fly`): its UAV tiles with one ``sequence_id``,
  ordered by ``frame``, with their true lon/lat;
- a folder of drone photos, ordered by their EXIF DateTimeOriginal (truth: the EXIF GPS;
  heading: the DJI gimbal yaw); photos without a time are refused unless an interval is given,
  which orders them by file name instead;
- a CSV ``path,time_s[,heading_deg,altitude_m]`` (frames taken from a video, say; paths
  relative to the CSV's folder), with no truth.

Every reader checks what the filter needs: two frames or more, times that increase strictly.
"""

from __future__ import annotations

import os
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.index import Index, index_path
from geotiles.photo_pose import find_photos, read_pose

CSV_COLUMNS = ("path", "time_s")
CSV_OPTIONAL = ("heading_deg", "altitude_m")


@dataclass
class Sequence:
    """One flight's frames in order. ``heading_deg``, ``altitude_m`` and ``true_lonlat`` (F, 2)
    are NaN where unknown. ``source``: where the frames come from, 'index' (a simulated flight:
    ``frame_ids`` are its UAV tile ids), 'photos' or 'csv'. ``fixes`` (F, 3): lon, lat and sigma
    in metres of a position fix of another stage, NaN where a frame has none; None: no fixes
    at all (`g2cl track --register` makes them from registration instead)."""

    sequence_id: str
    frame_ids: list[str]
    images: list[Path]
    time_s: np.ndarray
    heading_deg: np.ndarray
    altitude_m: np.ndarray
    true_lonlat: np.ndarray
    source: str
    fixes: np.ndarray | None = None

    def has_truth(self) -> bool:
        return bool(np.isfinite(self.true_lonlat).all())


def checked(sequence: Sequence, source: str | os.PathLike | None) -> Sequence:
    """``sequence`` when the filter can run on it; an :class:`InputError` naming ``source``."""
    if len(sequence.images) < 2:
        raise InputError(source, f"sequence {sequence.sequence_id!r} has {len(sequence.images)} "
                         "frame(s): tracking needs at least 2")
    times = sequence.time_s
    if not np.isfinite(times).all():
        raise InputError(source, f"sequence {sequence.sequence_id!r} has frames without a time")
    steps = np.diff(times)
    if (steps <= 0).any():
        at = int(np.argmax(steps <= 0)) + 1
        raise InputError(source, f"times do not increase in sequence {sequence.sequence_id!r}: "
                         f"frame {sequence.frame_ids[at]} at {times[at]:g} s comes after "
                         f"{times[at - 1]:g} s")
    for image in sequence.images:
        if not image.is_file():
            raise InputError(image, "no such image file")
    return sequence


def index_sequences(index: Index, sequence_ids: Collection[str] | None = None) -> list[Sequence]:
    """The simulated flights of an index (all, or those of ``sequence_ids``), by id."""
    frames = index.uav()
    frames = frames[frames["sequence_id"] != ""]
    wanted = sorted(frames["sequence_id"].unique()) if not sequence_ids else list(sequence_ids)
    source = index_path(index.root)
    if not wanted:
        raise InputError(source, "holds no flight (run `geotiles fly` first)")
    sequences = []
    for sequence_id in wanted:
        rows = frames[frames["sequence_id"] == sequence_id].sort_values("frame")
        if rows.empty:
            raise InputError(source, f"holds no flight {sequence_id!r}")
        sequences.append(checked(Sequence(
            sequence_id=sequence_id,
            frame_ids=list(rows["tile_id"]),
            images=[index.image_path(p) for p in rows["location"]],
            time_s=rows["time_s"].to_numpy(np.float64),
            heading_deg=rows["heading_deg"].to_numpy(np.float64),
            altitude_m=rows["altitude_m"].to_numpy(np.float64),
            true_lonlat=rows[["lon", "lat"]].to_numpy(np.float64),
            source="index",
        ), source))
    return sequences


def photo_sequence(directory: str | os.PathLike, *, interval_s: float | None = None) -> Sequence:
    """The photos of ``directory`` in EXIF time order; with ``interval_s``, in file-name order
    ``interval_s`` apart (for cameras that write no time)."""
    directory = Path(directory)
    poses = [read_pose(path) for path in find_photos(directory)]
    if interval_s is None:
        untimed = [pose.path for pose in poses if pose.taken_at is None]
        if untimed:
            raise InputError(untimed[0], f"has no EXIF DateTimeOriginal ({len(untimed)} of "
                             f"{len(poses)} photos lack one): the flight cannot be ordered by "
                             "time; give an interval to order it by file name")
        poses.sort(key=lambda pose: (pose.taken_at, pose.path.name))
        time_s = np.array([pose.seconds_since(poses[0]) for pose in poses])
    else:
        if not interval_s > 0:
            raise InputError(directory, f"the interval between photos must be positive, "
                             f"not {interval_s}")
        time_s = np.arange(len(poses)) * float(interval_s)

    def optional(value):
        return np.nan if value is None else value

    return checked(Sequence(
        sequence_id=directory.name,
        frame_ids=[pose.path.name for pose in poses],
        images=[pose.path for pose in poses],
        time_s=time_s.astype(np.float64),
        heading_deg=np.array([optional(p.heading_deg) for p in poses], dtype=np.float64),
        altitude_m=np.array([optional(p.height_above_ground_m) for p in poses], dtype=np.float64),
        true_lonlat=np.array([[p.lon, p.lat] for p in poses], dtype=np.float64),
        source="photos",
    ), directory)


def csv_sequence(path: str | os.PathLike) -> Sequence:
    """Frames listed in a CSV (see the module notes), in the CSV's order."""
    path = Path(path)
    try:
        table = pd.read_csv(path)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not a readable CSV ({exc})") from exc
    missing = [c for c in CSV_COLUMNS if c not in table.columns]
    if missing:
        raise InputError(path, f"lacks the column(s) {', '.join(missing)} "
                         "(expected path,time_s[,heading_deg,altitude_m])")
    numbers = {}
    for column in ("time_s", *CSV_OPTIONAL):
        values = table[column] if column in table.columns else pd.Series(np.nan, index=table.index)
        converted = pd.to_numeric(values, errors="coerce")
        bad = converted.isna() & values.notna()
        if bad.any():
            raise InputError(path, f"column {column} has a non-number on line "
                             f"{int(np.argmax(bad.to_numpy())) + 2}: {values[bad].iloc[0]!r}")
        numbers[column] = converted.to_numpy(np.float64)
    images = [(path.parent / str(p)).resolve() for p in table["path"]]
    return checked(Sequence(
        sequence_id=path.stem,
        frame_ids=[str(p) for p in table["path"]],
        images=images,
        time_s=numbers["time_s"],
        heading_deg=numbers["heading_deg"],
        altitude_m=numbers["altitude_m"],
        true_lonlat=np.full((len(table), 2), np.nan),
        source="csv",
    ), path)
