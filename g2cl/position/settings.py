"""The settings of registration and tracking, with their help, units and ranges
(:mod:`geotiles.settings`): the one source of their defaults, their checks and the options of
``g2cl localise``, ``evaluate`` and ``track``. Plain Python, so a command checks its options
before anything heavy is imported."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

from geotiles.errors import InputError
from geotiles.limits import MAX_GROUND_M, MAX_SPEED_M_S
from geotiles.settings import check_settings, setting

if TYPE_CHECKING:
    from ..model.card import ModelCard

# Local features (SIFT; ALIKED, its rotation-robust n16rot and DISK with LightGlue, the
# ``lightglue`` extra) or dense oriented gradients in a map window (g2cl.position.dense).
MATCHERS = ("sift", "dense", "aliked", "aliked-n16rot", "disk")
# What a view is registered against: the gallery's tile images, or windows of the map rasters.
TARGETS = ("tiles", "map")
# Each tile registered costs a SIFT match (milliseconds to tens of them): past this, minutes a view.
MAX_REGISTER_K = 100
# A multirotor survey drone cruises at 5-15 m/s (DJI Phantom / Mavic class tops out near 16-20):
# 15 m/s lets any plausible survey through and still rules out jumps of a few hundred metres
# between frames seconds apart.
DEFAULT_MAX_SPEED_M_S = 15.0
# Registered fixes' sigma: their measured errors (benchmarks/results/register_*.md) are 1.45 m
# median, 1.57 m p90 against the truth on banepa-xp (its map's designed 1.44 m shift; 0.10 m
# against the map's own frame) and 1.3-2.0 m against the EXIF GPS for the 6 Brighton photos
# that register: 2 m covers all of them at one sigma.
REGISTERED_SIGMA_M = 2.0
# ...at least this many pixels of the map the fix was fitted on: the dense matcher's fixes on
# naip-xt's 5 m map windows were 4.9 m off at the median and 8.2 m at the 90th percentile on
# its training views (benchmarks/bench_map_register.py), one to two pixels.
REGISTERED_SIGMA_PX = 1.5


@dataclass(frozen=True)
class RegisterConfig:
    """Settings of the registration; the defaults were set before any measurement (not tuned on
    the benchmark regions), from the geometry of the problem:

    - ``ratio`` 0.8: Lowe's ratio test value.
    - ``ransac_px`` 3: tile pixels; a few pixels of residual leave room for small tilts and the
      blur of a coarser map.
    - ``min_inliers`` 12: six times the two points that fix a similarity, so that a chance
      alignment of a few wrong mutual matches cannot pass.
    - ``scale_tolerance`` 0.25: the altitude prior (barometer or plan) may be 25 % off.
    - ``max_rotation_deg`` 10: a compass is good to a few degrees.
    - ``min_spread`` 0.03: the inliers' convex hull covers at least 3 % of the view.
    - ``agree_m`` 2: fits that place the view this close verify the same position
      (:func:`reranked_order`); added after the first banepa-xp run, where the larger tile of
      a neighbouring location often won on inliers.
    - ``window_margin`` 1.5: a map window reaches 1.5 times the view's half-diagonal from the
      candidate's centre, so that the view fits in it wherever it lies on the candidate tile.
    - ``merge_windows`` on: SIFT's candidates share one window where it holds each one's own
      and is no larger than their own windows together, so their overlap is read, described
      and matched once; set for speed (issue 32's 100 ms a frame), from the geometry alone.
      LightGlue keeps a window each (its keypoints are capped per image).
    - ``min_peak_ratio`` 1.2, ``min_map_share`` 0.5: the dense matcher's gates
      (:mod:`g2cl.position.dense`), chosen on naip-xt's *training* views, tested on its test
      views (``benchmarks/bench_register.py``).
    - ``min_score`` 0.24: the dense matcher's lowest correlation peak: the lowest two-decimal
      value under which no registered fix of naip-xt's non-test views is 50 m or more off
      (``python -m benchmarks.bench_dense_gate``: its train and buffer views and two more per
      location and altitude simulated there, 3344 views, the row-8 model, k = 5, on the map).
      First 0.2, set with the other gates on the training views; then 0.22 by the same rule on
      the buffer views alone (2026-12-25), where 0.2 let 3 fixes 84-3441 m off through; on the
      larger set 0.22 and 0.23 still let one through.
    """

    matcher: str = setting("sift", "How views are matched: SIFT, dense oriented gradients (needs "
                           "--register-on map, a heading and an altitude), or ALIKED / DISK "
                           "with LightGlue (pip install .[lightglue]).", choices=MATCHERS)
    against: str = setting("tiles", "Register against the gallery's tile images or windows of "
                           "the map rasters the tiles were cut from.", choices=TARGETS,
                           flag="--register-on")
    k: int = setting(5, "Retrieved tiles each view is registered against.", low=1,
                     high=MAX_REGISTER_K, flag="--register-k")
    ratio: float = setting(0.8, "Lowe's ratio test.", low=0, high=1, low_open=True, option=False)
    max_features: int = setting(4000, "SIFT features per image.", low=2, option=False)
    ransac_px: float = setting(3.0, "RANSAC residual.", unit="tile px", low=0, low_open=True,
                               option=False)
    min_inliers: int = setting(12, "Fewest inliers of a plausible fit.", low=2, option=False)
    scale_tolerance: float = setting(0.25, "How far the fitted scale may be from the altitude "
                                     "prior's.", low=0, high=1, high_open=True, option=False)
    max_rotation_deg: float = setting(10.0, "Largest rotation of a view turned north-up by its "
                                      "compass.", unit="deg", low=0, high=180, option=False)
    min_spread: float = setting(0.03, "Smallest share of the view the inliers' hull covers.",
                                low=0, high=1, option=False)
    agree_m: float = setting(2.0, "Fits this close verify the same position.", unit="m", low=0,
                             option=False)
    window_margin: float = setting(1.5, "Map window half-size, in view half-diagonals.", low=1,
                                   high=10, option=False)
    merge_windows: bool = setting(True, "SIFT: neighbouring candidates read and matched as one "
                                  "map window where that is no larger than theirs together.",
                                  option=False)
    min_score: float = setting(0.24, "Dense: lowest correlation peak.", low=0, high=1,
                               option=False)
    min_peak_ratio: float = setting(1.2, "Dense: lowest ratio of the peak to the next.", low=1,
                                    option=False)
    min_map_share: float = setting(0.5, "Dense: least share of the view on mapped ground.",
                                   low=0, high=1, option=False)

    def __post_init__(self) -> None:
        check_settings(self)
        if self.matcher == "dense" and self.against != "map":
            raise InputError(None, "the dense matcher searches a window of the map: register "
                                   "against the map (--register-on map)")


@dataclass(frozen=True)
class TrackConfig:
    """The filter's settings (module notes); a temperature of None is the model's own (its
    card's), set by :meth:`for_model`."""

    max_speed_m_s: float = setting(
        DEFAULT_MAX_SPEED_M_S, "Fastest ground speed the transition allows (a multirotor "
        "survey's cruise).", unit="m/s", low=0, low_open=True, high=MAX_SPEED_M_S,
        flag="--max-speed")
    temperature: float | None = setting(
        None, "Softmax temperature of the retrieval emission [default: the model's training "
        "tau, its scores' own scale].", low=1e-3, high=10)
    floor: float = setting(1e-3, "Uniform share mixed into every frame's emission.", low=0,
                           high=1, high_open=True, option=False)
    gate: float = setting(1e-3, "A fix in the least likely share of the prediction is "
                          "rejected.", low=0, high=1, high_open=True, option=False)
    confidence_radius_m: float = setting(10.0, "Confidence = posterior mass within this radius.",
                                         unit="m", low=0, high=MAX_GROUND_M,
                                         flag="--confidence-radius")
    estimate_spacings: float = setting(1.5, "Radius of the estimate's neighbourhood: the 8 "
                                       "neighbours of a square grid, not the next ring.",
                                       unit="grid spacings", low=0, option=False)
    start_sigma_m: float = setting(20.0, "Spread of the start prior.", unit="m", low=0,
                                   low_open=True, option=False)
    max_row_states: int = setting(2000, "Largest transition row; longer gaps are split into "
                                  "steps.", low=1, option=False)
    falloff: float | None = setting(0.5, "Gaussian fall-off of the transition, a share of its "
                                    "radius (None: uniform).", low=0, low_open=True, option=False)
    unmapped_margin: float = setting(2.0, "States over ground the map lacks: its holes and this "
                                     "far past its edge (g2cl.position.unmapped).",
                                     unit="grid spacings", low=0, high=20,
                                     flag="--unmapped-margin")

    bridge_s: float = setting(0.0, "Smoothed frames between two accepted fixes at most this "
                              "far apart are placed on the constant-speed path between them "
                              "(g2cl.position.bridge; 0: off).", unit="s", low=0, high=3600,
                              flag="--bridge")

    carry_frames: int = setting(2, "With --register, a frame that did not register is "
                                "registered again against the tiles it can have reached from "
                                "a registered frame at most this many frames away "
                                "(g2cl.position.frame_registration; 0: off).", unit="frames",
                                low=0, high=20, flag="--carry-frames")

    def __post_init__(self) -> None:
        check_settings(self)

    def for_model(self, card: ModelCard) -> TrackConfig:
        """These settings with the temperature of the model of ``card`` where none is set."""
        if self.temperature is not None:
            return self
        return dataclasses.replace(self, temperature=card.temperature)
