"""The dense matcher's correlation gate (``RegisterConfig.min_score``), chosen on views that are
not test views.

    python -m benchmarks.bench_dense_gate [--region naip-xt]

- The views: the region's own UAV views of its train and buffer splits, and more views
  simulated at those locations (``geotiles simulate`` from the region's orthophoto, seed 11,
  2 per altitude, the preset's altitudes, size, field of view and jitter) in a copy of the
  dataset (``benchmarks/_work/track/REGION/gate``, made once). Their locations are never tested.
- Each view is ranked by the region's row-8 model and registered with dense matching on the map
  (k = 5) at the lowest gate tried, then at each higher gate in steps of 0.01, until no
  registered fix is 50 m or more off. A higher gate only removes fits, so a view whose fix rests
  on a peak at or above it keeps that fix; only the views whose fix does not are registered
  again.
- The rule, set before this benchmark with the buffer views alone (2026-12-25: 0.22): the lowest
  two-decimal gate under which no registered non-test fix is 50 m or more off.

Nothing here reads the test split's views or ``../shared/data/holdout``. Results:
``benchmarks/results/dense_gate_REGION.md``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from .measure import machine, publish, stopwatch
from .regions import REGIONS
from .tracking import RESULTS, WORK, log, region_model

SPLITS = ("train", "buffer")
EXTRA_SEED = 11
EXTRA_PER_ALTITUDE = 2
FIRST_GATE = 0.20
FAR_M = 50.0


def gate_dataset(name: str, data: Path) -> Path:
    """A copy of the region's dataset with the extra views (made once)."""
    from geotiles.simulate import SimulateConfig, simulate

    region = REGIONS[name]
    out = WORK / name / "gate"
    if (out / "index.gpkg").is_file():
        return out
    staging = out.with_name("gate.partial")
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(data, staging)
    _, ortho = region.inputs(WORK / name / "inputs")
    extra = staging / "extra_ortho.tif"  # another name: its views get a folder of their own
    extra.symlink_to(Path(ortho).resolve())
    preset = region.preset
    width, height = preset["view_size"]
    config = SimulateConfig(altitudes_m=tuple(preset["altitudes_m"]),
                            views_per_altitude=EXTRA_PER_ALTITUDE, width_px=width,
                            height_px=height, jitter_m=preset.get("jitter_m", 0.0),
                            seed=EXTRA_SEED)
    report = simulate(extra, staging, config, nodata=region.nodata)
    log(f"{name}: {report.views_written} extra views")
    staging.rename(out)
    return out


def ranked(name: str, data: Path):
    """[(split, index, evaluation, north_up)] of the non-test splits, ranked by the row-8 model."""
    from g2cl.deploy.engines import load_engine
    from g2cl.evaluation.evaluate import evaluate_features
    from g2cl.search.map import SearchMap
    from g2cl.search.queries import query_views
    from geotiles.index import read_index

    _, checkpoint = region_model(name)
    engine, index = load_engine(checkpoint, device="cpu"), read_index(data)
    search_map = SearchMap.from_index(engine, index)
    out = []
    for split in SPLITS:
        queries, _ = query_views(index, split)
        features = engine.embed_files([index.image_path(p) for p in queries["image"]],
                                      headings=queries["heading_deg"].to_numpy(), view="uav")
        out.append((split, index, evaluate_features(
            queries, features, search_map.tiles, search_map.embeddings, index.locations,
            temperature=engine.card.temperature, device="cpu"), engine.card.north_up))
    return out


def register(evaluation, index, north_up: bool, gate: float, rows: np.ndarray | None = None):
    """The registered table of ``evaluation``'s queries (``rows`` of them only) at ``gate``."""
    import copy

    from g2cl.evaluation.registered import register_evaluation
    from g2cl.position.settings import RegisterConfig

    subset = copy.copy(evaluation)
    subset.metrics = dict(evaluation.metrics)
    if rows is not None:
        depth = evaluation.metrics["ranking_depth"]
        picks = (rows[:, None] * depth + np.arange(depth)).ravel()
        subset.queries = evaluation.queries.iloc[rows].reset_index(drop=True)
        subset.rankings = evaluation.rankings.iloc[picks].reset_index(drop=True)
        subset.predictions = evaluation.predictions.iloc[rows].reset_index(drop=True)
    config = RegisterConfig(k=5, matcher="dense", against="map", min_score=gate)
    register_evaluation(subset, index, config, north_up=north_up, progress=False)
    return subset.registered


def scan(runs) -> tuple[list[str], float]:
    """The table of each gate tried, and the gate the rule picks."""
    tables = {split: register(evaluation, index, north_up, FIRST_GATE)
              for split, index, evaluation, north_up in runs}
    lines = ["| gate | " + " | ".join(f"{s} views | registered | median m | >= {FAR_M:g} m off"
                                      for s in tables) + " |", "|---|" + "---|" * 4 * len(tables)]
    gate = FIRST_GATE
    while True:
        cells, far = [], 0
        for table in tables.values():
            fixed = table["registered"].to_numpy(bool)
            errors = table["error_m"].to_numpy(np.float64)[fixed]
            far += int((errors >= FAR_M).sum())
            cells.append(f"{len(table)} | {fixed.mean():.1%} | {np.median(errors):.2f} | "
                         f"{int((errors >= FAR_M).sum())}")
        lines.append(f"| {gate:.2f} | " + " | ".join(cells) + " |")
        if far == 0 or gate >= 0.5:
            return lines, gate
        gate = round(gate + 0.01, 2)
        for split, index, evaluation, north_up in runs:
            table = tables[split]
            weak = np.flatnonzero(table["registered"].to_numpy(bool)
                                  & (table["inlier_share"].to_numpy(np.float64) < gate))
            if len(weak):
                again = register(evaluation, index, north_up, gate, weak)
                again.index = table.index[weak]
                table.loc[again.index, again.columns] = again


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", default="naip-xt", choices=sorted(REGIONS))
    args = parser.parse_args(argv)
    data, _ = region_model(args.region)
    with stopwatch() as run:
        runs = ranked(args.region, gate_dataset(args.region, data))
        lines, gate = scan(runs)
    publish(RESULTS / f"dense_gate_{args.region}.md", [
        f"# The dense correlation gate: {args.region}", "",
        f"Command: `python -m benchmarks.bench_dense_gate --region {args.region}`; "
        f"{machine().header()}; {run.wall_s / 60:.0f} min.", "",
        f"Views of the {' and '.join(SPLITS)} splits: the region's own and {EXTRA_PER_ALTITUDE} more "
        f"per location and altitude (seed {EXTRA_SEED}); ranked by the row-8 model, registered "
        f"with dense matching on the map, k = 5. `inlier_share` of a dense fix is its peak.", "",
        *lines, "",
        f"The rule (the lowest two-decimal gate with no registered fix {FAR_M:g} m or more off) "
        f"picks **{gate:.2f}**."])
    return 0


if __name__ == "__main__":
    sys.exit(main())
