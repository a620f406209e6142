"""`geotiles degrade` block by block against the whole raster at once, and the error map's cost.

    python -m benchmarks.bench_degrade [--ortho ../shared/data/oam/banepa_13cm.tif]

1. The satellite version of the orthophoto (the benchmarks' banepa-xp settings), each in its own
   process: blocks of 256 output pixels (the default) and one block holding the whole raster
   (what the former in-file version of benchmarks/regions.py did). Seconds, peak RSS and the
   peak of numpy's arrays (tracemalloc), and the ratios.
2. `g2cl.evaluation.plots.plot_error_map` for 300 queries over the tiles of a `geotiles cut` of that
   raster (62 m tiles of 128 px, 20 m spacing): with the tile imagery and with outlines only.
Writes benchmarks/results/degrade.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from .measure import machine, peak_rss_mb, ratio, stopwatch
from .regions import REGIONS, REPO, SATELLITE_SHIFT_M, SHARED_DATA

HERE = Path(__file__).resolve().parent
WORK = HERE / "_work" / "degrade"
DEFAULT_ORTHO = SHARED_DATA / REGIONS["banepa-xp"].ortho


def run_degrade(ortho: str, out: str, block_px: int) -> dict:
    """In this process: one degrade, its seconds and memory peaks."""
    import tracemalloc

    from geotiles.degrade import DegradeSettings, degrade

    settings = DegradeSettings(shift_m=SATELLITE_SHIFT_M, block_px=block_px)
    tracemalloc.start()
    with stopwatch() as timing:
        report = degrade(ortho, out, settings, nodata=0.0, overwrite=True)
    arrays = tracemalloc.get_traced_memory()[1]
    return {"block_px": block_px, "seconds": timing.wall_s, "arrays_mb": arrays / 2**20,
            "rss_mb": peak_rss_mb(),
            "size": f"{report.width} x {report.height}"}


def in_process(ortho: Path, out: Path, block_px: int) -> dict:
    # A fresh process per run, so each peak RSS is its own; `python -c` finds the benchmarks
    # package in its working folder, the repository.
    code = (f"import json; from benchmarks.bench_degrade import run_degrade; "
            f"print(json.dumps(run_degrade({str(ortho.resolve())!r}, {str(out.resolve())!r}, {block_px})))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                            cwd=REPO)
    return json.loads(result.stdout.strip().splitlines()[-1])


def error_map_seconds(satellite: Path) -> dict:
    import numpy as np
    import pandas as pd

    from g2cl.evaluation.plots import plot_error_map
    from geotiles.cut import CutOptions, cut
    from geotiles.geodesy import haversine_m
    from geotiles.index import read_index

    data = WORK / "tiles"
    if not data.is_dir():
        cut([satellite], data, CutOptions(size_m=62, tile_px=128, spacing_m=20, nodata=0))
    index = read_index(data)
    locations = index.locations
    rng = np.random.default_rng(0)
    truth = locations.iloc[rng.choice(len(locations), 300, replace=False)]
    # 70 % right, the rest anywhere: errors from metres to hundreds of metres
    found = np.where(rng.random(300) < 0.7, truth.index, rng.choice(locations.index, 300))
    estimate = locations.loc[found]
    predictions = pd.DataFrame({
        "true_lon": truth["lon"].to_numpy(), "true_lat": truth["lat"].to_numpy(),
        "top1_lon": estimate["lon"].to_numpy(), "top1_lat": estimate["lat"].to_numpy()})
    predictions["top1_error_m"] = haversine_m(*predictions.to_numpy().T)
    gallery = index.satellite()
    plot_error_map(WORK / "warm.png", predictions, gallery)  # matplotlib's import, once
    times = {}
    for name, image_path in (("imagery", index.image_path), ("outlines", None)):
        with stopwatch() as timing:
            plot_error_map(WORK / f"errors_map_{name}.png", predictions, gallery, image_path)
        times[name] = timing.wall_s
    return {**times, "tiles": len(gallery), "queries": len(predictions)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ortho", type=Path, default=DEFAULT_ORTHO)
    args = parser.parse_args(argv)
    WORK.mkdir(parents=True, exist_ok=True)
    satellite = WORK / "satellite.tif"
    blocks = in_process(args.ortho, satellite, 256)
    whole = in_process(args.ortho, WORK / "whole.tif", 1 << 20)
    plots = error_map_seconds(satellite)
    lines = [
        "# geotiles degrade: blocks against the whole raster; the error map",
        "",
        f"`python -m benchmarks.bench_degrade --ortho {args.ortho.name}` on {machine().header()} "
        "(timings are noisy when other jobs share the cores; the memory figures are not).",
        "",
        f"Satellite version of {args.ortho.name} (banepa-xp settings, output {blocks['size']} px):",
        "",
        "| run | seconds | peak RSS (MB) | peak of numpy arrays (MB) |",
        "|---|---|---|---|",
        *(f"| {name} | {r['seconds']:.1f} | {r['rss_mb']:.0f} | {r['arrays_mb']:.1f} |"
          for name, r in (("blocks of 256 px", blocks), ("one block, the whole raster", whole))),
        "",
        f"Whole / blocks: seconds {ratio(whole['seconds'], blocks['seconds']):.2f}, peak RSS "
        f"{ratio(whole['rss_mb'], blocks['rss_mb']):.2f}, arrays "
        f"{ratio(whole['arrays_mb'], blocks['arrays_mb']):.1f}.",
        "",
        f"Error map, {plots['queries']} queries, gallery of {plots['tiles']} tiles (matplotlib "
        f"imported before): with imagery {plots['imagery']:.2f} s, outlines only "
        f"{plots['outlines']:.2f} s (imagery / outlines {ratio(plots['imagery'], plots['outlines']):.2f}).",
        "",
    ]
    text = "\n".join(lines)
    (HERE / "results" / "degrade.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
