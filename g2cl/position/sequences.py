"""Ordered frames of a flight, from the three places they come from.

- a simulated flight in an index (`geotiles fly`): its UAV tiles with one ``sequence_id``,
  ordered by ``frame``, with their true lon/lat;
- a folder of drone photos, ordered by their EXIF DateTimeOriginal (truth: the EXIF GPS;
  heading: the DJI gimbal yaw); photos without a time are refused unless an interval is given,
  which orders them by file name instead;
- a CSV ``path,time_s[,heading_deg,altitude_m]`` (frames taken from a video, say; paths
  relative to the CSV's folder), with no truth.

Every reader checks what the filter needs: two frames or more, times that increase strictly, and
the numbers of every frame in the ranges of :data:`FRAME_VALUES` (the command line's): a CSV
refuses a NaN or an infinite value as ``--heading nan`` is refused; only an empty cell of an
optional column means "not known". GPS is never required: photos without it are tracked alike,
and only the error against the truth is then unknown.
"""

from __future__ import annotations

import os
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from geotiles.errors import InputError
from geotiles.index import Index, index_path, reported_heading
from geotiles.limits import MAX_ALTITUDE_M
from geotiles.ownership import special_kind
from geotiles.photo_pose import find_photos, read_pose
from geotiles.settings import Spec

CSV_COLUMNS = ("path", "time_s")
CSV_OPTIONAL = ("heading_deg", "altitude_m")
# The numbers of a frame, wherever it comes from; NaN in the arrays is "not known".
FRAME_VALUES = {
    "time_s": Spec("Time of the frame.", unit="s"),
    "heading_deg": Spec("Compass bearing of the image top.", unit="deg", low=-360, high=360),
    "altitude_m": Spec("Height above ground.", unit="m", low=0, low_open=True,
                       high=MAX_ALTITUDE_M),
    "heading_sigma_deg": Spec("Standard deviation of the heading prior.", unit="deg", low=0,
                              high=180),
}


@dataclass
class Sequence:
    """One flight's frames in order. ``heading_deg``, ``altitude_m`` and ``true_lonlat`` (F, 2)
    are NaN where unknown. ``source``: where the frames come from, 'index' (a simulated flight:
    ``frame_ids`` are its UAV tile ids), 'photos' or 'csv'. ``fixes`` (F, 3): lon, lat and sigma
    in metres of a position fix of another stage, NaN where a frame has none; None: no fixes
    at all (`g2cl track --register` makes them from registration instead). ``start_time``: the
    clock time of the first frame (ISO 8601; a photo's EXIF time, local and without a zone),
    None where unknown."""

    sequence_id: str
    frame_ids: list[str]
    images: list[Path]
    time_s: np.ndarray
    heading_deg: np.ndarray
    altitude_m: np.ndarray
    true_lonlat: np.ndarray
    source: str
    fixes: np.ndarray | None = None
    start_time: str | None = None
    off_map: np.ndarray | None = None  # (F,) bool: a frame over ground the map lacks (truth)

    def clock_times(self) -> list[str]:
        """Each frame's clock time (ISO 8601, as ``start_time`` is), '' where unknown."""
        if self.start_time is None:
            return [""] * len(self.time_s)
        start = pd.Timestamp(self.start_time)
        return [(start + pd.Timedelta(seconds=float(t))).isoformat() for t in self.time_s]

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
    for name in ("heading_deg", "altitude_m"):
        values = getattr(sequence, name)
        bad = _outside(values, FRAME_VALUES[name]) & ~np.isnan(values)
        if bad.any():
            at = int(np.argmax(bad))
            raise InputError(source, f"frame {sequence.frame_ids[at]} of sequence "
                             f"{sequence.sequence_id!r} has {name} {values[at]:g}, outside "
                             f"{_range(FRAME_VALUES[name])}")
    for image in sequence.images:
        kind = special_kind(image)  # a FIFO, /dev/zero: there, but no image (and never opened)
        if kind is not None:
            raise InputError(image, f"is {kind}, not an image file")
        if not image.is_file():
            raise InputError(image, "no such image file")
    return sequence


def _outside(values: np.ndarray, spec: Spec) -> np.ndarray:
    """Where ``values`` are not finite numbers in the range of ``spec``."""
    inside = np.isfinite(values)
    if spec.low is not None:
        inside &= values > spec.low if spec.low_open else values >= spec.low
    if spec.high is not None:
        inside &= values < spec.high if spec.high_open else values <= spec.high
    return ~inside


def _range(spec: Spec) -> str:
    return " ".join(filter(None, (spec.describe_range() or "finite", spec.unit)))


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
            heading_deg=reported_heading(rows),  # what the frames' metadata reports
            altitude_m=rows["altitude_m"].to_numpy(np.float64),
            true_lonlat=rows[["lon", "lat"]].to_numpy(np.float64),
            source="index",
            off_map=(rows["off_map"].fillna(False).astype(bool).to_numpy()
                     if "off_map" in rows else None),
        ), source))
    return sequences


def photo_sequence(directory: str | os.PathLike, *, interval_s: float | None = None) -> Sequence:
    """The photos of ``directory`` in EXIF time order; with ``interval_s``, in file-name order
    ``interval_s`` apart (for cameras that write no time)."""
    directory = Path(directory)
    poses = [read_pose(path, require_gps=False) for path in find_photos(directory)]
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
        true_lonlat=np.array([[optional(p.lon), optional(p.lat)] for p in poses],
                             dtype=np.float64),
        source="photos",
        start_time=poses[0].taken_at if interval_s is None else None,
    ), directory)


def csv_sequence(path: str | os.PathLike) -> Sequence:
    """Frames listed in a CSV (see the module notes), in the CSV's order."""
    path = Path(path)
    table = read_number_columns(path, CSV_COLUMNS, CSV_OPTIONAL, FRAME_VALUES,
                                expected="path,time_s[,heading_deg,altitude_m]")
    images = [(path.parent / str(p)).resolve() for p in table["path"]]
    return checked(Sequence(
        sequence_id=path.stem,
        frame_ids=[str(p) for p in table["path"]],
        images=images,
        time_s=table["time_s"],
        heading_deg=table["heading_deg"],
        altitude_m=table["altitude_m"],
        true_lonlat=np.full((len(images), 2), np.nan),
        source="csv",
    ), path)


def read_number_columns(path: Path, required: tuple[str, ...], optional: tuple[str, ...],
                        specs: dict[str, Spec], *, expected: str) -> dict[str, object]:
    """The columns of a small CSV: the first of ``required`` as text, the others as numbers
    checked against ``specs`` (an empty cell of an optional column is NaN). Any problem is one
    InputError naming the file, the column and the line (never the cell's text)."""
    try:
        # As text: pandas would read "nan" and "inf" as numbers, and an empty cell as NaN too.
        table = pd.read_csv(path, dtype=str, keep_default_na=False)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not a readable CSV ({exc})") from exc
    missing = [c for c in required if c not in table.columns]
    if missing:
        raise InputError(path, f"lacks the column(s) {', '.join(missing)} (expected {expected})")
    columns: dict[str, object] = {required[0]: list(table[required[0]])}
    for column in (*required[1:], *optional):
        columns[column] = _csv_column(table, column, path, specs[column],
                                      required=column in required)
    return columns


def _csv_column(table: pd.DataFrame, column: str, path: Path, spec: Spec, *,
                required: bool) -> np.ndarray:
    """The numbers of one column of a CSV, NaN for an empty cell of an optional column; the
    first cell that is not a number in the column's range is an InputError naming its line
    (the cell itself is not quoted)."""
    texts = table[column].str.strip() if column in table.columns else pd.Series("", index=table.index)
    values = np.full(len(texts), np.nan)
    for row, text in enumerate(texts):
        line = row + 2  # the header is line 1
        if not text:
            if required:
                raise InputError(path, f"column {column} has no value on line {line}: every "
                                 "row needs one")
            continue
        try:
            values[row] = float(text)
        except ValueError:
            raise InputError(path, f"column {column} has a non-number on line {line}") from None
        if not np.isfinite(values[row]):
            raise InputError(path, f"column {column} has a value that is not a finite number "
                             f"on line {line}")
        if _outside(values[row:row + 1], spec)[0]:
            raise InputError(path, f"column {column} has {values[row]:g} on line {line}, "
                             f"outside {_range(spec)}")
    return values
