"""RUN/report.md: what a pipeline run did and what it measured, for a person to read.

The raw numbers stay in RUN/eval/metrics.json; the report has the tables of the ones that
matter, the settings, and the plots.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from geotiles.outputs import write_text_atomic

from ..search.positions import within
from .run import Run

RETRIEVAL_COLUMNS = (("Recall@1", "recall@1"), ("Recall@5", "recall@5"),
                     ("Recall@10", "recall@10"), ("AP", "ap"), ("SDM@1", "sdm@1"),
                     ("SDM@3", "sdm@3"), ("SDM@5", "sdm@5"), ("SDM@10", "sdm@10"))
ERROR_COLUMNS = (("median", "median_m"), ("p90", "p90_m"), ("mean", "mean_m"))
WITHIN_COLUMNS = (5, 10, 20)
# The estimate a run recommends: the best tile's centre, `g2cl localise`'s default (refine_k 1),
# which our evaluations found no worse than the similarity-weighted mean of the top 5.
RECOMMENDED = "top1"
PLOT_CAPTIONS = {
    "errors_map.png": "True positions and top-1 estimates over the satellite tiles",
    "error_cdf.png": "Share of queries within x metres, per estimate",
    "recall_at_k.png": "Recall@K",
}


def _share(value) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def _retrieval_row(name: str, metrics: dict) -> str:
    cells = [_share(metrics.get(key)) for _, key in RETRIEVAL_COLUMNS]
    return f"| {name} | {metrics['queries']} | " + " | ".join(cells) + " |"


def _error_row(name: str, summary: dict) -> str:
    cells = [f"{summary[key]:.1f}" for _, key in ERROR_COLUMNS]
    cells += [_share(summary.get(f"within_{m}m")) for m in WITHIN_COLUMNS]
    return f"| {name} | " + " | ".join(cells) + " |"


def _estimate_name(key: str) -> str:
    if key == "top1":
        return "top-1 tile centre"
    return f"similarity-weighted mean of the top-{key.removeprefix('refined_top')} centres"


def _flat(settings: dict, prefix: str = "") -> list[tuple[str, str]]:
    """(dotted name, value) of every setting, nested dictionaries spelled out."""
    rows = []
    for key, value in settings.items():
        if isinstance(value, dict):
            rows += _flat(value, f"{prefix}{key}.")
        elif isinstance(value, (list, tuple)):
            rows.append((f"{prefix}{key}", ", ".join(map(str, value)) or "-"))
        elif isinstance(value, float):
            rows.append((f"{prefix}{key}", f"{value:.6g}"))
        else:
            rows.append((f"{prefix}{key}", "-" if value is None else str(value)))
    return rows


def _facts(facts: dict) -> str:
    return "; ".join(f"{name} {value}" for name, value in _flat(facts)) or "-"


def metrics_tables(metrics: dict) -> list[str]:
    """Markdown of the retrieval and localisation metrics that matter, overall and per altitude
    and gallery scale; the recommended estimate first."""
    gallery = metrics.get("gallery", {})
    lines = [f"{metrics['queries']} queries ({metrics.get('query_note', 'UAV views')}) against "
             f"{metrics['gallery_images']} satellite images"
             + (f" of {gallery['locations']} locations, {gallery['distractor_locations']} of them "
                "distractors" if "locations" in gallery else "") + ".", "",
             "### Retrieval", "",
             "| subset | queries | " + " | ".join(name for name, _ in RETRIEVAL_COLUMNS) + " |",
             "|---|" + "---|" * (len(RETRIEVAL_COLUMNS) + 1),
             _retrieval_row("all", metrics)]
    lines += [_retrieval_row(f"altitude {key} m" if key != "unknown" else "altitude unknown", part)
              for key, part in metrics.get("by_altitude", {}).items()]
    lines += [_retrieval_row(f"gallery scale {key} only", part)
              for key, part in metrics.get("by_scale", {}).items()]
    localisation = metrics["localisation"]
    estimates = sorted(localisation, key=lambda key: key != RECOMMENDED)
    lines += ["", "SDM@K as DenseUAV computes it (s = 5000, degrees); AP is University-1652's.", "",
              "### Localisation error (metres, haversine)", "",
              "| estimate | " + " | ".join(name for name, _ in ERROR_COLUMNS) + " | "
              + " | ".join(f"within {m} m" for m in WITHIN_COLUMNS) + " |",
              "|---|" + "---|" * (len(ERROR_COLUMNS) + len(WITHIN_COLUMNS))]
    lines += [_error_row(_estimate_name(key) + (" (recommended)" if key == RECOMMENDED else ""),
                         localisation[key]) for key in estimates]
    by_altitude = metrics.get("by_altitude", {})
    if len(by_altitude) > 1:
        lines += [_error_row(f"{_estimate_name(RECOMMENDED)}, altitude {key} m",
                             part["localisation"][RECOMMENDED]) for key, part in by_altitude.items()]
    return lines


def write_report(out: Path, run: Run, metrics: dict, title: str, photos: pd.DataFrame | None = None) -> None:
    """RUN/report.md: the metrics as tables, the plots, the settings and the steps."""
    lines = [f"# {title}", "", "## Retrieval and localisation", "", *metrics_tables(metrics), "",
             "Every number, per altitude and scale, with the conventions: `eval/metrics.json`.", ""]
    plots = metrics.get("files", {}).get("plots", [])
    if plots:
        lines += ["## Plots", ""]
        for plot in plots:
            caption = PLOT_CAPTIONS.get(plot, plot)
            lines += [f"![{caption}](eval/{plot})", "", f"*{caption}* (`eval/{plot}`)", ""]
    lines += ["## Settings", "", "| setting | value |", "|---|---|"]
    lines += [f"| {name} | {value} |" for name, value in _flat(run.state["settings"])]
    lines += ["", "## Steps", "", "| step | facts |", "|---|---|"]
    lines += [f"| {step} | {_facts(facts)} |" for step, facts in run.state["done"].items()]
    lines.append("")
    if photos is not None:
        errors = photos["error_m"]
        lines += ["## Real photos (EXIF GPS as truth)", "",
                  f"{len(photos)} photos: median error {errors.median():.1f} m, mean {errors.mean():.1f} m, "
                  f"within 10 m: {within(errors, 10):.0%}.", "",
                  "| photo | error (m) | confidence |", "|---|---|---|"]
        lines += [f"| {Path(r.image).name} | {r.error_m:.1f} | {r.confidence:.2f} |" for r in photos.itertuples()]
        lines.append("")
    write_text_atomic(out / "report.md", "\n".join(lines))


def add_flights_report(report: Path, block: dict) -> None:
    """Append the flights' errors per flight and estimate, and pooled, to report.md."""
    def metres(value):
        return "-" if value is None else f"{value:.1f}"

    lines = ["", f"## Flights over the test split ({block['flights']} lawnmower survey(s), "
             f"{block['frames']} frames, g2cl.position.track)", "",
             f"Metres from the simulator's true position; {block['stage']}, no start prior, "
             f"{block['rejected']} raw fixes rejected (`eval-flights/flights.csv`, one row per frame).",
             "", "| flight | estimate | median | max | within 5 m | within 10 m | within 20 m | "
             "worst after the 5th frame | time to the first within 10 m (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    rows = [*block["sequences"].items(), ("all flights", block["all"])]
    for flight, by_estimate in rows:
        for name, m in by_estimate.items():
            lines.append(f"| {flight} | {name} | {m['median_m']:.1f} | {m['max_m']:.1f} | "
                         f"{m['within_5m']:.1%} | {m['within_10m']:.1%} | {m['within_20m']:.1%} | "
                         f"{metres(m['worst_after_5_m'])} | {metres(m['time_to_10m_s'])} |")
    if block["left_out"]:
        lines += ["", "Left out (frames outside the test split): " + ", ".join(block["left_out"])]
    lines.append("")
    write_text_atomic(report, report.read_text().rstrip("\n") + "\n" + "\n".join(lines))


def add_registration_report(report: Path, metrics: dict | None, photos: pd.DataFrame | None) -> None:
    """Append the retrieval and registered estimates side by side to report.md."""
    lines = ["", "## Registration against the retrieved tiles (g2cl.position.register, SIFT, top 5)", ""]
    if metrics is not None:
        block = metrics["registered"]
        retrieval, fixed = block["retrieval_top1_localisation"], block["localisation"]
        lines += [f"Test views, {block['registration_rate']:.1%} registered; the others keep the "
                  "retrieval top-1 tile centre (`eval-registered/registered.csv`, column `source`).", "",
                  "| | retrieval (top-1 tile centre) | registered, else top-1 |", "|---|---|---|"]
        lines += [f"| {name} | {retrieval[key]:.2f} m | {fixed[key]:.2f} m |"
                  for name, key in (("median", "median_m"), ("p90", "p90_m"), ("mean", "mean_m"))]
        lines += [f"| within {m} m | {retrieval[f'within_{m}m']:.1%} | {fixed[f'within_{m}m']:.1%} |"
                  for m in (1, 2, 5, 10)]
        lines += [f"| Recall@{k} | {metrics[f'recall@{k}']:.1%} | {block[f'reranked_recall@{k}']:.1%} "
                  "(re-ranked) |" for k in (1, 5)]
        lines.append("")
    if photos is not None and "fix_error_m" in photos:
        lines += ["Real photos (metres from the EXIF GPS position):", "",
                  "| photo | retrieval estimate | fix | stage |",
                  "|---|---|---|---|"]
        lines += [f"| {Path(r.image).name} | {r.error_m:.1f} | "
                  f"{'no fix' if r.stage == 'none' else f'{r.fix_error_m:.1f}'} | {r.stage} |"
                  for r in photos.itertuples()]
        lines.append("")
    write_text_atomic(report, report.read_text().rstrip("\n") + "\n" + "\n".join(lines))
