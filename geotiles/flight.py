"""Simulated flights: ordered sequences of UAV views along a trajectory over an orthophoto.

A flight is a path in ground metres (a local azimuthal equidistant frame centred on its first
frame), sampled every ``frame_interval_s`` at ``speed_m_s``:

- ``lawnmower``: a survey of ``legs`` parallel legs of ``leg_length_m``, ``leg_spacing_m`` apart,
  flown back and forth along ``leg_direction_deg`` (drawn per flight when None), with the
  cross-over between legs flown too;
- ``random``: a smooth path whose course turns by a random walk of ``turn_sigma_deg`` per
  square-root second (a wandering, not a zig-zag, course).

The camera's heading is the course over ground plus a crab angle drawn once per flight in
``+-max_crab_deg`` (a steady cross-wind); the altitude is ``altitude_m`` plus Gaussian noise of
``altitude_noise_m`` per frame. Each frame is rendered by :func:`geotiles.simulate.render_views`
from a local frame centred on the camera, so frames far apart keep the renderer's affine exact.

A frame joins the index as a UAV view of its nearest location, with ``sequence_id``, ``frame``,
``time_s`` and its true lon/lat. With ``split``, a flight is placed only where every frame's
nearest location belongs to that split and lies within one grid spacing: with ``test`` a flight
never crosses training ground. Placements are drawn until one fits (``max_tries``).

Randomness comes from generators seeded by (seed, flight number[, frame]): a flight is the same
whatever the other flights are.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from .appearance import AppearanceRanges, apply_appearance, draw_appearance, encode_jpeg
from .camera import DEFAULT_HFOV_DEG, Camera, Pose, gsd_at_centre
from .errors import InputError
from .geodesy import EARTH_RADIUS_M, unit_vectors
from .index import index_path, make_tiles, read_index, update_index
from .photos import nearest_locations
from .raster import open_source
from .limits import MAX_ALTITUDE_M, MAX_PLANNED_TILES, MAX_VIEW_PX
from .outputs import OutputExists, holds_lock, publish
from .simulate import fill_invalid, local_frame, render_views

FLIGHT_DIR = "flights"
PATTERNS = ("lawnmower", "random")


@dataclass(frozen=True)
class FlightConfig:
    """How flights are drawn (see the module notes). Defaults: a small multirotor survey."""

    pattern: str = "lawnmower"
    flights: int = 1
    legs: int = 3
    leg_length_m: float = 100.0
    leg_spacing_m: float = 25.0
    leg_direction_deg: float | None = None
    frames: int = 30  # random paths only; a survey has as many frames as its length needs
    turn_sigma_deg: float = 10.0
    speed_m_s: float = 5.0
    frame_interval_s: float = 2.0
    altitude_m: float = 90.0
    altitude_noise_m: float = 2.0
    max_crab_deg: float = 5.0
    max_tilt_deg: float = 3.0
    width_px: int = 256
    height_px: int = 192
    hfov_deg: float = DEFAULT_HFOV_DEG
    max_invalid_fraction: float = 0.01
    split: str | None = None
    max_tries: int = 200
    seed: int = 0
    appearance: AppearanceRanges = field(default_factory=AppearanceRanges)

    def __post_init__(self):
        numbers = [v for v in dataclasses.astuple(self) if isinstance(v, float)]
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError("every length, speed, angle and interval must be a finite number")
        if not (8 <= self.width_px <= MAX_VIEW_PX and 8 <= self.height_px <= MAX_VIEW_PX):
            raise ValueError(f"a frame is 8 to {MAX_VIEW_PX} pixels a side, got "
                             f"{self.width_px}x{self.height_px}")
        if self.flights * max(self.frames, 1) > MAX_PLANNED_TILES or self.altitude_m > MAX_ALTITUDE_M:
            raise ValueError(f"at most {MAX_PLANNED_TILES:,} frames and {MAX_ALTITUDE_M:g} m altitude")
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {', '.join(PATTERNS)}, not {self.pattern!r}")
        positive = dict(flights=self.flights, legs=self.legs, leg_length_m=self.leg_length_m,
                        speed_m_s=self.speed_m_s, frame_interval_s=self.frame_interval_s,
                        altitude_m=self.altitude_m, max_tries=self.max_tries)
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"{name} must be positive, not {value}")
        if self.frames < 2:
            raise ValueError(f"a flight needs at least 2 frames, not {self.frames}")
        if min(self.leg_spacing_m, self.altitude_noise_m, self.max_crab_deg, self.max_tilt_deg,
               self.turn_sigma_deg) < 0:
            raise ValueError("spacing, noise, crab, tilt and turn must be >= 0")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, not {self.seed}")
        Camera(self.width_px, self.height_px, self.hfov_deg)

    def camera(self) -> Camera:
        return Camera(self.width_px, self.height_px, self.hfov_deg)


@dataclass
class Trajectory:
    """Camera positions (F, 2) in metres east/north of the first frame, course over ground and
    camera heading (F,) in degrees, altitude (F,) and time (F,) in seconds."""

    east_north: np.ndarray
    course_deg: np.ndarray
    heading_deg: np.ndarray
    altitude_m: np.ndarray
    time_s: np.ndarray


@dataclass
class FlightReport:
    flights: int
    frames: int
    output_dir: Path


def _along_polyline(vertices: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step_m`` of arc length along a polyline from its start, and the course
    (compass degrees) of the segment each lies on."""
    segments = np.diff(vertices, axis=0)
    lengths = np.hypot(segments[:, 0], segments[:, 1])
    ends = np.cumsum(lengths)
    arc = np.arange(0.0, ends[-1] + 1e-9, step_m)
    which = np.minimum(np.searchsorted(ends, arc, side="right"), len(segments) - 1)
    into = arc - (ends[which] - lengths[which])
    points = vertices[which] + segments[which] * (into / lengths[which])[:, None]
    course = np.degrees(np.arctan2(segments[which, 0], segments[which, 1])) % 360.0
    return points, course


def lawnmower_path(config: FlightConfig, direction_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Sampled positions and course of a survey whose first leg runs along ``direction_deg``
    from (0, 0), the later legs stepping to its right."""
    along = np.array([math.sin(math.radians(direction_deg)), math.cos(math.radians(direction_deg))])
    right = np.array([along[1], -along[0]])
    vertices = []
    for leg in range(config.legs):
        start, end = (0.0, config.leg_length_m) if leg % 2 == 0 else (config.leg_length_m, 0.0)
        offset = leg * config.leg_spacing_m * right
        vertices += [offset + start * along, offset + end * along]
    return _along_polyline(np.array(vertices), config.speed_m_s * config.frame_interval_s)


def random_path(config: FlightConfig, rng: np.random.Generator,
                course_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Sampled positions and course of a smooth random path starting at (0, 0)."""
    dt = config.frame_interval_s
    turns = rng.normal(0.0, config.turn_sigma_deg * math.sqrt(dt), config.frames - 1)
    course = (course_deg + np.concatenate([[0.0], np.cumsum(turns)])) % 360.0
    step = config.speed_m_s * dt
    # Each step is flown on the course at its start, so the course is the one of the next leg.
    moves = step * np.column_stack([np.sin(np.radians(course[:-1])), np.cos(np.radians(course[:-1]))])
    points = np.vstack([[0.0, 0.0], np.cumsum(moves, axis=0)])
    return points, course


def draw_trajectory(config: FlightConfig, rng: np.random.Generator) -> Trajectory:
    direction = rng.uniform(0.0, 360.0)
    if config.pattern == "lawnmower":
        if config.leg_direction_deg is not None:
            direction = config.leg_direction_deg % 360.0
        points, course = lawnmower_path(config, direction)
    else:
        points, course = random_path(config, rng, direction)
    crab = rng.uniform(-config.max_crab_deg, config.max_crab_deg)
    altitude = config.altitude_m + rng.normal(0.0, config.altitude_noise_m, len(points))
    # A noisy altitude stays well above ground: at least a fifth of the nominal one.
    altitude = np.maximum(altitude, config.altitude_m / 5)
    return Trajectory(points, course, (course + crab) % 360.0, altitude,
                      np.arange(len(points)) * config.frame_interval_s)


def grid_spacing_m(lon, lat) -> float:
    """Median distance from a location to its nearest other one: the grid's spacing."""
    if len(lon) < 2:
        raise ValueError("a grid spacing needs at least two locations")
    tree = cKDTree(unit_vectors(lon, lat))
    chord, _ = tree.query(tree.data, k=2)
    return float(np.median(2 * EARTH_RADIUS_M * np.arcsin(chord[:, 1] / 2)))


def draw_placement(config: FlightConfig, rng: np.random.Generator, locations,
                   allowed: np.ndarray, spacing_m: float):
    """One draw of a flight's trajectory and start location: (trajectory, frame lon, frame lat,
    nearest location rows), or None when a frame is farther than one spacing from a location
    or nearest to one outside ``allowed``."""
    trajectory = draw_trajectory(config, rng)
    start = locations.iloc[int(rng.choice(np.flatnonzero(allowed)))]
    frame = local_frame(float(start["lon"]), float(start["lat"]))
    lon, lat = frame(trajectory.east_north[:, 0], trajectory.east_north[:, 1], inverse=True)
    nearest, distance = nearest_locations(locations, lon, lat)
    if not (allowed[nearest].all() and (distance <= spacing_m).all()):
        return None
    return trajectory, np.asarray(lon), np.asarray(lat), nearest


def flight_set(config: FlightConfig) -> str:
    """The name of one run's flights: a run owns ``flights/<ortho stem>/<this>/``."""
    return f"{config.pattern}-s{config.seed}"


def frame_path(stem: str, sequence_id: str, frame: int) -> str:
    return f"{FLIGHT_DIR}/{stem}/{sequence_id.replace(':', '/')}/f{frame:04d}.jpg"


def render_flight(source, config: FlightConfig, flight: int, placed, locations, stem: str,
                  epoch: str, staging: Path) -> list[dict] | None:
    """Render and save every frame of a placed flight; None when a frame falls off the
    orthophoto or on too much nodata (the caller then draws another placement)."""
    trajectory, lon, lat, nearest = placed
    camera = config.camera()
    sequence_id = f"{flight_set(config)}:{flight:03d}"
    records = []
    for k in range(len(lon)):
        rng = np.random.default_rng([config.seed, flight, k])
        pose = Pose(altitude_m=float(trajectory.altitude_m[k]),
                    heading_deg=float(trajectory.heading_deg[k]),
                    tilt_deg=float(rng.uniform(0.0, config.max_tilt_deg)),
                    tilt_azimuth_deg=float(rng.uniform(0.0, 360.0)))
        appearance = draw_appearance(rng, config.appearance)
        frame = local_frame(float(lon[k]), float(lat[k]))
        (view,) = render_views(source, camera, frame, [pose])
        if view is None or view.invalid_fraction > config.max_invalid_fraction:
            shutil.rmtree(staging / f"{flight:03d}", ignore_errors=True)
            return None
        image = apply_appearance(fill_invalid(view.image, view.inside), appearance)
        relative = frame_path(stem, sequence_id, k)
        target = staging / Path(relative).relative_to(Path(FLIGHT_DIR) / stem / flight_set(config))
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(encode_jpeg(image, appearance.jpeg_quality))
        corner_lon, corner_lat = frame(view.corners_m[:, 0], view.corners_m[:, 1], inverse=True)
        records.append({
            "tile_id": relative.removesuffix(".jpg"),
            "location_id": locations["location_id"].iloc[nearest[k]],
            "platform": "uav",
            "scale": pd.NA,
            "epoch": epoch,
            "altitude_m": pose.altitude_m,
            "heading_deg": pose.heading_deg,
            "gsd_m": gsd_at_centre(camera, pose),
            "lon": float(lon[k]),
            "lat": float(lat[k]),
            "nodata_fraction": round(view.invalid_fraction, 6),
            "location": relative,
            "sequence_id": sequence_id,
            "frame": k,
            "time_s": float(trajectory.time_s[k]),
            "tilt_deg": pose.tilt_deg,
            "tilt_azimuth_deg": pose.tilt_azimuth_deg,
            "geometry": Polygon(np.column_stack([corner_lon, corner_lat])),
        })
    return records


@holds_lock("directory")
def fly(
    ortho: str | os.PathLike,
    directory: str | os.PathLike,
    config: FlightConfig = FlightConfig(),
    *,
    nodata: float | None = None,
    epoch: str | None = None,
    overwrite: bool = False,
) -> FlightReport:
    """Render ``config.flights`` flights over the dataset in ``directory`` from ``ortho`` and
    index their frames, as ``directory/flights/<ortho stem>/<pattern>-s<seed>/<flight>/f<frame>.jpg``
    with sequence ids ``<pattern>-s<seed>:<flight>``.

    A second run with the same orthophoto, pattern and seed refuses unless ``overwrite``, which
    replaces those flights and keeps every other tile.
    """
    index = read_index(directory)
    locations = index.locations.reset_index(drop=True)
    if config.split is not None and not (locations["split"] == config.split).any():
        raise InputError(index_path(directory), f"has no location of split {config.split!r} "
                         "(run `geotiles split` first)")
    spacing = grid_spacing_m(locations["lon"].to_numpy(), locations["lat"].to_numpy())
    source = open_source(ortho, nodata)
    stem, epoch = source.path.stem, epoch or source.epoch
    owned = f"{FLIGHT_DIR}/{stem}/{flight_set(config)}"
    target = index.root / owned
    tiles = index.tiles
    previous_rows = tiles["location"].str.startswith(owned + "/")
    if (previous_rows.any() or target.exists()) and not overwrite:
        raise OutputExists(target, "already holds flights of this pattern and seed over this "
                                   "orthophoto")
    staging = Path(tempfile.mkdtemp(prefix=f".{FLIGHT_DIR}-{stem}-{flight_set(config)}.",
                                    suffix=".partial", dir=index.root))
    try:
        allowed = np.ones(len(locations), bool)
        if config.split is not None:
            allowed = (locations["split"] == config.split).to_numpy()
        records = []
        for flight in range(config.flights):
            rng = np.random.default_rng([config.seed, flight])
            rendered = None
            for _ in range(config.max_tries):
                placed = draw_placement(config, rng, locations, allowed, spacing)
                if placed is not None:
                    rendered = render_flight(source, config, flight, placed, locations, stem,
                                             epoch, staging)
                if rendered is not None:
                    break
            if rendered is None:
                where = f" inside split {config.split!r}" if config.split else ""
                raise InputError(source.path, f"no placement of flight {flight}{where} keeps every "
                                 f"frame over valid imagery within one grid spacing "
                                 f"({spacing:.1f} m) of a location after {config.max_tries} "
                                 "tries: make the flight smaller")
            records += rendered
        new_tiles = make_tiles([{k: v for k, v in r.items() if k != "geometry"} for r in records],
                               [r["geometry"] for r in records])
        kept = tiles[~previous_rows]
        all_tiles = new_tiles if kept.empty else pd.concat([kept, new_tiles], ignore_index=True)
        meta = {f"fly:{stem}:{flight_set(config)}": {"ortho": str(source.path.resolve()), "epoch": epoch,
                                "nodata": nodata, **dataclasses.asdict(config)}}
        publish(staging, target, then=partial(update_index, directory, tiles=all_tiles, meta=meta))
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return FlightReport(config.flights, len(records), target)
