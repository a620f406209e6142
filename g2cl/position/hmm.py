"""Positioning a whole flight: a hidden Markov model over the location grid.

Why an HMM on the grid rather than a particle filter: the retrieval emission only exists at the
gallery's locations, so a grid state loses nothing retrieval can tell, the sums are exact (a
5-state chain can be checked by hand), and a sparse transition keeps a frame at a sparse
matrix-vector product (about 1 ms per 100,000 states, see ``benchmarks/bench_track.py``).

- **State**: the UAV is at one of the gallery's distinct locations (the ground nearer to it
  than to any other: its cell).
- **Transition** from a frame to the next, ``dt`` seconds later: over the locations within
  ``max_speed_m_s * dt + slack`` of the current one and exactly 0 beyond, so the speed bound is
  hard. Inside that disc the weight falls off as a Gaussian of ``falloff`` times its radius
  (``None``: uniform): a UAV rarely flies at its top speed. Chosen on exploratory banepa-xp
  flights, not those of the benchmark: on five (seeds 0 and 1) a falloff of 0.5 cut the worst
  filtered error after the fifth frame from 27 to 19 m against the uniform disc; on 17 (seeds
  0-3) it left 3 filtered / 1 smoothed frames beyond 20 m after the fifth, against 7 / 6
  uniform, 8 / 2 at 0.3 and 4 / 4 at 0.7. The slack is the cell diagonal (``sqrt 2`` grid spacings): a move within the
  bound between any points of two cells is never excluded. Gaps in time only widen the disc;
  a disc that would hold more than ``max_row_states`` locations (a long gap on a dense grid) is
  applied as several smaller steps whose reach adds up to at least the same bound.
- **Emission** of a frame at each location: the softmax, at ``temperature``, of the location's
  best retrieval similarity (over its gallery tiles), mixed with a uniform floor ``floor``: a
  retrieval can be confidently wrong (a repeated roof, a changed field), and without a floor one
  such frame would make the true position impossible for the rest of the flight. The start
  prior (``--start``) is a Gaussian in metres, cut at 3 sigma.
- **Position fixes** (``lon, lat, sigma_m`` per frame, e.g. registered positions): a fix
  multiplies the frame's emission by its Gaussian likelihood at each state, evaluated for the
  state's *cell*: sigma widened by the cell's own spread (``spacing / sqrt 12`` per axis), since
  the state stands for all the ground nearer to it than to any other location. A fix is first
  gated as the raw fix is (below): one that lies in the least likely ``gate`` share of the
  prediction is rejected and the frame contributes its retrieval only, in filtering and in
  smoothing alike, so a wrong fix beyond the speed bound cannot drag the track. Where the grid
  is coarse beside a frame's reach (naip-xt: 5 s between frames, cells 160 m apart) that gate
  lets through a fix several hundred metres from the last one; so a fix is also rejected when
  the last accepted fix could not reach it at ``max_speed_m_s`` (3 sigma each,
  :func:`~g2cl.position.bridge.reachable`), unless the fix rejected just before it can: two
  fixes that agree with each other outvote one before them, and a wrong fix accepted once
  locks out no more than the next.
- **Filtering** (online, one frame at a time, :class:`ForwardFilter`):
  ``alpha_t = L_t * (K_t^T alpha_{t-1})``, normalised. **Smoothing** (after the flight):
  ``beta_{t-1} = K_t (L_t * beta_t)`` and ``gamma_t = alpha_t * beta_t``, normalised.
- **Estimate**: the posterior-weighted mean of the locations within ``estimate_spacings`` grid
  spacings of the most probable one (filtered or smoothed; 0: that location alone). The UAV
  flies between grid points, and neighbouring locations' tiles overlap, so their shares of the
  posterior say where between them it is. A frame with an accepted fix knows more than the
  grid. A location *agrees* with the fix when some point of its cell may lie within 3 sigma of
  it: the location is within ``spacing / sqrt 2 + 3 sigma`` of the fix (half a square cell's
  diagonal). When the most probable location agrees, the posterior mass of every agreeing
  location of the neighbourhood is placed at the fix itself (retrieval says which cell, the fix
  where in it) and the rest stays at its locations: the *fix-weighted* estimate (``on_fix``).
  Otherwise the fix and the posterior disagree and the grid estimate stands.
  **Confidence**: the posterior mass within ``confidence_radius_m`` of the estimate.
- **Rejection**: a frame's raw fix (its top-1 retrieved location) is rejected as impossible when
  it lies in the least likely ``gate`` share of the prediction: the predicted probability of
  every location within one spacing of the fix is no higher than that of locations holding, all
  together, less than ``gate`` of the mass. A start without a prior rejects nothing (a uniform
  prediction has no unlikely part). The rejected frame's emission still enters the update: the
  floor keeps it from dragging the track, and its second-best locations may still be right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from scipy import sparse
from scipy.spatial import cKDTree

from geotiles.geodesy import EARTH_RADIUS_M, grid_spacing_m, haversine_m, unit_vectors

from .bridge import bridge_fixes, reachable
from .emission import outside_credible
from .settings import TrackConfig

if TYPE_CHECKING:
    from numpy.typing import ArrayLike


def _chord(metres: float) -> float:
    """Unit-sphere chord of a great-circle distance: the kd-tree's radius for it."""
    return 2.0 * math.sin(min(metres / EARTH_RADIUS_M, math.pi) / 2.0)


class StateGrid:
    """The states: locations (lon, lat in degrees) and their exact haversine neighbourhoods;
    the first ``mapped`` are the map's locations, the rest unmapped ground
    (:meth:`over_map`)."""

    def __init__(self, lon: ArrayLike, lat: ArrayLike, spacing_m: float | None = None):
        self.lon = np.asarray(lon, dtype=np.float64)
        self.lat = np.asarray(lat, dtype=np.float64)
        if self.lon.shape != self.lat.shape or self.lon.ndim != 1 or len(self.lon) < 2:
            raise ValueError("a state grid needs at least two locations as 1-D lon/lat arrays")
        self.tree = cKDTree(unit_vectors(self.lon, self.lat))
        self.spacing_m = spacing_m or grid_spacing_m(self.lon, self.lat)
        self.mapped = len(self.lon)
        self._kernels: dict[tuple, tuple[sparse.csr_matrix, sparse.csr_matrix]] = {}

    @classmethod
    def over_map(cls, lon: ArrayLike, lat: ArrayLike, margin_spacings: float) -> StateGrid:
        """The map's locations, then the unmapped states of its holes and of a margin of
        ``margin_spacings`` spacings (:mod:`g2cl.position.unmapped`)."""
        from .unmapped import unmapped_points

        lon, lat = np.asarray(lon, np.float64), np.asarray(lat, np.float64)
        spacing = grid_spacing_m(lon, lat)
        extra_lon, extra_lat = unmapped_points(lon, lat, spacing, margin_spacings)
        grid = cls(np.concatenate([lon, extra_lon]), np.concatenate([lat, extra_lat]), spacing)
        grid.mapped = len(lon)
        return grid

    def __len__(self) -> int:
        return len(self.lon)

    def within(self, lon: float, lat: float, radius_m: float) -> np.ndarray:
        """Indices of the states within ``radius_m`` of (lon, lat)."""
        found = self.tree.query_ball_point(unit_vectors(lon, lat), _chord(radius_m) * (1 + 1e-12))
        return np.asarray(found, dtype=np.intp)

    def distances_m(self, lon: float, lat: float) -> np.ndarray:
        return haversine_m(lon, lat, self.lon, self.lat)

    def kernel(self, radius_m: float, falloff: float | None = None
               ) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
        """(K, K^T): row i spreads over the states within ``radius_m`` of i, uniformly, or with
        ``falloff`` as exp(-d^2 / 2 (falloff * radius)^2); 0 beyond the radius.

        Cached; radii are rounded up to a quarter spacing so that frames a few milliseconds
        apart share one matrix."""
        quantum = self.spacing_m / 4
        radius = quantum * math.ceil(radius_m / quantum - 1e-9)
        key = (radius, falloff)
        if key not in self._kernels:
            rows = self.tree.query_ball_point(self.tree.data, _chord(radius) * (1 + 1e-12))
            counts = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
            columns = np.concatenate([np.asarray(r, dtype=np.int64) for r in rows])
            pointers = np.concatenate([[0], np.cumsum(counts)])
            if falloff is None:
                weights = np.repeat(1.0 / counts, counts)
            else:
                origin = np.repeat(np.arange(len(self)), counts)
                metres = haversine_m(self.lon[origin], self.lat[origin], self.lon[columns],
                                     self.lat[columns])
                weights = np.exp(-0.5 * (metres / (falloff * radius)) ** 2)
                weights /= np.add.reduceat(weights, pointers[:-1])[origin]
            matrix = sparse.csr_matrix((weights, columns, pointers), shape=(len(self), len(self)))
            self._kernels[key] = (matrix, matrix.T.tocsr())
        return self._kernels[key]

    def transition_steps(self, dt_s: float,
                         config: TrackConfig) -> list[tuple[sparse.csr_matrix, sparse.csr_matrix]]:
        """The (K, K^T) kernels that carry a posterior over ``dt_s`` seconds, in order."""
        slack = self.spacing_m * math.sqrt(2.0)
        reach = config.max_speed_m_s * dt_s
        states_per_disc = math.pi * (reach + slack) ** 2 / self.spacing_m**2
        steps = max(1, math.ceil(math.sqrt(states_per_disc / config.max_row_states)))
        return [self.kernel(reach / steps + slack, config.falloff)] * steps


def fix_likelihood(grid: StateGrid, lon: float, lat: float, sigma_m: float,
                   cut_sigmas: float | None = None) -> np.ndarray:
    """(N,) Gaussian likelihood of a position fix at each state, 0 beyond ``cut_sigmas``."""
    distance = grid.distances_m(lon, lat)
    likelihood = np.exp(-0.5 * (distance / sigma_m) ** 2)
    if cut_sigmas is not None:
        likelihood[distance > cut_sigmas * sigma_m] = 0.0
    return likelihood


@dataclass(frozen=True)
class FrameUpdate:
    """What :meth:`ForwardFilter.update` did with one frame: the prediction and the posterior,
    whether the raw fix was rejected, whether the position fix was used, and the likelihood
    that entered (retrieval, times the fix where used: what smoothing must use too)."""

    predicted: np.ndarray
    posterior: np.ndarray
    rejected: bool
    fix_used: bool
    likelihood: np.ndarray


class ForwardFilter:
    """Online filtering, one frame at a time (on board): :meth:`update` per frame."""

    def __init__(self, grid: StateGrid, config: TrackConfig, prior: np.ndarray | None = None):
        self.grid, self.config = grid, config
        self.prior = (np.full(len(grid), 1.0 / len(grid)) if prior is None
                      else np.asarray(prior, dtype=np.float64) / np.sum(prior))
        self.posterior: np.ndarray | None = None
        self.time_s: float | None = None
        # The last accepted fix and the fix rejected after it: (lon, lat, sigma_m, time_s).
        self.last_fix: tuple | None = None
        self.challenger: tuple | None = None

    def predict(self, time_s: float) -> np.ndarray:
        """Where the UAV may be at ``time_s``: the last posterior carried over the elapsed time
        (the prior before the first frame)."""
        if self.posterior is None:
            return self.prior
        if not time_s > self.time_s:
            raise ValueError(f"frame times must increase: {time_s} s after {self.time_s} s")
        predicted = self.posterior
        for _, transposed in self.grid.transition_steps(time_s - self.time_s, self.config):
            predicted = transposed @ predicted
        return predicted

    def update(self, likelihood: np.ndarray, time_s: float, raw_fix: int | None = None,
               fix: tuple[float, float, float] | np.ndarray | None = None) -> FrameUpdate:
        """The frame at ``time_s``: its retrieval ``likelihood`` (N,), its top-1 state
        ``raw_fix`` and an optional position ``fix`` (lon, lat, sigma_m) (module notes).

        A raw fix or a fix is rejected when impossible under the prediction; a frame whose
        likelihood is 0 wherever the prediction is not leaves the prediction as the posterior
        and counts as rejected."""
        predicted = self.predict(time_s)
        rejected = fix_rejected = False
        if raw_fix is not None and self.posterior is not None:
            rejected = self._impossible(predicted, self.grid.lon[raw_fix],
                                        self.grid.lat[raw_fix], extra=raw_fix)
        used = likelihood
        if fix is not None:
            lon, lat, sigma = fix
            stamped = (lon, lat, sigma, float(time_s))
            fix_rejected = self.posterior is not None and (
                self._impossible(predicted, lon, lat) or self._unreachable(stamped))
            if not fix_rejected:
                cell_sigma = math.hypot(sigma, self.grid.spacing_m / math.sqrt(12.0))
                used = likelihood * fix_likelihood(self.grid, lon, lat, cell_sigma)
                if not (predicted * used).sum() > 0:  # a fix off the grid: nothing to weigh
                    used, fix_rejected = likelihood, True
            self.last_fix, self.challenger = ((self.last_fix, stamped) if fix_rejected
                                              else (stamped, None))
        posterior = predicted * used
        total = posterior.sum()
        if total > 0:
            posterior = posterior / total
        else:
            posterior, rejected = predicted, True
        self.posterior, self.time_s = posterior, float(time_s)
        return FrameUpdate(predicted, posterior, rejected, fix is not None and not fix_rejected,
                           used)

    def _unreachable(self, fix: tuple) -> bool:
        """The speed gate of ``fix`` (lon, lat, sigma_m, time_s): neither the last accepted
        fix nor the fix rejected after it reaches it (module notes)."""
        def reaches(before):
            return before is not None and reachable(before, fix, fix[3] - before[3],
                                                    self.config.max_speed_m_s, 3.0)

        return self.last_fix is not None and not (reaches(self.last_fix) or reaches(self.challenger))

    def _impossible(self, predicted: np.ndarray, lon: float, lat: float, extra=None) -> bool:
        """Whether every state within one spacing of (lon, lat), and its nearest state (or
        ``extra``), lies among the least likely ``gate`` of the prediction."""
        near = self.grid.within(lon, lat, self.grid.spacing_m)
        anchor = int(np.argmin(self.grid.distances_m(lon, lat))) if extra is None else extra
        return outside_credible(predicted, np.union1d(near, [anchor]), self.config.gate)


def smooth(alphas: np.ndarray, likelihoods: np.ndarray, time_s: np.ndarray, grid: StateGrid,
           config: TrackConfig) -> np.ndarray:
    """(F, N) smoothed marginals from the filtered ``alphas`` (forward-backward)."""
    gammas = np.empty_like(alphas)
    beta = np.ones(alphas.shape[1])
    gammas[-1] = alphas[-1]
    for t in range(len(alphas) - 1, 0, -1):
        message = likelihoods[t] * beta
        for matrix, _ in reversed(grid.transition_steps(time_s[t] - time_s[t - 1], config)):
            message = matrix @ message
        beta = message / message.max()  # rescaled: only its shape matters
        gamma = alphas[t - 1] * beta
        gammas[t - 1] = gamma / gamma.sum()
    return gammas


@dataclass
class TrackResult:
    """Per frame: ``raw`` (the top-1 state), ``filtered`` and ``smoothed`` (F, 2) lon/lat
    estimates, their confidences, ``rejected`` (the raw fix); ``fix_used`` (a position fix
    entered the filter), ``filtered_on_fix`` / ``smoothed_on_fix`` (the estimate is
    fix-weighted); and the marginals (F, N) themselves."""

    raw: np.ndarray
    filtered: np.ndarray
    smoothed: np.ndarray
    filtered_confidence: np.ndarray
    smoothed_confidence: np.ndarray
    rejected: np.ndarray
    fix_used: np.ndarray
    filtered_on_fix: np.ndarray
    smoothed_on_fix: np.ndarray
    alphas: np.ndarray = field(repr=False)
    gammas: np.ndarray = field(repr=False)


def estimate(grid: StateGrid, marginal: np.ndarray, config: TrackConfig,
             fix: tuple[float, float, float] | np.ndarray | None = None
             ) -> tuple[np.ndarray, float, bool]:
    """(lon, lat) estimate of one marginal, its confidence, and whether it is fix-weighted:
    ``fix`` (lon, lat, sigma_m), an accepted position fix of the frame, or None (module notes)."""
    best = int(np.argmax(marginal))
    near = grid.within(grid.lon[best], grid.lat[best], config.estimate_spacings * grid.spacing_m)
    near = np.union1d(near, [best])
    points = unit_vectors(grid.lon[near], grid.lat[near])
    on_fix = False
    if fix is not None:
        lon, lat, sigma = fix
        from_fix = haversine_m(grid.lon[near], grid.lat[near], lon, lat)
        agree = from_fix <= grid.spacing_m / math.sqrt(2.0) + 3.0 * sigma
        on_fix = bool(agree[near == best][0])
        if on_fix:
            points[agree] = unit_vectors(lon, lat)
    # The weighted mean of unit vectors, pushed back onto the sphere: exact at any longitude.
    mean = marginal[near] @ points
    lon = math.degrees(math.atan2(mean[1], mean[0]))
    lat = math.degrees(math.atan2(mean[2], math.hypot(mean[0], mean[1])))
    confidence = float(marginal[grid.within(lon, lat, config.confidence_radius_m)].sum())
    return np.array([lon, lat]), confidence, on_fix


def _bridged(grid: StateGrid, marginal: np.ndarray, config: TrackConfig, bridge: np.ndarray):
    """The estimate of a frame between two fixes, taking its bridge as a fix (g2cl.position.bridge):
    it may sit on the bridge, but it is on no fix of its own."""
    lonlat, confidence, _ = estimate(grid, marginal, config, bridge)
    return lonlat, confidence, False


def start_prior(grid: StateGrid, lon: float, lat: float, config: TrackConfig) -> np.ndarray:
    """The prior of a known start: a Gaussian of ``start_sigma_m`` cut at 3 sigma, or the
    nearest state when no state lies that close."""
    prior = fix_likelihood(grid, lon, lat, config.start_sigma_m, cut_sigmas=3.0)
    if prior.sum() == 0:
        prior[np.argmin(grid.distances_m(lon, lat))] = 1.0
    return prior / prior.sum()


def track(grid: StateGrid, likelihoods: ArrayLike, time_s: ArrayLike,
          config: TrackConfig = TrackConfig(), *, prior: np.ndarray | None = None,
          raw: ArrayLike | None = None, fixes: ArrayLike | None = None) -> TrackResult:
    """Filter and smooth one sequence: ``likelihoods`` (F, N) of each frame at each state,
    ``time_s`` (F,) strictly increasing, ``raw`` (F,) the top-1 state of each frame (default:
    the most likely state of its emission), ``fixes`` (F, 3) position fixes (lon, lat,
    sigma_m; NaN rows: none) or None."""
    likelihoods = np.asarray(likelihoods, dtype=np.float64)
    time_s = np.asarray(time_s, dtype=np.float64)
    if likelihoods.ndim != 2 or likelihoods.shape[1] != len(grid):
        raise ValueError(f"likelihoods must be (frames, {len(grid)}), not {likelihoods.shape}")
    if len(time_s) != len(likelihoods) or len(time_s) < 2:
        raise ValueError("a sequence needs at least two frames, each with one time")
    if not np.all(np.diff(time_s) > 0):
        raise ValueError("frame times must increase strictly")
    fixes = (np.full((len(time_s), 3), np.nan) if fixes is None
             else np.asarray(fixes, dtype=np.float64))
    if fixes.shape != (len(time_s), 3):
        raise ValueError(f"fixes must be (frames, 3): lon, lat, sigma_m, not {fixes.shape}")
    given = np.isfinite(fixes).all(axis=1)
    raw = likelihoods.argmax(axis=1) if raw is None else np.asarray(raw, dtype=np.intp)
    online = ForwardFilter(grid, config, prior)
    alphas, used = np.empty_like(likelihoods), np.empty_like(likelihoods)
    rejected, fix_used = np.zeros(len(time_s), bool), np.zeros(len(time_s), bool)
    for t, (likelihood, moment) in enumerate(zip(likelihoods, time_s)):
        update = online.update(likelihood, moment, int(raw[t]), fixes[t] if given[t] else None)
        alphas[t], used[t], rejected[t], fix_used[t] = (
            update.posterior, update.likelihood, update.rejected, update.fix_used)
    gammas = smooth(alphas, used, time_s, grid, config)
    accepted = [fixes[t] if fix_used[t] else None for t in range(len(time_s))]
    filtered = [estimate(grid, alpha, config, fix) for alpha, fix in zip(alphas, accepted)]
    bridges = bridge_fixes(time_s, fixes, fix_used, max_speed_m_s=config.max_speed_m_s,
                           bridge_s=config.bridge_s, max_sigma_m=grid.spacing_m / math.sqrt(12.0))
    smoothed = [estimate(grid, gamma, config, fix) if fix is not None or np.isnan(bridge[0])
                else _bridged(grid, gamma, config, bridge)
                for gamma, fix, bridge in zip(gammas, accepted, bridges)]

    def column(estimates, k):
        return np.array([e[k] for e in estimates])

    return TrackResult(
        raw=raw, filtered=column(filtered, 0), smoothed=column(smoothed, 0),
        filtered_confidence=column(filtered, 1), smoothed_confidence=column(smoothed, 1),
        rejected=rejected, fix_used=fix_used, filtered_on_fix=column(filtered, 2),
        smoothed_on_fix=column(smoothed, 2), alphas=alphas, gammas=gammas,
    )


def location_similarities(frame_features: ArrayLike, gallery_features: ArrayLike,
                          gallery_location_ids: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(states' location ids, (F, N) best cosine similarity of each frame to each location's
    gallery tiles). Features are L2-normalised rows, so the dot product is the cosine."""
    codes, ids = pd.factorize(pd.Series(np.asarray(gallery_location_ids)), sort=True)
    scores = np.asarray(frame_features, np.float32) @ np.asarray(gallery_features, np.float32).T
    best = np.full((scores.shape[0], len(ids)), -np.inf, dtype=np.float32)
    np.maximum.at(best.T, codes, scores.T)
    return np.asarray(ids), best
