"""RUN/report.md: what a pipeline run did and what it measured, for a person to read.

The raw numbers stay in RUN/eval/metrics.json; the report has the tables of the ones that
matter, the settings, and the plots.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from geotiles.outputs import write_text_atomic

from .run import Run


def write_report(out: Path, run: Run, metrics: dict, title: str, photos: pd.DataFrame | None = None) -> None:
    settings = run.state["settings"]
    done = run.state["done"]
    lines = [
        f"# {title}", "",
        "Settings: `" + json.dumps(settings) + "`", "",
        "| step | facts |", "|---|---|",
    ]
    lines += [f"| {step} | {json.dumps(facts)} |" for step, facts in done.items()]
    lines += ["", "## Retrieval and localisation (query = UAV views of the test split)", "",
              "```json", json.dumps({k: v for k, v in metrics.items() if k != "files"}, indent=2), "```", "",
              "Plots: " + ", ".join(f"![{p}](eval/{p})" for p in metrics.get("files", {}).get("plots", [])),
              ""]
    if photos is not None:
        errors = photos["error_m"]
        lines += ["## Real photos (EXIF GPS as truth)", "",
                  f"{len(photos)} photos: median error {errors.median():.1f} m, mean {errors.mean():.1f} m, "
                  f"within 10 m: {(errors < 10).mean():.0%}.", "",
                  "| photo | error (m) | confidence |", "|---|---|---|"]
        lines += [f"| {Path(r.image).name} | {r.error_m:.1f} | {r.confidence:.2f} |" for r in photos.itertuples()]
        lines.append("")
    write_text_atomic(out / "report.md", "\n".join(lines))


def add_flights_report(report: Path, block: dict) -> None:
    """Append the flights' errors per flight and estimate, and pooled, to report.md."""
    def metres(value):
        return "-" if value is None else f"{value:.1f}"

    lines = ["", f"## Flights over the test split ({block['flights']} lawnmower survey(s), "
             f"{block['frames']} frames, g2cl.track)", "",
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
    lines = ["", "## Registration against the retrieved tiles (g2cl.register, SIFT, top 5)", ""]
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
                  "| photo | retrieval estimate | registered, else retrieval | source |",
                  "|---|---|---|---|"]
        lines += [f"| {Path(r.image).name} | {r.error_m:.1f} | {r.fix_error_m:.1f} | {r.fix_source} |"
                  for r in photos.itertuples()]
        lines.append("")
    write_text_atomic(report, report.read_text().rstrip("\n") + "\n" + "\n".join(lines))
