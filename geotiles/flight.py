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
``altitude_noise_m`` per frame. Each frame is rendered by :func:`geotiles.render.render_views`
from a local frame centred on the camera, so frames far apart keep the renderer's affine exact.

A frame joins the index as a UAV view of its nearest location, with ``sequence_id``, ``frame``,
``time_s`` and its true lon/lat. A flight is placed only where every frame's nearest location
lies within one grid spacing, and with ``split`` belongs to that split: with ``test`` a flight
never crosses training ground. With ``off_map_m`` a frame may lie that far from every location
(a hole in the map, past its edge) and is flagged ``off_map``; the first and last stay on it.
Placements are drawn until one fits (``max_tries``).

Randomness comes from generators seeded by (seed, flight number[, frame]): a flight is the same
whatever the other flights are.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd
from pyproj import Proj

from .appearance import AppearanceRanges, appearance_setting, draw_appearance
from .camera import DEFAULT_HFOV_DEG, Camera, Pose, check_horizon
from .compass import check_compass, has_compass_faults, reported_headings
from .errors import InputError
from .geodesy import grid_spacing_m, haversine_m
from .index import index_path, read_index, update_index, with_tiles_replaced
from .limits import MAX_ALTITUDE_M, MAX_GROUND_M, MAX_SEED, MAX_SPEED_M_S, MAX_VIEW_PX
from .outputs import OutputExists, free_disk_bytes, holds_lock, staged_subtree
from .photos import nearest_locations
from .raster import RasterSource, open_source
from .render import local_frame, ortho_meta, render_views, save_view, view_record
from .settings import check_settings, setting

FLIGHT_DIR = "flights"
PATTERNS = ("lawnmower", "random")
MAX_FLIGHTS = 10_000
MAX_LEGS = 1_000
# A flight of more frames (a day at 1 Hz), or a plan of more frames in all, is a typo (a leg of
# 10,000 km, an interval of 1e-300 s) until --force.
MAX_FLIGHT_FRAMES = 100_000
MAX_PLANNED_FRAMES = 1_000_000
# Disk estimate per frame pixel (JPEG at q95 of aerial imagery is ~0.3 B/px, as in a cut).
BYTES_PER_FRAME_PIXEL = 0.5


@dataclass(frozen=True)
class FlightConfig:
    """How flights are drawn (see the module notes). Defaults: a small multirotor survey.
    Out-of-range values are an :class:`InputError` on construction."""

    pattern: str = setting("lawnmower", "A back-and-forth survey or a smooth random path.",
                           choices=PATTERNS)
    flights: int = setting(1, "Flights to draw.", low=1, high=MAX_FLIGHTS)
    legs: int = setting(3, "Lawnmower: parallel legs.", low=1, high=MAX_LEGS)
    leg_length_m: float = setting(100.0, "Lawnmower: length of a leg.", unit="m", low=0,
                                  low_open=True, high=MAX_GROUND_M, flag="--leg-length")
    leg_spacing_m: float = setting(25.0, "Lawnmower: distance between legs.", unit="m", low=0,
                                   high=MAX_GROUND_M, flag="--leg-spacing")
    leg_direction_deg: float | None = setting(
        None, "Lawnmower: compass bearing of the first leg [default: random per flight].",
        unit="deg", low=-360, high=360, flag="--leg-direction")
    # Random paths only; a survey has as many frames as its length needs.
    frames: int = setting(30, "Random path: frames per flight.", low=2, high=MAX_FLIGHT_FRAMES)
    turn_sigma_deg: float = setting(10.0, "Random path: course random walk, per square-root "
                                          "second.", unit="deg", low=0, high=180,
                                    flag="--turn-sigma")
    speed_m_s: float = setting(5.0, "Ground speed.", unit="m/s", low=0.1, high=MAX_SPEED_M_S,
                               flag="--speed")
    # 100 frames a second (a video) to one an hour.
    frame_interval_s: float = setting(2.0, "Time between frames.", unit="s", low=0.01,
                                      high=3600, flag="--interval")
    altitude_m: float = setting(90.0, "Height above ground.", unit="m", low=0, low_open=True,
                                high=MAX_ALTITUDE_M, flag="--altitude")
    altitude_noise_m: float = setting(2.0, "Standard deviation of the height, per frame.",
                                      unit="m", low=0, high=MAX_ALTITUDE_M,
                                      flag="--altitude-noise")
    max_crab_deg: float = setting(5.0, "Largest crab angle (heading minus course), one per "
                                       "flight.", unit="deg", low=0, high=90, flag="--max-crab")
    max_tilt_deg: float = setting(3.0, "Largest random off-nadir tilt.", unit="deg", low=0,
                                  high=90, flag="--max-tilt")
    width_px: int = setting(256, "Frame width.", unit="px", low=8, high=MAX_VIEW_PX, option=False)
    height_px: int = setting(192, "Frame height.", unit="px", low=8, high=MAX_VIEW_PX,
                             option=False)
    hfov_deg: float = setting(DEFAULT_HFOV_DEG, "Horizontal field of view.", unit="deg", low=0,
                              high=180, low_open=True, high_open=True, flag="--hfov")
    max_invalid: float = setting(0.01, "Redraw a flight whose frame has more of this share off "
                                       "the orthophoto or on nodata.", low=0, high=1,
                                 high_open=True)
    split: str | None = setting(None, "Keep every frame over locations of this split (e.g. test).")
    off_map_m: float = setting(0.0, "Frames may lie this far from every location: across a map "
                                    "hole or past the map's edge (flagged off_map; the first "
                                    "and last frames stay on the map) [default: one grid "
                                    "spacing, none off the map].", unit="m", low=0,
                               high=MAX_GROUND_M, flag="--off-map")
    max_tries: int = setting(200, "Placements drawn per flight before it is given up.", low=1,
                             option=False)
    seed: int = setting(0, "Seed of the random draws.", low=0, high=MAX_SEED)
    appearance: AppearanceRanges = appearance_setting("frame")
    # A compass that lies (geotiles.compass): the frames' truth keeps the real heading, and
    # the index's compass_deg column what the frames' metadata reports.
    compass_offset_deg: float = setting(0.0, "Compass fault: a constant offset of the heading "
                                             "the frames report.", unit="deg", low=-180, high=180,
                                        flag="--compass-offset")
    compass_noise_deg: float = setting(0.0, "Compass fault: Gaussian noise of the reported "
                                            "heading, per frame.", unit="deg", low=0, high=180,
                                       flag="--compass-noise")
    compass_flip_every: int = setting(0, "Compass fault: the reported heading turned by 180 deg "
                                         "on every Nth leg of a survey (2: legs 2, 4, ...); 0: "
                                         "none.", low=0, high=MAX_LEGS, flag="--compass-flip-every")
    compass_flip_probability: float = setting(0.0, "Compass fault: the reported heading turned "
                                                   "by 180 deg on each leg of a survey (each "
                                                   "frame of a random path) with this chance.",
                                              low=0, high=1, flag="--compass-flip-probability")

    def __post_init__(self) -> None:
        check_settings(self)
        check_horizon(self.camera(), self.max_tilt_deg)
        check_compass(self)

    def path_length_m(self) -> float:
        """Ground length of one flight's path: the legs and the cross-overs between them for a
        survey, the frames' steps for a random path."""
        if self.pattern == "lawnmower":
            return self.legs * self.leg_length_m + (self.legs - 1) * self.leg_spacing_m
        return (self.frames - 1) * self.speed_m_s * self.frame_interval_s

    def frames_per_flight(self) -> int:
        """Frames of one flight: a survey's path sampled every speed x interval metres."""
        if self.pattern == "lawnmower":
            return math.floor(self.path_length_m() / (self.speed_m_s * self.frame_interval_s)
                              + 1e-9) + 1
        return self.frames

    def camera(self) -> Camera:
        return Camera(self.width_px, self.height_px, self.hfov_deg)


@dataclass
class Trajectory:
    """Camera positions (F, 2) in metres east/north of the first frame, course over ground and
    camera heading (F,) in degrees, altitude (F,), time (F,) in seconds and survey leg (F,)."""

    east_north: np.ndarray
    course_deg: np.ndarray
    heading_deg: np.ndarray
    altitude_m: np.ndarray
    time_s: np.ndarray
    leg: np.ndarray  # (F,) the survey leg of each frame from 0, -1 on a cross-over or a random path


# A drawn placement: the trajectory, each frame's lon and lat, each frame's nearest location row,
# whether each frame is off the map (farther than one grid spacing from every location).
Placement = tuple[Trajectory, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class FlightReport:
    flights: int
    frames: int
    output_dir: Path


def _along_polyline(vertices: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points every ``step_m`` of arc length along a polyline from its start, the course
    (compass degrees) of the segment each lies on, and that segment's number."""
    segments = np.diff(vertices, axis=0)
    lengths = np.hypot(segments[:, 0], segments[:, 1])
    ends = np.cumsum(lengths)
    arc = np.arange(0.0, ends[-1] + 1e-9, step_m)
    which = np.minimum(np.searchsorted(ends, arc, side="right"), len(segments) - 1)
    into = arc - (ends[which] - lengths[which])
    points = vertices[which] + segments[which] * (into / lengths[which])[:, None]
    course = np.degrees(np.arctan2(segments[which, 0], segments[which, 1])) % 360.0
    return points, course, which


def lawnmower_path(config: FlightConfig, direction_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sampled positions, course and leg (from 0; -1 on the cross-over between legs) of a
    survey whose first leg runs along ``direction_deg`` from (0, 0), the later legs stepping
    to its right."""
    along = np.array([math.sin(math.radians(direction_deg)), math.cos(math.radians(direction_deg))])
    right = np.array([along[1], -along[0]])
    vertices = []
    for leg in range(config.legs):
        start, end = (0.0, config.leg_length_m) if leg % 2 == 0 else (config.leg_length_m, 0.0)
        offset = leg * config.leg_spacing_m * right
        vertices += [offset + start * along, offset + end * along]
    points, course, segment = _along_polyline(np.array(vertices),
                                              config.speed_m_s * config.frame_interval_s)
    return points, course, np.where(segment % 2 == 0, segment // 2, -1)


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
        points, course, leg = lawnmower_path(config, direction)
    else:
        points, course = random_path(config, rng, direction)
        leg = np.full(len(points), -1)
    crab = rng.uniform(-config.max_crab_deg, config.max_crab_deg)
    altitude = config.altitude_m + rng.normal(0.0, config.altitude_noise_m, len(points))
    # A noisy altitude stays well above ground: at least a fifth of the nominal one.
    altitude = np.maximum(altitude, config.altitude_m / 5)
    return Trajectory(points, course, (course + crab) % 360.0, altitude,
                      np.arange(len(points)) * config.frame_interval_s, leg)


def draw_placement(config: FlightConfig, rng: np.random.Generator, locations: pd.DataFrame,
                   allowed: np.ndarray, spacing_m: float) -> Placement | None:
    """One draw of a flight's trajectory and start location (a :data:`Placement`), or None when
    a frame is nearest to a location outside ``allowed``, farther than one spacing from every
    location (with ``off_map_m``: farther than that, or the first or last frame farther than
    one spacing)."""
    trajectory = draw_trajectory(config, rng)
    start = locations.iloc[int(rng.choice(np.flatnonzero(allowed)))]
    frame = local_frame(float(start["lon"]), float(start["lat"]))
    lon, lat = frame(trajectory.east_north[:, 0], trajectory.east_north[:, 1], inverse=True)
    nearest, distance = nearest_locations(locations, lon, lat)
    on_map = distance <= spacing_m
    if not (allowed[nearest].all() and on_map[[0, -1]].all()
            and (distance <= max(spacing_m, config.off_map_m)).all()):
        return None
    return trajectory, np.asarray(lon), np.asarray(lat), nearest, ~on_map


def flight_set(config: FlightConfig) -> str:
    """The name of one run's flights: a run owns ``flights/<ortho stem>/<this>/``."""
    return f"{config.pattern}-s{config.seed}"


def frame_path(stem: str, sequence_id: str, frame: int) -> str:
    return f"{FLIGHT_DIR}/{stem}/{sequence_id.replace(':', '/')}/f{frame:04d}.jpg"


def render_flight(source: RasterSource, config: FlightConfig, flight: int, placed: Placement,
                  locations: pd.DataFrame, stem: str, epoch: str,
                  staging: Path) -> list[dict] | None:
    """Render and save every frame of a placed flight; None when a frame falls off the
    orthophoto or on too much nodata (the caller then draws another placement)."""
    trajectory, lon, lat, nearest, off_map = placed
    camera = config.camera()
    sequence_id = f"{flight_set(config)}:{flight:03d}"
    compass = reported_headings(config, flight, trajectory.heading_deg,
                                trajectory.leg) if has_compass_faults(config) else None
    records = []
    for k in range(len(lon)):
        rng = np.random.default_rng([config.seed, flight, k])
        pose = Pose(altitude_m=float(trajectory.altitude_m[k]),
                    heading_deg=float(trajectory.heading_deg[k]),
                    tilt_deg=float(rng.uniform(0.0, config.max_tilt_deg)),
                    tilt_azimuth_deg=float(rng.uniform(0.0, 360.0)))
        appearance = draw_appearance(rng, config.appearance)
        frame: Proj = local_frame(float(lon[k]), float(lat[k]))
        (view,) = render_views(source, camera, frame, [pose])
        if view is None or view.invalid_fraction > config.max_invalid:
            shutil.rmtree(staging / f"{flight:03d}", ignore_errors=True)
            return None
        relative = frame_path(stem, sequence_id, k)
        save_view(view, appearance,
                  staging / Path(relative).relative_to(Path(FLIGHT_DIR) / stem / flight_set(config)))
        records.append(view_record(relative, locations["location_id"].iloc[nearest[k]], epoch, camera,
                                   pose, view, frame, (lon[k], lat[k]), sequence_id=sequence_id,
                                   frame=k, time_s=float(trajectory.time_s[k]),
                                   **({} if compass is None else {"compass_deg": float(compass[k])}),
                                   **({"off_map": bool(off_map[k])} if config.off_map_m else {})))
    return records


def _draw_flight(source: RasterSource, config: FlightConfig, flight: int, locations: pd.DataFrame,
                 allowed: np.ndarray, spacing_m: float, stem: str, epoch: str,
                 staging: Path) -> list[dict]:
    """The rendered frames of flight number ``flight``: placements drawn until one keeps every
    frame over valid imagery, within one grid spacing of an ``allowed`` location."""
    rng = np.random.default_rng([config.seed, flight])
    for _ in range(config.max_tries):
        placed = draw_placement(config, rng, locations, allowed, spacing_m)
        if placed is not None:
            rendered = render_flight(source, config, flight, placed, locations, stem, epoch, staging)
            if rendered is not None:
                return rendered
    where = f" inside split {config.split!r}" if config.split else ""
    raise InputError(source.path, f"no placement of flight {flight}{where} keeps every "
                     f"frame over valid imagery within one grid spacing "
                     f"({spacing_m:.1f} m) of a location after {config.max_tries} "
                     "tries: make the flight smaller")


def check_flight_plan(config: FlightConfig, locations: pd.DataFrame, spacing_m: float,
                      where: Path, *, force: bool = False) -> None:
    """Stop before the first draw when no placement can fit (a survey wider than the dataset's
    locations), or, unless ``force``, when the frames are past a sane number or the free disk."""
    if config.pattern == "lawnmower":
        span = math.hypot(config.leg_length_m, (config.legs - 1) * config.leg_spacing_m)
        lon, lat = locations["lon"].to_numpy(), locations["lat"].to_numpy()
        extent = float(haversine_m(lon.min(), lat.min(), lon.max(), lat.max())) + 2 * spacing_m
        if span > extent:
            raise InputError(where, f"a survey of {config.legs} leg(s) of {config.leg_length_m:g} m, "
                             f"{config.leg_spacing_m:g} m apart, spans {span:,.0f} m, wider than the "
                             f"{extent:,.0f} m the dataset's locations span: no placement can keep "
                             "its frames over them; lower {leg_length_m}, {legs} or "
                             "{leg_spacing_m}",
                             arguments={name: name for name in ("leg_length_m", "legs",
                                                                "leg_spacing_m")})
    frames = config.frames_per_flight()
    total = frames * config.flights
    needed = total * config.width_px * config.height_px * BYTES_PER_FRAME_PIXEL
    summary = (f"the plan is {config.flights:,} flight(s) of {frames:,} frames "
               f"({config.path_length_m():,.0f} m each at {config.speed_m_s:g} m/s, a frame every "
               f"{config.frame_interval_s:g} s), about {needed / 1e9:.1f} GB")
    fewer = ("lower {leg_length_m} or {legs}, raise {speed_m_s} or {frame_interval_s}"
             if config.pattern == "lawnmower" else "lower {frames}")
    words = {name: name for name in ("leg_length_m", "legs", "speed_m_s", "frame_interval_s",
                                     "frames", "flights")}
    words["force"] = "force=True"
    if force:
        return
    if frames > MAX_FLIGHT_FRAMES or total > MAX_PLANNED_FRAMES:
        raise InputError(where, f"{summary}: more than {MAX_FLIGHT_FRAMES:,} frames a flight or "
                         f"{MAX_PLANNED_FRAMES:,} in all; {fewer}, lower {{flights}}, or pass "
                         "{force} if you mean it", arguments=words)
    free = free_disk_bytes(where)
    if needed > free:
        raise InputError(where, f"{summary}, and {free / 1e9:.1f} GB are free there; {fewer}, "
                         "lower {flights}, or pass {force}", arguments=words)


@holds_lock("directory")
def fly(ortho: str | os.PathLike, directory: str | os.PathLike, config: FlightConfig = FlightConfig(),
        *, nodata: float | None = None, epoch: str | None = None,
        overwrite: bool = False, force: bool = False) -> FlightReport:
    """Render ``config.flights`` flights over the dataset in ``directory`` from ``ortho`` and
    index their frames, as ``directory/flights/<ortho stem>/<pattern>-s<seed>/<flight>/f<frame>.jpg``
    with sequence ids ``<pattern>-s<seed>:<flight>``.

    A second run with the same orthophoto, pattern and seed refuses unless ``overwrite``, which
    replaces those flights and keeps every other tile. A plan past a sane size or the free disk
    (:func:`check_flight_plan`) refuses unless ``force``.
    """
    index = read_index(directory)
    locations = index.locations.reset_index(drop=True)
    if config.split is not None and not (locations["split"] == config.split).any():
        raise InputError(index_path(directory), f"has no location of split {config.split!r} "
                         "(run `geotiles split` first)")
    spacing = grid_spacing_m(locations["lon"].to_numpy(), locations["lat"].to_numpy())
    check_flight_plan(config, locations, spacing, index.root, force=force)
    source = open_source(ortho, nodata)
    stem, epoch = source.path.stem, epoch or source.epoch
    owned = f"{FLIGHT_DIR}/{stem}/{flight_set(config)}"
    previous_rows = index.tiles["location"].str.startswith(owned + "/")
    if (previous_rows.any() or (index.root / owned).exists()) and not overwrite:
        raise OutputExists(index.root / owned, "already holds flights of this pattern and seed "
                                               "over this orthophoto")
    allowed = np.ones(len(locations), bool)
    if config.split is not None:
        allowed = (locations["split"] == config.split).to_numpy()
    with staged_subtree(index.root, owned) as staged:
        records = []
        for flight in range(config.flights):
            records += _draw_flight(source, config, flight, locations, allowed, spacing, stem, epoch,
                                    staged.folder)
        staged.then(partial(update_index, directory,
                            tiles=with_tiles_replaced(index.tiles, previous_rows, records),
                            meta={f"fly:{stem}:{flight_set(config)}": ortho_meta(source, epoch, nodata,
                                                                                 config)}))
    return FlightReport(config.flights, len(records), index.root / owned)
