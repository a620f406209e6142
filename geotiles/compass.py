"""A compass that lies, for simulated flights (``geotiles fly --compass-*``): a constant offset,
Gaussian noise per frame, and 180 deg flips on chosen legs or at random, as real UAV headings
from metadata show them (a yaw tag of the airframe rather than the camera, a mounting offset).

A frame's ``heading_deg`` stays its true heading; what its metadata reports goes to the index's
``compass_deg`` column, which tracking and evaluation take as the heading prior
(:func:`geotiles.index.schema.reported_heading`).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .errors import InputError


class CompassFaults(Protocol):
    """The settings of a flight that its compass faults read (:class:`geotiles.flight.FlightConfig`)."""

    pattern: str
    legs: int
    seed: int
    compass_offset_deg: float
    compass_noise_deg: float
    compass_flip_every: int
    compass_flip_probability: float


def check_compass(config: CompassFaults) -> None:
    """Refuse compass-fault settings that contradict each other or the flight."""
    words = {name: name for name in ("compass_flip_every", "compass_flip_probability", "legs",
                                     "pattern")}
    if config.compass_flip_every and config.compass_flip_probability:
        raise InputError(None, "{compass_flip_every} and {compass_flip_probability} are two "
                               "rules for the same flips: give one", arguments=words)
    if config.compass_flip_every and config.pattern != "lawnmower":
        raise InputError(None, "{compass_flip_every} flips the compass on legs, which only a "
                               "lawnmower survey has; use {compass_flip_probability} for a "
                               "random path", arguments=words)
    if config.compass_flip_every > config.legs:
        raise InputError(None, f"{{compass_flip_every}} {config.compass_flip_every} flips no leg "
                               f"of a survey of {config.legs} leg(s): lower it or raise {{legs}}",
                         arguments=words)


def has_compass_faults(config: CompassFaults) -> bool:
    return bool(config.compass_offset_deg or config.compass_noise_deg or config.compass_flip_every
                or config.compass_flip_probability)


def reported_headings(config: CompassFaults, flight: int, heading_deg: np.ndarray,
                      leg: np.ndarray) -> np.ndarray:
    """The heading each frame of flight number ``flight`` reports, from its true ``heading_deg``
    and survey ``leg`` (from 0; -1 on a cross-over or a random path) with the compass faults of
    ``config``, drawn from a generator of their own (the flight's frames are the same with or
    without faults)."""
    rng = np.random.default_rng([config.seed, flight, 2**32 - 1])
    frames = len(heading_deg)
    reported = heading_deg + config.compass_offset_deg
    reported = reported + rng.normal(0.0, config.compass_noise_deg, frames)
    if config.compass_flip_every:
        flipped = (leg >= 0) & ((leg + 1) % config.compass_flip_every == 0)
    elif config.pattern == "lawnmower":
        flipped = (leg >= 0) & (rng.random(config.legs) < config.compass_flip_probability)[
            np.maximum(leg, 0)]
    else:
        flipped = rng.random(frames) < config.compass_flip_probability
    return (reported + 180.0 * flipped) % 360.0
