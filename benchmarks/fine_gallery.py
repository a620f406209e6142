"""How close the pushed model places the UAV when the satellite gallery is cut finer.

    python -m benchmarks.fine_gallery --region banepa-xp [--spacing 5]

The training grid puts a location every 20 m, so a correct top-1 tile is up to half a grid step
(plus the view's own offset) from the truth. Localisation does not need the training grid: the
region's satellite raster is cut again with locations every SPACING m (same tile sizes and
scales) into WORK/REGION/fine-SPACINGm, and the queries of the ablation's test split (UAV views
with their true positions) are localised against it with the pushed run's last checkpoint
(``python -m benchmarks.ablation --region REGION --push`` first). The estimate is the top-1 tile centre or the
softmax-weighted mean of the top-k centres (``g2cl localise --refine-k``). The 20 m gallery is
measured in the same run, the same way, as the baseline. Written to
``benchmarks/results/fine_gallery_REGION.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

import numpy as np

from g2cl.model.devices import resolve_device

from .ablation import add_run_options, prepare_region
from .measure import stopwatch
from .regions import REGIONS

REFINE_KS = (1, 3, 5)


def fine_gallery(region, work: Path, spacing: float, progress: bool) -> Path:
    """The region's satellite rasters cut with locations every ``spacing`` m (made once)."""
    from g2cl.pipeline import PRESETS
    from geotiles.cut import CutOptions, cut

    preset = dataclasses.replace(PRESETS["default"], **region.preset)
    out = work / region.name / f"fine-{spacing:g}m"
    if not (out / "index.gpkg").is_file():
        rasters, _ = region.inputs(work / region.name / "inputs")
        options = CutOptions(scales=preset.scales, spacing_m=spacing, size_m=preset.size_m,
                             tile_px=preset.tile_px, nodata=region.nodata,
                             max_invalid=preset.max_invalid)
        cut(rasters, out, options, overwrite=True, progress=progress)
    return out


def main(argv=None) -> int:
    from g2cl.deploy.engines import load_engine
    from g2cl.position.localise import localise_features
    from g2cl.search.map import SearchMap
    from g2cl.search.positions import error_summary, position_errors
    from g2cl.search.queries import query_views
    from geotiles.errors import InputError
    from geotiles.index import read_index

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", required=True, choices=sorted(REGIONS))
    parser.add_argument("--spacing", type=float, default=5.0, help="fine gallery spacing, m")
    add_run_options(parser)
    args = parser.parse_args(argv)
    region = REGIONS[args.region]
    work = Path(args.work).resolve()
    progress = not args.quiet and sys.stderr.isatty()
    device = resolve_device(args.device)

    checkpoint = work / region.name / "runs" / "push" / "seed0" / "train" / "last.pt"
    if not checkpoint.is_file():
        raise InputError(checkpoint, "missing: run `python -m benchmarks.ablation --region "
                                     f"{region.name} --push` first")
    engine = load_engine(checkpoint, device=device)
    data = prepare_region(region, work, progress)
    index = read_index(data)
    queries, _ = query_views(index)
    truth = queries[["lon", "lat"]].to_numpy(np.float64)
    query_features = engine.embed_files([index.image_path(p) for p in queries["image"]],
                                        headings=queries["heading_deg"].to_numpy(), view="uav",
                                        progress=progress)

    lines = [f"# Localisation against a finer gallery on `{region.name}`", "",
             f"Model: `{checkpoint.relative_to(work)}` (the pushed recipe). Queries: the "
             f"{len(queries)} UAV views of the ablation's test locations, true positions known "
             "(up to 5 m off their grid point).", "",
             f"Command: `python -m benchmarks.fine_gallery --region {region.name} "
             f"--spacing {args.spacing:g}`", "",
             "| gallery | tiles | estimate | median m | p90 m | <5 m | <10 m |",
             "|---|---|---|---|---|---|---|"]
    for name, gallery_index in (("training grid, 20 m", index),
                                (f"fine, {args.spacing:g} m",
                                 read_index(fine_gallery(region, work, args.spacing, progress)))):
        with stopwatch() as clock:
            search_map = SearchMap.from_index(engine, gallery_index, progress=progress)
            gallery = search_map.tiles
            for k in REFINE_KS:
                table = localise_features(query_features, search_map.embeddings, gallery,
                                          temperature=engine.card.temperature, refine_k=k,
                                          device=device)
                summary = error_summary(position_errors(table[["lon", "lat"]].to_numpy(np.float64),
                                                        truth))
                estimate = "top-1 centre" if k == 1 else f"top-{k} weighted"
                lines.append(f"| {name} | {len(gallery)} | {estimate} | {summary['median_m']:.2f} | "
                             f"{summary['p90_m']:.2f} | {summary['within_5m']:.1%} | "
                             f"{summary['within_10m']:.1%} |")
                print(lines[-1], file=sys.stderr, flush=True)
        print(f"[fine_gallery] {name}: {clock.wall_s:.0f} s", file=sys.stderr)
    lines.append("")
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    target = results / f"fine_gallery_{region.name}.md"
    temporary = target.with_name(target.name + ".partial")
    temporary.write_text("\n".join(lines))
    os.replace(temporary, target)
    print(target)
    return 0


if __name__ == "__main__":
    from g2cl.pipeline.cli import exit_cleanly

    exit_cleanly(main)
