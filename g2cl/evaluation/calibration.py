"""Calibrated confidence: the probability that a retrieval fix is within 5 m and within 20 m.

The retrieval confidence (the softmax probability of the top-1 location) ranks fixes, but it
is not a probability of being right: on a hard region a confidence of 0.9 may be right half the
time. So it is mapped to one by Platt scaling, a logistic curve in the logit of the confidence,
fitted by maximum likelihood (scipy) on views the model was **not** tested on: the UAV views of
the region's buffer split (its locations are neither trained on nor tested), else of its
training split. The test views never enter the fit (:func:`calibration_split`).

A fix is *confident* when its calibrated probability of being within 20 m is at least
:data:`CONFIDENT_P`: if the calibration holds, at most 1 % of confident fixes are farther. The
report, per evaluation: the reliability table (predicted against observed share, in bins of
predicted probability) for 5 m and 20 m, the expected calibration error (the bin-weighted mean
gap between predicted and observed), the share of confident fixes and how many of them are more
than 20 m off. "Within" is :func:`g2cl.search.positions.within`'s rule, strictly below.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import minimize

if TYPE_CHECKING:
    from geotiles.index import Index

    from ..model.card import Selection
    from ..model.protocols import Embedder
    from ..search.map import SearchMap
    from .summary import Evaluation

WITHIN = (5.0, 20.0)
CONFIDENT_P = 0.99
CONFIDENT_WITHIN_M = 20.0
BINS = 10
_EPS = 1e-6


def calibration_split(splits: Collection[str], query_split: str | None) -> str | None:
    """The split whose views the calibration is fitted on: 'buffer' where the index has one,
    else 'train'; never the query split (None: no split to fit on)."""
    for name in ("buffer", "train"):
        if name in splits and name != query_split:
            return name
    return None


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
    ``confidence``."""
    x, y = _logit(confidence), np.asarray(hit, np.float64)

    def loss(params):
        z = params[0] * x + params[1]
        # log(1 + e^z) - y z, stably; its gradient is (sigmoid(z) - y) * (x, 1).
        value = np.logaddexp(0.0, z) - y * z
        p = 1.0 / (1.0 + np.exp(-z))
        return value.mean(), np.array([((p - y) * x).mean(), (p - y).mean()])

    found = minimize(loss, np.array([1.0, 0.0]), jac=True, method="L-BFGS-B")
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
    """The fitted curves (one per distance of :data:`WITHIN`) and where they were fitted."""

    curves: dict[float, Platt]
    fitted_on: str
    views: int

    @classmethod
    def fit(cls, confidence: np.ndarray, errors_m: np.ndarray, fitted_on: str) -> Calibration:
        errors_m = np.asarray(errors_m, np.float64)
        return cls({m: fit_platt(confidence, errors_m < m) for m in WITHIN}, fitted_on,
                   len(errors_m))

    def confident(self, confidence: np.ndarray) -> np.ndarray:
        """The fixes the rule calls confident (module notes)."""
        return self.curves[CONFIDENT_WITHIN_M](confidence) >= CONFIDENT_P

    def block(self, confidence: np.ndarray, errors_m: np.ndarray) -> dict:
        """The ``calibration`` block of metrics.json for views with these confidences and
        errors (module notes)."""
        errors_m = np.asarray(errors_m, np.float64)
        confident = self.confident(confidence)
        out = {
            "rule": f"confident: calibrated P(within {CONFIDENT_WITHIN_M:g} m) >= {CONFIDENT_P}",
            "method": "Platt scaling of the logit of the retrieval confidence",
            "fitted_on": self.fitted_on, "fitted_views": self.views,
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


def calibrate_evaluation(engine: Embedder, index: Index, search_map: SearchMap,
                         evaluation: Evaluation, selection: Selection, used_split: str | None,
                         *, batch_size: int, progress: bool) -> None:
    """Fit the calibration on the views of :func:`calibration_split` (embedded and retrieved
    as the queries are) and add its ``calibration`` block, for the evaluation's own queries, to
    ``evaluation.metrics``; a ``calibrated_p*`` and a ``confident`` column to its predictions.
    The fix calibrated is the top-1 tile's centre (``localise``'s default estimate). Without a
    split to fit on the block says so."""
    from ..search.positions import CONFIDENCE_K, estimates, position_errors
    from ..search.queries import query_views

    split = calibration_split(set(index.locations["split"]), used_split)
    if split is None:
        evaluation.metrics["calibration"] = {"rule": None, "note": "no split besides the "
                                             "queries' to fit a calibration on"}
        return
    views, _ = query_views(index, split, selection)
    headings = views["heading_deg"].to_numpy() if engine.card.north_up else None
    features = engine.embed_files([index.image_path(p) for p in views["image"]],
                                  headings=headings, batch_size=batch_size, progress=progress,
                                  view="uav")
    found = search_map.search(features, CONFIDENCE_K, use_faiss=False, device=engine.device)
    fitted = estimates(found, search_map.tiles, temperature=engine.card.temperature,
                       refine_k=1, confidence_k=CONFIDENCE_K)
    errors = position_errors(fitted[["lon", "lat"]].to_numpy(),
                             views[["lon", "lat"]].to_numpy(np.float64))
    calibration = Calibration.fit(fitted["confidence"].to_numpy(), errors,
                                  f"the UAV views of split {split!r}")
    predictions = evaluation.predictions
    confidence = predictions["confidence"].to_numpy()
    for m, curve in calibration.curves.items():
        predictions[f"calibrated_p{m:g}m"] = curve(confidence)
    predictions["confident"] = calibration.confident(confidence)
    evaluation.metrics["calibration"] = calibration.block(
        confidence, predictions["top1_error_m"].to_numpy())
    evaluation.metrics["calibration"]["fitted_view_ids"] = sorted(views["query_id"])
