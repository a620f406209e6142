"""Heading priors: the compass bearing each view is turned north-up by, with its uncertainty.

A compass, or a photo's yaw tag, is a prior, not a fact: DJI's FlightYaw and GimbalYaw differ,
mounts add offsets, and a whole leg may be reported 180 deg off (the Brighton photos' middle
leg). Each image therefore carries a mean bearing (NaN: no prior at all, ``--heading unknown``)
and a standard deviation, and the prior may cover a 180 deg flip.

The prior decides two things:

- **Retrieval's hypotheses** (:meth:`HeadingPriors.hypotheses`): the bearings a view is embedded
  at; each tile is then scored by its best bearing (:mod:`g2cl.search.rotations`). A narrow
  prior is one bearing, or two with a flip covered; a prior wider than :data:`WIDE_SIGMA_DEG`,
  or none, is ``turns`` bearings evenly spaced (4 by default, 8 as an option).
- **Registration's window** (:meth:`HeadingPriors.allows`): the rotations a fit may have and
  still be accepted. Registration is rotation-invariant and measures the heading; a fit with
  enough, well-spread inliers is accepted at any rotation within 3 sigma of the prior (at least
  the registration's own ``max_rotation_deg``), of its flip where covered, or at any rotation
  without a prior. The accepted rotation is the heading correction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# A photo's or a simulated compass's heading: good to a few degrees when right, but tags differ
# by mounting offsets and drift; 15 deg (3 sigma 45 deg) is wide for a compass and narrow
# against the 90 deg between quarter-turn hypotheses.
DEFAULT_SIGMA_DEG = 15.0
# Beyond this spread one bearing (and its flip) no longer covers the prior: evenly spaced turns.
WIDE_SIGMA_DEG = 45.0
TURN_CHOICES = (4, 8)
DEFAULT_TURNS = 4
WINDOW_SIGMAS = 3.0
# The prior probability of a reversed heading. Chosen on the shipped sample's 175 test views
# (the README's first model), not on a benchmark region: at 0.3 their R@1 with a true compass is
# unchanged (0.817 with and without the flip hypothesis) while with every compass reversed it
# rises from 0.223 to 0.411; 0.4 gives 0.789 / 0.589, 0.1 gives 0.817 / 0.229.
FLIP_PROBABILITY = 0.3


def wrap_deg(angle: np.ndarray | float) -> np.ndarray:
    """Angles folded into [-180, 180)."""
    return (np.asarray(angle, np.float64) + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class HeadingPriors:
    """One heading prior per image. ``mean_deg`` NaN: no prior (any heading); ``sigma_deg``:
    the standard deviation of the others; ``flips``: whether a bearing 180 deg from the mean is
    as likely as the mean (a reversed leg); ``turns``: the hypotheses of a wide or absent
    prior."""

    mean_deg: np.ndarray
    sigma_deg: np.ndarray
    flips: bool = True
    turns: int = DEFAULT_TURNS

    def __post_init__(self) -> None:
        if self.turns not in TURN_CHOICES:
            raise ValueError(f"turns must be one of {TURN_CHOICES}, not {self.turns}")
        mean = np.asarray(self.mean_deg, np.float64)
        sigma = np.broadcast_to(np.asarray(self.sigma_deg, np.float64), mean.shape)
        if np.any(np.isinf(mean)) or np.any(~(sigma[np.isfinite(mean)] >= 0)) or np.any(
                np.isinf(sigma)):
            raise ValueError("a heading prior needs a finite mean (or NaN for none) and a "
                             "non-negative, finite sigma")
        object.__setattr__(self, "mean_deg", mean)
        object.__setattr__(self, "sigma_deg", np.array(sigma))

    @classmethod
    def known(cls, mean_deg: np.ndarray | float, sigma_deg: float | np.ndarray = DEFAULT_SIGMA_DEG, *,
              flips: bool = True, turns: int = DEFAULT_TURNS) -> HeadingPriors:
        """Priors around ``mean_deg`` (per image, NaN for none)."""
        mean = np.asarray(mean_deg, np.float64)
        return cls(mean, np.broadcast_to(np.asarray(sigma_deg, np.float64), mean.shape),
                   flips=flips, turns=turns)

    @classmethod
    def unknown(cls, count: int, *, turns: int = DEFAULT_TURNS) -> HeadingPriors:
        """No prior for any of ``count`` images."""
        return cls(np.full(count, np.nan), np.full(count, np.nan), turns=turns)

    def __len__(self) -> int:
        return len(self.mean_deg)

    def as_is(self) -> np.ndarray:
        """Per image: used as it is, north-up already (mean NaN, sigma 0: ``--unrotated``, or
        a model not trained north-up)."""
        return ~np.isfinite(self.mean_deg) & (self.sigma_deg == 0)

    def wide(self) -> np.ndarray:
        """Per image: no prior, or one wider than :data:`WIDE_SIGMA_DEG`."""
        unknown = ~np.isfinite(self.mean_deg) & ~self.as_is()
        return unknown | (np.isfinite(self.mean_deg) & (self.sigma_deg > WIDE_SIGMA_DEG))

    def turned_by(self) -> np.ndarray:
        """The bearing each image is turned north-up by before registration: its prior's mean
        (NaN, used as it is, where there is none)."""
        return self.mean_deg.copy()

    def log_weights(self) -> list[np.ndarray]:
        """Per image, the log prior probability of each of its :meth:`hypotheses` (added to a
        tile's similarity at the model's temperature, so that a flip must be clearly better to
        win): a flip has :data:`FLIP_PROBABILITY`, evenly spaced turns are equally likely."""
        flip = np.log([1.0 - FLIP_PROBABILITY, FLIP_PROBABILITY])
        return [flip if len(b) == 2 and not wide else np.zeros(len(b))
                for b, wide in zip(self.hypotheses(), self.wide())]

    def hypotheses(self) -> list[np.ndarray]:
        """Per image, the bearings it is embedded at (see the module notes)."""
        out = []
        for mean, wide, as_is in zip(self.mean_deg, self.wide(), self.as_is()):
            if as_is:
                out.append(np.array([np.nan]))
            elif wide:
                start = mean if np.isfinite(mean) else 0.0
                out.append(wrap_deg(start + 360.0 / self.turns * np.arange(self.turns)))
            else:
                out.append(wrap_deg(np.array([mean, mean + 180.0] if self.flips else [mean])))
        return out

    def allows(self, rotation_deg: float, row: int, floor_deg: float) -> bool:
        """Whether a registration fit of image ``row`` turned by its mean, rotated by
        ``rotation_deg`` (clockwise, view to map), is a heading the prior allows."""
        if self.wide()[row]:
            return True
        window = max(floor_deg, WINDOW_SIGMAS * float(self.sigma_deg[row]))
        off = abs(float(wrap_deg(rotation_deg)))
        return off <= window or (self.flips and 180.0 - off <= window)

    def describe(self) -> str:
        """One line for metrics files: what the priors were."""
        known = np.isfinite(self.mean_deg)
        if self.as_is().all():
            return "views used as they are (no heading)"
        if not known.any():
            return f"no heading prior: {self.turns} turns per view"
        sigmas = sorted({float(s) for s in self.sigma_deg[known]})
        text = (f"heading prior sigma {', '.join(f'{s:g}' for s in sigmas)} deg"
                f"{', 180 deg flips covered' if self.flips else ''}")
        if (~known).any():
            text += f"; {int((~known).sum())} views without a prior ({self.turns} turns)"
        return text


def corrected_heading(turned_by_deg: float, rotation_deg: float) -> float:
    """The heading a registration measured: the bearing the view was turned by plus the fit's
    rotation (0 for a view used as it is)."""
    base = turned_by_deg if math.isfinite(turned_by_deg) else 0.0
    return float(wrap_deg(base + rotation_deg)) % 360.0
