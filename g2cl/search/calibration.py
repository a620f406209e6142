"""Calibrated confidence: the probability that a retrieval fix is within 5 m and within 20 m,
and the stage each fix is reported at.

The retrieval confidence (the softmax probability of the top-1 location) ranks fixes, but it
is not a probability of being right: on a hard region a confidence of 0.9 may be right half the
time. So it is mapped to one by Platt scaling, a logistic curve in the logit of the confidence,
fitted by maximum likelihood (scipy) on views the model was **not** tested on
(:mod:`g2cl.evaluation.calibration` fits it in every ``g2cl evaluate`` and writes it as
``calibration.json``, :func:`write_calibration`).

The curve is monotone (its slope is held at 0 or above: a more confident retrieval is never
less likely right), so a view less confident than those fitted on cannot borrow a high
probability from a slope the data do not support. A fix is *confident* when its calibrated
probability of being within 20 m is at least :data:`CONFIDENT_P`, its confidence is at least
the lowest of the fitted views' (``support``: the curve is not extrapolated below the data it
was fitted on), and it is above the confidence of every fitted view that was 20 m or more off
(``miss_ceiling``). If the calibration holds, at most 1 % of confident fixes are farther.

The miss ceiling is there because a logistic curve is a shape, not the data: its tail at 0.99
is set by the bulk of the views, and a few misses just above its threshold do not move it. On
banepa-xp's buffer views (256, where the calibration is fitted) a 5-fold cross-validation of the
curve alone left 1.6 % of confident fixes 20 m or more off, with the ceiling 1.0 %; on
zanzibar-xp's and naip-xt's it changed nothing (``benchmarks/results/faults.md``).
:func:`fix_stages` names what a fix rests on: ``registered`` (matched against a tile),
``retrieval`` (a confident retrieval), else ``none``: no fix, whatever the retrieval guessed.
"Within" is :func:`g2cl.search.positions.within`'s rule, strictly below.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from geotiles.errors import InputError
from geotiles.outputs import write_text_atomic
from geotiles.special_files import special_kind

WITHIN = (5.0, 20.0)
CONFIDENT_P = 0.99
CONFIDENT_WITHIN_M = 20.0
CONFIDENT_RULE = (f"confident: calibrated P(within {CONFIDENT_WITHIN_M:g} m) >= {CONFIDENT_P}, "
                  "a confidence no lower than the fitted views' lowest, and above every fitted "
                  f"view's that was {CONFIDENT_WITHIN_M:g} m or more off")
BINS = 10
CALIBRATION_FILE = "calibration.json"
STAGES = ("registered", "retrieval", "none")
_KIND = "g2cl calibration"
_EPS = 1e-6


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), _EPS, 1 - _EPS)
    return np.log(p / (1 - p))


@dataclass(frozen=True)
class Platt:
    """P(hit) = sigmoid(a * logit(confidence) + b)."""

    a: float
    b: float

    def __call__(self, confidence: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-(self.a * _logit(confidence) + self.b)))


def fit_platt(confidence: np.ndarray, hit: np.ndarray) -> Platt:
    """The maximum-likelihood logistic curve of ``hit`` (bool) on the logit of
    ``confidence``, its slope held at 0 or above (module notes)."""
    x, y = _logit(confidence), np.asarray(hit, np.float64)

    def loss(params):
        z = params[0] * x + params[1]
        # log(1 + e^z) - y z, stably; its gradient is (sigmoid(z) - y) * (x, 1).
        value = np.logaddexp(0.0, z) - y * z
        p = 1.0 / (1.0 + np.exp(-z))
        return value.mean(), np.array([((p - y) * x).mean(), (p - y).mean()])

    found = minimize(loss, np.array([1.0, 0.0]), jac=True, method="L-BFGS-B",
                     bounds=[(0.0, None), (None, None)])
    return Platt(float(found.x[0]), float(found.x[1]))


def reliability(predicted: np.ndarray, hit: np.ndarray, bins: int = BINS) -> tuple[list[dict], float]:
    """(the reliability table: per bin of predicted probability with views in it, its range,
    views, mean predicted and observed share; the expected calibration error)."""
    predicted, hit = np.asarray(predicted, np.float64), np.asarray(hit, bool)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(predicted, edges[1:-1]), 0, bins - 1)
    rows, ece = [], 0.0
    for b in range(bins):
        chosen = which == b
        if not chosen.any():
            continue
        mean_p, observed = float(predicted[chosen].mean()), float(hit[chosen].mean())
        rows.append({"from": float(edges[b]), "to": float(edges[b + 1]),
                     "views": int(chosen.sum()), "predicted": mean_p, "observed": observed})
        ece += chosen.mean() * abs(mean_p - observed)
    return rows, float(ece)


@dataclass(frozen=True)
class Calibration:
    """The fitted curves (one per distance of :data:`WITHIN`), where they were fitted, the
    sha256 of the checkpoint whose confidences they map (None: not tied to one), the lowest
    confidence among the fitted views (``support``) and the highest among those of them
    :data:`CONFIDENT_WITHIN_M` or more off (``miss_ceiling``; 0: none was)."""

    curves: dict[float, Platt]
    fitted_on: str
    views: int
    checkpoint_sha256: str | None = None
    support: float = 0.0
    miss_ceiling: float = 0.0

    @classmethod
    def fit(cls, confidence: np.ndarray, errors_m: np.ndarray, fitted_on: str,
            checkpoint_sha256: str | None = None) -> Calibration:
        errors_m, confidence = np.asarray(errors_m, np.float64), np.asarray(confidence, np.float64)
        missed = ~(errors_m < CONFIDENT_WITHIN_M)
        return cls({m: fit_platt(confidence, errors_m < m) for m in WITHIN}, fitted_on,
                   len(errors_m), checkpoint_sha256,
                   float(confidence.min()) if len(confidence) else 1.0,
                   float(confidence[missed].max()) if missed.any() else 0.0)

    def probability(self, confidence: np.ndarray, within_m: float) -> np.ndarray:
        """Calibrated P(error < ``within_m``), one of :data:`WITHIN`."""
        return self.curves[float(within_m)](confidence)

    def confident(self, confidence: np.ndarray) -> np.ndarray:
        """The fixes the rule calls confident (module notes)."""
        confidence = np.asarray(confidence, np.float64)
        return ((self.probability(confidence, CONFIDENT_WITHIN_M) >= CONFIDENT_P)
                & (confidence >= self.support) & (confidence > self.miss_ceiling))

    def columns(self, confidence: np.ndarray) -> dict[str, np.ndarray]:
        """``calibrated_p5m``, ``calibrated_p20m`` and ``confident`` of these confidences."""
        out = {f"calibrated_p{m:g}m": self.probability(confidence, m) for m in WITHIN}
        out["confident"] = self.confident(confidence)
        return out

    def block(self, confidence: np.ndarray, errors_m: np.ndarray) -> dict:
        """The ``calibration`` block of metrics.json for views with these confidences and
        errors (module notes)."""
        errors_m = np.asarray(errors_m, np.float64)
        confident = self.confident(confidence)
        out = {
            "rule": CONFIDENT_RULE,
            "method": "Platt scaling of the logit of the retrieval confidence",
            "fitted_on": self.fitted_on, "fitted_views": self.views, "support": self.support,
            "miss_ceiling": self.miss_ceiling,
            "curves": {f"within_{m:g}m": asdict(c) for m, c in self.curves.items()},
            "views": len(errors_m),
            "confident_share": float(confident.mean()) if len(confident) else None,
            "confident_views": int(confident.sum()),
            "confident_beyond_20m": int((confident & ~(errors_m < 20.0)).sum()),
            "confident_beyond_20m_share": (float((~(errors_m[confident] < 20.0)).mean())
                                           if confident.any() else None),
        }
        for m, curve in self.curves.items():
            table, ece = reliability(curve(confidence), errors_m < m)
            out[f"within_{m:g}m"] = {"ece": ece, "reliability": table}
        return out

    def to_dict(self) -> dict:
        return {"kind": _KIND, "rule": CONFIDENT_RULE,
                "curves": {f"within_{m:g}m": asdict(c) for m, c in self.curves.items()},
                "fitted_on": self.fitted_on, "fitted_views": self.views,
                "checkpoint_sha256": self.checkpoint_sha256, "support": self.support,
                "miss_ceiling": self.miss_ceiling}

    @classmethod
    def from_dict(cls, values: object, source: str | os.PathLike) -> Calibration:
        """A calibration read back from JSON, checked: every fault one InputError."""
        if not isinstance(values, dict) or values.get("kind") != _KIND:
            raise InputError(source, f"not a calibration (no \"kind\": \"{_KIND}\"); "
                                     "g2cl evaluate writes one, calibration.json")
        curves = {}
        for m in WITHIN:
            curve = (values.get("curves") or {}).get(f"within_{m:g}m")
            if not (isinstance(curve, dict) and all(
                    isinstance(curve.get(p), (int, float)) and not isinstance(curve.get(p), bool)
                    and math.isfinite(curve[p]) for p in ("a", "b"))):
                raise InputError(source, f"calibration: curve within_{m:g}m must hold finite "
                                         "numbers a and b")
            curves[m] = Platt(float(curve["a"]), float(curve["b"]))
        sha = values.get("checkpoint_sha256")
        if sha is not None and not (isinstance(sha, str) and len(sha) == 64):
            raise InputError(source, "calibration: checkpoint_sha256 must be 64 hex digits")
        views, support = values.get("fitted_views"), values.get("support", 0.0)
        if "miss_ceiling" not in values:
            raise InputError(source, "calibration: no miss_ceiling (written by an older g2cl, "
                                     "whose rule called more fixes confident); fit it again with "
                                     "g2cl evaluate")
        for name, value in (("support", support), ("miss_ceiling", values["miss_ceiling"])):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and 0.0 <= value <= 1.0):
                raise InputError(source, f"calibration: {name} must be a confidence from 0 to 1")
        return cls(curves, str(values.get("fitted_on", "")),
                   views if isinstance(views, int) else 0, sha, float(support),
                   float(values["miss_ceiling"]))

    def check_model(self, checkpoint_sha256: str | None, source: str | os.PathLike) -> None:
        """Refuse a calibration fitted for another model's confidences."""
        if None not in (self.checkpoint_sha256, checkpoint_sha256) and (
                self.checkpoint_sha256 != checkpoint_sha256):
            raise InputError(source, f"calibration fitted for checkpoint "
                                     f"{self.checkpoint_sha256[:12]}..., not for this model "
                                     f"({checkpoint_sha256[:12]}...); calibrate it with g2cl "
                                     "evaluate")


def cross_validate(confidence: np.ndarray, errors_m: np.ndarray, *, folds: int = 5,
                   repeats: int = 20, seed: int = 0) -> dict:
    """How the rule would have fared on views it was not fitted on, from the fitted views alone:
    ``repeats`` random ``folds``-fold splits, each fold's views judged by a calibration fitted on
    the others. The shares of confident fixes and of them 20 m or more off, with the rule and
    with the curve alone (no ``miss_ceiling``), pooled over every fold and repeat."""
    confidence, errors_m = np.asarray(confidence, np.float64), np.asarray(errors_m, np.float64)
    missed = ~(errors_m < CONFIDENT_WITHIN_M)
    counts = {"rule": [0, 0], "curve_alone": [0, 0]}
    rng = np.random.default_rng(seed)
    for _ in range(repeats if len(confidence) >= folds else 0):
        fold = rng.permutation(len(confidence)) % folds
        for f in range(folds):
            fitted = Calibration.fit(confidence[fold != f], errors_m[fold != f], "fold")
            held = fold == f
            for name, rule in (("rule", fitted), ("curve_alone", replace(fitted, miss_ceiling=0.0))):
                sure = rule.confident(confidence[held])
                counts[name][0] += int(sure.sum())
                counts[name][1] += int((sure & missed[held]).sum())
    judged = repeats * len(confidence) if len(confidence) >= folds else 0
    return {"folds": folds, "repeats": repeats, "seed": seed, **{  # None: too few views to fold
        name: {"confident_share": sure / judged if judged else None,
               "confident_beyond_20m_share": wrong / sure if sure else None}
        for name, (sure, wrong) in counts.items()}}


def write_calibration(calibration: Calibration, path: str | os.PathLike) -> None:
    write_text_atomic(path, json.dumps(calibration.to_dict(), indent=2) + "\n")


def read_calibration(path: str | os.PathLike) -> Calibration:
    """A calibration.json, checked (one InputError naming the file for any fault)."""
    kind = special_kind(path)
    if kind is not None:
        raise InputError(path, f"is {kind}, not a calibration file")
    if not Path(path).is_file():
        raise InputError(path, "no such calibration file (g2cl evaluate writes one, "
                               f"EVAL/{CALIBRATION_FILE})")
    try:
        values = json.loads(Path(path).read_text())
    except (ValueError, UnicodeError) as exc:
        raise InputError(path, f"corrupt calibration (not JSON: {exc})") from None
    return Calibration.from_dict(values, path)


def fix_stages(registered: np.ndarray, confident: np.ndarray) -> np.ndarray:
    """What each fix rests on: ``registered``, else ``retrieval`` where it is confident, else
    ``none`` (no fix)."""
    registered, confident = np.asarray(registered, bool), np.asarray(confident, bool)
    return np.where(registered, "registered", np.where(confident, "retrieval", "none"))
