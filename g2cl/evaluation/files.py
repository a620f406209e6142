"""What an evaluation writes and reads back: its tables, metrics.json, results.gpkg and plots."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import pandas as pd
import pyogrio

from geotiles.errors import InputError
from geotiles.outputs import check_destination, staged_folder

from ..search.calibration import CALIBRATION_FILE, write_calibration
from ..search.metrics import recall_at_k
from .flights import FLIGHTS_FILE
from .plots import plot_error_cdf, plot_error_map, plot_recall_curve
from .results import results_layers, write_results_gpkg
from .summary import REFINE_K, Evaluation, summarise
from .tables import write_csv, write_json

METRICS_FILE = "metrics.json"
RESULTS_FILE = "results.gpkg"
PLOT_FILES = ("errors_map.png", "error_cdf.png", "recall_at_k.png")
_ID_COLUMNS = {"query_id": str, "tile_id": str, "location_id": str}


def check_output(out_dir: str | os.PathLike, overwrite: bool,
                 inputs: Iterable[str | os.PathLike] = ()) -> Path:
    """The output directory after the ownership rules (:mod:`geotiles.outputs`); makes nothing:
    the evaluation is built in a staging folder and appears whole, or not at all."""
    return check_destination(out_dir, inputs, overwrite=overwrite, command="g2cl evaluate")


def write_evaluation(evaluation: Evaluation, out_dir: str | os.PathLike, context: dict,
                     image_path: Callable[[str], Path] | None = None) -> dict:
    """Write every output into ``out_dir``; returns the metrics.json content.

    ``context`` (how the sets were chosen) is added to metrics.json beside the metrics;
    ``image_path`` (``Index.image_path``) finds the tile images drawn under the error map. All files
    are written into a staging folder that replaces ``out_dir`` whole when they are complete
    (the caller has applied the ownership rules with :func:`check_output`).
    """
    from .registered import REGISTERED_FILE, registered_layer

    out_dir = Path(out_dir)
    scale_files = {key: f"rankings_scale_{key}.csv" for key in evaluation.scale_rankings}
    files = {"rankings": "rankings.csv", "queries": "queries.csv", "gallery": "gallery.csv",
             "locations": "locations.csv", "rankings_by_scale": scale_files,
             "results": RESULTS_FILE, "plots": list(PLOT_FILES)}
    if evaluation.registered is not None:
        files["registered"] = REGISTERED_FILE
    if evaluation.flights is not None:
        files["flights"] = FLIGHTS_FILE
    if evaluation.calibration is not None:
        files["calibration"] = CALIBRATION_FILE
    content = {**evaluation.metrics, **context, "files": files}
    gallery_columns = ["tile_id", "location_id", "lon", "lat", "scale", "epoch", "location"]
    predictions = evaluation.predictions
    with staged_folder(out_dir, "g2cl evaluate", overwrite=True) as folder:
        stage = folder.joinpath
        write_csv(evaluation.rankings, stage(files["rankings"]))
        for key, name in scale_files.items():
            write_csv(evaluation.scale_rankings[key], stage(name))
        write_csv(evaluation.queries, stage(files["queries"]))
        write_csv(pd.DataFrame(evaluation.gallery[gallery_columns]), stage(files["gallery"]))
        write_csv(evaluation.locations, stage(files["locations"]))
        if evaluation.registered is not None:
            write_csv(evaluation.registered, stage(files["registered"]))
        if evaluation.flights is not None:
            write_csv(evaluation.flights, stage(files["flights"]))
        if evaluation.calibration is not None:
            write_calibration(evaluation.calibration, stage(CALIBRATION_FILE))
        results = stage(RESULTS_FILE)
        write_results_gpkg(results_layers(predictions, evaluation.gallery), results)
        if evaluation.registered is not None:
            pyogrio.write_dataframe(registered_layer(evaluation.registered), results,
                                    layer="registered", driver="GPKG")
        error_map, error_cdf, recall_plot = PLOT_FILES
        plot_error_map(stage(error_map), predictions, evaluation.gallery, image_path)
        plot_error_cdf(stage(error_cdf), {
            "top-1 image centre": predictions["top1_error_m"].to_numpy(),
            f"refined (top-{evaluation.metrics['conventions']['refine_k']})":
                predictions["error_m"].to_numpy(),
        })
        plot_recall_curve(stage(recall_plot), _recall_curve(evaluation))
        write_json(content, stage(METRICS_FILE))
    return content


def _recall_curve(evaluation: Evaluation) -> dict[int, float]:
    depth = evaluation.metrics["ranking_depth"]
    ranked = evaluation.rankings.sort_values(["query_id", "rank"])
    ranked_locations = ranked["location_id"].to_numpy().reshape(-1, depth)
    query_locations = (evaluation.queries.set_index("query_id")
                       .loc[ranked["query_id"].to_numpy()[::depth], "location_id"].to_numpy())
    return recall_at_k(ranked_locations, query_locations, range(1, depth + 1))


def read_tables(eval_dir: str | os.PathLike) -> dict:
    """The tables of an evaluation directory, ids read as strings."""
    eval_dir = Path(eval_dir)

    def read(name):
        path = eval_dir / name
        if not path.is_file():
            raise InputError(path, "missing from the evaluation directory")
        return pd.read_csv(path, dtype=_ID_COLUMNS, keep_default_na=False,
                           na_values={"altitude_m": [""], "scale": [""], "lon": [""],
                                      "lat": [""], "true_rank": [""]})

    scale_rankings = {
        path.stem.removeprefix("rankings_scale_"): read(path.name)
        for path in sorted(eval_dir.glob("rankings_scale_*.csv"))
    }
    return {"rankings": read("rankings.csv"), "queries": read("queries.csv"),
            "gallery": read("gallery.csv"), "locations": read("locations.csv"),
            "scale_rankings": scale_rankings}


def recompute_metrics(eval_dir: str | os.PathLike, *, refine_k: int = REFINE_K,
                      refine_temperature: float | None = None) -> dict:
    """The metrics of an evaluation directory recomputed from its CSV files alone (and, unless
    given, the refinement temperature that metrics.json records among its conventions)."""
    tables = read_tables(eval_dir)
    if refine_temperature is None:
        written = json.loads((Path(eval_dir) / METRICS_FILE).read_text())
        refine_temperature = written["conventions"].get("refine_temperature")
    return summarise(tables["rankings"], tables["queries"], tables["gallery"],
                     tables["locations"], tables["scale_rankings"], refine_k=refine_k,
                     refine_temperature=refine_temperature)
