"""Calibrated confidence in every evaluation: the curves of :mod:`g2cl.search.calibration`
fitted on views the model was **not** tested on, the UAV views of the region's buffer split (its
locations are neither trained on nor tested), else of its training split. The test views never
enter the fit (:func:`calibration_split`).

The report, per evaluation: the reliability table (predicted against observed share, in bins of
predicted probability) for 5 m and 20 m, the expected calibration error (the bin-weighted mean
gap between predicted and observed), the share of confident fixes and how many of them are more
than 20 m off; a cross-validation of the rule on the fitted views alone
(``fitted_cross_validation``: what a user without test views can read of it); the fitted curves
go to ``calibration.json``, which ``g2cl localise`` and ``g2cl track`` take (``--calibration``)
to tell a fix from "none".
"""

from __future__ import annotations

from collections.abc import Collection
from typing import TYPE_CHECKING

import numpy as np

from ..search.calibration import Calibration, cross_validate

if TYPE_CHECKING:
    from geotiles.index import Index

    from ..model.card import Selection
    from ..model.protocols import Embedder
    from ..search.map import SearchMap
    from .summary import Evaluation


def calibration_split(splits: Collection[str], query_split: str | None) -> str | None:
    """The split whose views the calibration is fitted on: 'buffer' where the index has one,
    else 'train'; never the query split (None: no split to fit on)."""
    for name in ("buffer", "train"):
        if name in splits and name != query_split:
            return name
    return None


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
                                  f"the UAV views of split {split!r}",
                                  engine.card.checkpoint_sha256)
    predictions = evaluation.predictions
    confidence = predictions["confidence"].to_numpy()
    for name, values in calibration.columns(confidence).items():
        predictions[name] = values
    evaluation.calibration = calibration
    evaluation.metrics["calibration"] = calibration.block(
        confidence, predictions["top1_error_m"].to_numpy())
    evaluation.metrics["calibration"]["fitted_view_ids"] = sorted(views["query_id"])
    evaluation.metrics["calibration"]["fitted_cross_validation"] = cross_validate(
        fitted["confidence"].to_numpy(), errors)
