"""Registration against the map itself: per retrieved tile, a window of the raster it was cut
from (:mod:`g2cl.position.map_windows`), matched by features (:mod:`g2cl.position.matchers`)
or densely (:mod:`g2cl.position.dense`).

The window is centred on the retrieved tile's centre and reaches ``config.window_margin``
view half-diagonals either side, so the view fits in it wherever on the tile it lies. Its
pixels are the view's working ground sampling: the view's own, or the raster's where that is
coarser (neither image is ever enlarged). The fix goes through the window's georeferencing,
the raster's own transform and CRS.
"""

from __future__ import annotations

import math
import time
import weakref
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from geotiles.errors import InputError
from geotiles.geodesy import EARTH_RADIUS_M

from .dense import dense_fit
from .map_windows import MapRasters, map_inputs
from .register import Registration, Target, decide, register_targets, size_failure
from .settings import RegisterConfig
from .views import TileCache, _number, prepare_view

if TYPE_CHECKING:
    import os
    from collections.abc import Callable

    import pandas as pd

    from geotiles.index import Index

# The extra bearings a dense search tries where the heading prior allows them: the compass's
# own, its flip, and the quarter turns when the prior allows any heading.
DENSE_CORRECTIONS_DEG = (0.0, 180.0, 90.0, -90.0)


class MapTargets:
    """Windows of the map around the gallery's tiles (``tiles``: the gallery's rows, with
    ``epoch``, ``lon``, ``lat``), and the registration of one view against them."""

    def __init__(self, tiles: pd.DataFrame, meta: dict, config: RegisterConfig,
                 where: str | os.PathLike | None):
        from .matchers import make_matcher

        self.tiles = self.gallery = tiles  # ``gallery`` as a TileCache names it
        self.config = config
        self.rasters = MapRasters(map_inputs(meta, where), where)
        self.rasters.check(tiles["epoch"].astype(str))
        # The columns read per candidate, as arrays: a pandas row lookup costs tens of µs.
        self._lons, self._lats = tiles["lon"].to_numpy(float), tiles["lat"].to_numpy(float)
        self._epochs = tiles["epoch"].astype(str).to_numpy()
        self.matcher = None if config.matcher == "dense" else make_matcher(config)
        # A window's features live as long as the raster cache keeps the window.
        self._features: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    def targets(self, rows: np.ndarray, half_m: float, gsd_m: float) -> list[Target]:
        """One target per gallery row: a window of at least ``half_m`` either side of its centre.
        With SIFT, neighbouring rows share one window that holds each one's own (:meth:`_groups`),
        and so its features: registration fits them once."""
        found: dict[int, Target] = {}
        for members, epoch, lon, lat, half in self._groups(rows, half_m):
            window = self.rasters.window(epoch, lon, lat, half, gsd_m)
            features = None
            if self.matcher is not None:
                if window not in self._features:
                    self._features[window] = self.matcher.features(window.pixels)
                features = self._features[window]
            for member in members:
                row = int(rows[member])
                found[member] = Target(window.pixels, features, window.lonlat,
                                       (float(self._lons[row]), float(self._lats[row])),
                                       window.gsd_m, window.north_deg, window)
        return [found[member] for member in range(len(rows))]

    def _groups(self, rows: np.ndarray, half_m: float) -> list[tuple]:
        """(members, epoch, lon, lat, half-size m) of each window to read. With
        ``config.merge_windows`` and SIFT, rows are taken in order, each joining the first group
        of its epoch whose window would still hold every member's own (``half_m`` either side
        of its centre: the group's window is centred on the span of its centres and reaches
        ``half_m`` past it) and be no larger than the members' own windows together (side
        2 half_m + span, squared, at most n (2 half_m) squared). A lone row: its own window."""
        rows = np.asarray(rows, np.int64)
        lons, lats, epochs = self._lons[rows], self._lats[rows], self._epochs[rows]
        merge = self.config.merge_windows and self.config.matcher == "sift"
        # Metres east and north of the first (equirectangular: a few km at most apart).
        east = np.radians(lons - lons[:1]) * np.cos(np.radians(lats[:1])) * EARTH_RADIUS_M
        north = np.radians(lats - lats[:1]) * EARTH_RADIUS_M

        def span(members: list[int]) -> float:
            return max(np.ptp(east[members]), np.ptp(north[members]))

        groups: list[list[int]] = []
        for member in range(len(rows)):
            for group in groups if merge else ():
                joined = group + [member]
                if (epochs[group[0]] == epochs[member]
                        and (2 * half_m + span(joined)) ** 2 <= len(joined) * (2 * half_m) ** 2):
                    group.append(member)
                    break
            else:
                groups.append([member])
        out = []
        for group in groups:
            if len(group) == 1:
                out.append((group, epochs[group[0]], lons[group[0]], lats[group[0]], half_m))
                continue
            # The centre of the span in lon/lat is the centre of its span in metres.
            lon = (lons[group].max() + lons[group].min()) / 2
            lat = (lats[group].max() + lats[group].min()) / 2
            out.append((group, epochs[group[0]], float(lon), float(lat), half_m + span(group) / 2))
        return out

    def working_gsd_m(self, rows: np.ndarray, view_gsd_m: float) -> float:
        """The view's ground sampling, or the coarsest of its candidates' rasters'."""
        native = max(self.rasters.native_gsd_m(str(self._epochs[int(r)])) for r in rows)
        return max(native, view_gsd_m) if np.isfinite(view_gsd_m) else native

    def register(self, view: tuple, heading: float, rows: np.ndarray,
                 check: bool | Callable[[float], bool]) -> tuple[Registration, list[float]]:
        """One view (a row of :data:`g2cl.position.views.VIEW_COLUMNS`) turned by ``heading``
        against the windows of gallery ``rows``; the Registration and the milliseconds of
        each stage (:data:`g2cl.position.views.TIMING_COLUMNS`)."""
        config = self.config
        started = time.perf_counter()
        gsd = _number(view.gsd_m)
        work = self.working_gsd_m(rows, gsd) if len(rows) else gsd
        dense = config.matcher == "dense"
        prepared = prepare_view(view.image, heading_deg=heading,
                                altitude_m=_number(view.altitude_m), gsd_m=gsd,
                                tilt_deg=_number(view.tilt_deg),
                                tilt_azimuth_deg=_number(view.tilt_azimuth_deg),
                                working_gsd_m=work, turn=not dense)
        viewed = time.perf_counter()
        failure = size_failure(prepared.image)
        if dense and not failure:
            failure = _dense_failure(prepared, heading)
        height, width = prepared.image.shape[:2]
        ground = (prepared.gsd_m if np.isfinite(prepared.gsd_m) else work) * math.hypot(
            width, height) / 2
        view_features = (None if dense or failure else self.matcher.features(prepared.image))
        featured = time.perf_counter()
        targets = [] if failure else self.targets(rows, config.window_margin * ground, work)
        tiled = time.perf_counter()
        focal = prepared.focal_px if np.isfinite(prepared.focal_px) else None
        if failure:
            result = Registration(False, -1, math.nan, math.nan, math.nan, math.nan, math.nan,
                                  0, 0, math.nan, failure, (0,) * len(rows),
                                  tuple(range(len(rows))))
        elif dense:
            fits = [dense_fit(prepared.image, target.window, heading_deg=heading,
                              corrections_deg=_corrections(check),
                              scale=prepared.gsd_m / target.gsd_m, config=config)
                    for target in targets]
            result = decide(fits, targets, prepared.point_px, focal_px=focal, config=config)
        else:
            expected = [prepared.gsd_m / t.gsd_m if np.isfinite(prepared.gsd_m) else None
                        for t in targets]
            result = register_targets(prepared.image, prepared.point_px, targets,
                                      expected_scales=expected, check_rotation=check,
                                      focal_px=focal, config=config,
                                      view_features=view_features, matcher=self.matcher)
        done = time.perf_counter()
        return result, list(np.array([viewed - started, featured - viewed, tiled - featured,
                                      done - tiled]) * 1e3)


def _dense_failure(prepared, heading: float) -> str:
    if not np.isfinite(heading):
        return "dense matching needs a heading (a compass, a prior or a registered neighbour)"
    if not np.isfinite(prepared.gsd_m):
        return "dense matching needs the view's ground sampling (an altitude)"
    return ""


def _corrections(check) -> tuple[float, ...]:
    """The heading corrections a dense search tries: those the prior allows."""
    if not callable(check):
        return (0.0,)
    return tuple(c for c in DENSE_CORRECTIONS_DEG if check(c)) or (0.0,)


def registration_targets(index: Index | None, tiles: pd.DataFrame, config: RegisterConfig, *,
                         meta: dict | None = None,
                         where: str | os.PathLike | None = None) -> TileCache | MapTargets:
    """What views are registered against (``config.against``): the gallery tiles' images
    (:class:`g2cl.position.views.TileCache`, which needs the index) or windows of the map
    rasters (:class:`MapTargets`; the rasters the index records, or a gallery's ``meta``
    where there is no index)."""
    if config.against == "map":
        return MapTargets(tiles, index.meta if index is not None else meta or {}, config,
                          where if index is None else Path(index.root))
    if index is None:
        raise InputError(where, "registration against the tiles reads their images, which a "
                                "gallery does not hold: give the map its index, or register "
                                "against the map (--register-on map)")
    return TileCache(index, tiles, config)
