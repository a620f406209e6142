"""Registration after retrieval: metres below the grid, and Recall@1 re-ranked by geometry.

    python -m benchmarks.bench_register --region banepa-xp     # cross-platform (1.44 m shifted map)
    python -m benchmarks.bench_register --region banepa-ss     # same source: views and tiles
                                                               # from the 13 cm orthophoto
    python -m benchmarks.bench_register --region brighton      # the 18 real DJI photos

Each region (any of ``benchmarks/regions.py``) is prepared with the region pipeline's own steps
and a model is trained once with the ablation's row-8 budget (L_P + L_G, seed 0, the last
checkpoint; ``benchmarks/ablation.py`` reuses the same run directories), so registration is
measured behind a cheap but reasonable retrieval. Then, in one run, the baseline (retrieval: the
top-1 tile centre) and registration against the top ``--k`` tiles are measured on the same
queries (a region's real photos where it has them, else the simulated views of its test split):
the error against the truth, against the map's own frame where the map is shifted by design
(banepa-xp's satellite version, ``regions.satellite_version``, or a look's), Recall@1/5 before
and after re-ranking and milliseconds per query per stage. Written to
``benchmarks/results/register_REGION.md``.

Nothing here reads ``../shared/data/holdout``. The registration settings are
``g2cl.position.register.RegisterConfig``'s defaults, set before any of these runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from g2cl.model.devices import resolve_device
from geotiles.outputs import write_text_atomic

from .ablation import ABLATION_BUDGET, ROW_BY_NAME, add_run_options, prepare_region, run_config, run_one
from .measure import machine, ratio, stopwatch
from .regions import REGIONS, SHARED_DATA, Region

WITHIN = (1, 2, 5)


def trained_model(region: Region, work: Path, device: str, progress: bool) -> tuple[Path, Path]:
    """(dataset, last checkpoint) of the region's row-8 seed-0 run, trained when missing."""
    data = prepare_region(region, work, progress)
    budget = {**ABLATION_BUDGET, **region.budget}
    out = work / region.name / "runs" / "8" / "seed0"
    config = run_config(data, ROW_BY_NAME["8"], 0, budget, work / region.name / "cache", device)
    run_one(data, out, config, progress)
    return data, out / "train" / "last.pt"


def moved(lon, lat, shift):
    """Positions moved by (east, north) metres, in a transverse Mercator centred on them."""
    from geotiles.geodesy import to_local

    local = to_local(float(np.mean(lon)), float(np.mean(lat)))
    east, north = local.transform(lon, lat)
    return local.transform(np.asarray(east) + shift[0], np.asarray(north) + shift[1],
                           direction="INVERSE")


def error_row(name: str, against: str, errors) -> dict:
    from g2cl.search.positions import error_summary

    return {"estimate": name, "against": against, **error_summary(errors, WITHIN)}


def measure_views(region: Region, work: Path, k: int, device: str, progress: bool) -> dict:
    """Simulated views of the test split: retrieval, then registration, in one run."""
    from g2cl.deploy.engines import load_engine
    from g2cl.evaluation.evaluate import evaluate_features
    from g2cl.evaluation.files import write_evaluation
    from g2cl.evaluation.registered import register_evaluation
    from g2cl.position.settings import RegisterConfig
    from g2cl.search.map import SearchMap
    from g2cl.search.queries import query_views
    from geotiles.geodesy import haversine_m
    from geotiles.index import read_index

    data, checkpoint = trained_model(region, work, device, progress)
    engine = load_engine(checkpoint, device=device)
    index = read_index(data)
    queries, _ = query_views(index)
    search_map = SearchMap.from_index(engine, index, progress=progress)
    gallery = search_map.tiles
    with stopwatch() as embedding:
        query_features = engine.embed_files([index.image_path(p) for p in queries["image"]],
                                            headings=queries["heading_deg"].to_numpy(), view="uav",
                                            progress=progress)
    with stopwatch() as searching:
        evaluation = evaluate_features(queries, query_features, gallery, search_map.embeddings,
                                       index.locations, temperature=engine.card.temperature,
                                       device=device)
    with stopwatch() as registering:
        register_evaluation(evaluation, index, RegisterConfig(k=k), north_up=engine.card.north_up,
                            progress=progress)
    out = work / region.name / f"register-k{k}"
    out.mkdir(parents=True, exist_ok=True)
    write_evaluation(evaluation, out, {"checkpoint": str(checkpoint)})

    table = evaluation.registered
    count = len(table)
    rows = [error_row("retrieval: top-1 tile centre", "truth", table["top1_error_m"]),
            error_row(f"registered (top-{k}), else top-1", "truth", table["error_m"])]
    shift = region.map_shift_m
    if shift is not None:
        lon, lat = moved(table["true_lon"].to_numpy(), table["true_lat"].to_numpy(), shift)
        top1 = gallery.set_index("tile_id").loc[
            evaluation.predictions["top1_tile_id"], ["lon", "lat"]].to_numpy()
        rows += [error_row("retrieval: top-1 tile centre", "map frame",
                           haversine_m(top1[:, 0], top1[:, 1], lon, lat)),
                 error_row(f"registered (top-{k}), else top-1", "map frame",
                           haversine_m(table["lon"], table["lat"], lon, lat))]
    block = evaluation.metrics["registered"]
    stages = {"query embedding (north-up, encoder)": embedding.wall_s / count * 1e3,
              "search and metrics": searching.wall_s / count * 1e3,
              **{f"registration: {name.removeprefix('ms_').replace('_', ' ')} (median)":
                 float(table[name].median()) for name in
                 ("ms_view", "ms_view_features", "ms_tile_features", "ms_match")},
              "registration, whole (mean, tile features cached after first use)":
                  registering.wall_s / count * 1e3}
    return {"region": region, "queries": count, "gallery": len(gallery), "errors": rows,
            "shift": shift, "recall": {
                "retrieval R@1": evaluation.metrics["recall@1"],
                "retrieval R@5": evaluation.metrics["recall@5"],
                "re-ranked R@1": block["reranked_recall@1"],
                "re-ranked R@5": block["reranked_recall@5"],
                "registration rate": block["registration_rate"]},
            "stages_ms": stages,
            "ratio": ratio(registering.wall_s, embedding.wall_s + searching.wall_s),
            "checkpoint": checkpoint, "out": out}


def measure_photos(region: Region, work: Path, k: int, device: str, progress: bool) -> dict:
    """The real photos, localised (top-1 tile centre) and registered in one run."""
    from g2cl.deploy.engines import load_engine
    from g2cl.position.localise import localise
    from g2cl.position.settings import RegisterConfig
    from g2cl.search.map import SearchMap
    from geotiles.geodesy import haversine_m
    from geotiles.index import read_index
    from geotiles.photos import find_photos, read_pose

    data, checkpoint = trained_model(region, work, device, progress)
    engine = load_engine(checkpoint, device=device)
    photos = find_photos(SHARED_DATA / region.photos)

    def localised(register=None):  # the gallery embedded at every call, as `--index` does
        search_map = SearchMap.from_index(engine, read_index(data))
        return localise(engine, search_map, photos, refine_k=1, register=register)[0]

    with stopwatch() as retrieving:
        retrieval = localised()
    with stopwatch() as registering:
        table = localised(RegisterConfig(k=k))
    # Diagnostic, chosen after seeing the photos: DJI_0024-0029's XMP yaw is ~180 deg off their
    # content, which the heading check rightly refuses; without it, what would register?
    unchecked = localised(RegisterConfig(k=k, max_rotation_deg=180.0))
    index = read_index(data)
    gallery = index.satellite()
    poses = [read_pose(p) for p in photos]
    nearest = [float(haversine_m(gallery["lon"], gallery["lat"], q.lon, q.lat).min())
               for q in poses]
    out = work / region.name / f"register-k{k}"
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "photos.csv", index=False)
    count = len(table)
    rows = [error_row("retrieval: top-1 tile centre", "EXIF GPS", retrieval["error_m"]),
            error_row(f"registered (top-{k}), else top-1", "EXIF GPS", table["fix_error_m"]),
            error_row(f"diagnostic: no heading check (top-{k})", "EXIF GPS",
                      unchecked["fix_error_m"])]
    per_photo = pd.DataFrame({"photo": [Path(p).stem for p in table["image"]],
                              "nearest tile centre m": np.round(nearest, 1),
                              "retrieval_m": retrieval["error_m"].round(1),
                              "registered": table["registered"],
                              "fix_m": table["fix_error_m"].round(2),
                              "inliers": table["registered_inliers"],
                              "failure": table["registered_failure"],
                              "no heading check: fix_m": unchecked["fix_error_m"].round(2),
                              "rotation deg": unchecked["registered_heading_correction_deg"].round(1)})
    stages = {"localise, retrieval only (gallery embedding included)":
                  retrieving.wall_s / count * 1e3,
              "localise with registration (gallery embedding included)":
                  registering.wall_s / count * 1e3}
    return {"region": region, "queries": count, "gallery": None, "errors": rows, "shift": None,
            "recall": {"registration rate": float(table["registered"].mean()),
                       "registration rate, no heading check (diagnostic)":
                           float(unchecked["registered"].mean())},
            "stages_ms": stages, "per_photo": per_photo,
            "ratio": ratio(registering, retrieving),
            "checkpoint": checkpoint, "out": out}


def write_markdown(result: dict, k: int, command: str, target: Path) -> Path:
    region = result["region"]
    lines = [f"# Registration on `{region.name}`", "", f"Region: {region.kind}.", "",
             f"Command: `{command}`", "",
             f"Model: the ablation's row-8 budget (`{json.dumps({**ABLATION_BUDGET, **region.budget})}`,"
             " L_P + L_G, seed 0, last checkpoint). Registration: `g2cl.position.register.RegisterConfig()`"
             f" defaults (SIFT, ratio 0.8, mutual, RANSAC similarity, set before these runs), k = {k}.",
             "", f"Queries: {result['queries']}"
             + (f", gallery {result['gallery']} tiles." if result["gallery"] else "."), ""]
    if result["shift"] is not None:
        east, north = result["shift"]
        lines += [f"The map is shifted by design ({east:+.1f} m east, {north:+.1f} m north, "
                  f"{np.hypot(east, north):.2f} m): 'map frame' is the truth moved by that "
                  "offset, the best any registration to this map can do.", ""]
    frame = pd.DataFrame(result["errors"])
    header = ["estimate", "against", "median m", "p90 m"] + [f"within {m} m" for m in WITHIN]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for _, row in frame.iterrows():
        lines.append(f"| {row['estimate']} | {row['against']} | {row['median_m']:.2f} | "
                     f"{row['p90_m']:.2f} | "
                     + " | ".join(f"{100 * row[f'within_{m}m']:.1f}%" for m in WITHIN) + " |")
    lines += ["", "| recall / rate | value |", "|---|---|"]
    lines += [f"| {name} | {100 * value:.1f}% |" for name, value in result["recall"].items()]
    lines += ["", f"Milliseconds per query, one thread, on {machine().header()} (other jobs may "
              "share the cores):", "",
              "| stage | ms per query |", "|---|---|"]
    lines += [f"| {name} | {value:.1f} |" for name, value in result["stages_ms"].items()]
    lines += ["", f"Ratio of registration time to retrieval time in this run: "
              f"{result['ratio']:.2f}.", ""]
    if "per_photo" in result:
        photos = result["per_photo"]
        lines += ["Per photo (metres from the EXIF GPS position):", "",
                  "| " + " | ".join(photos.columns) + " |", "|" + "---|" * len(photos.columns)]
        lines += ["| " + " | ".join(str(v) for v in row) + " |"
                  for row in photos.itertuples(index=False)]
        lines.append("")
    target.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(target, "\n".join(lines))
    return target


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", required=True, choices=sorted(REGIONS))
    parser.add_argument("--k", type=int, default=5, help="tiles registered per query")
    add_run_options(parser, work_help="the ablation's work folder")
    args = parser.parse_args(argv)
    region = REGIONS[args.region]
    work = Path(args.work).resolve()
    device = resolve_device(args.device)
    progress = not args.quiet and sys.stderr.isatty()
    measure = measure_photos if region.photos else measure_views
    result = measure(region, work, args.k, device, progress)
    command = f"python -m benchmarks.bench_register --region {region.name} --k {args.k}"
    target = write_markdown(result, args.k, command,
                            Path(args.results) / f"register_{region.name}.md")
    for row in result["errors"]:
        print(f"{row['estimate']:<36} vs {row['against']:<9} median {row['median_m']:6.2f} m  "
              + "  ".join(f"<{m} m {100 * row[f'within_{m}m']:5.1f}%" for m in WITHIN))
    for name, value in result["recall"].items():
        print(f"{name}: {100 * value:.1f}%")
    print(f"registration / retrieval time: {result['ratio']:.2f} -> {target}")
    return 0


if __name__ == "__main__":
    from g2cl.pipeline.cli import exit_cleanly

    exit_cleanly(main)
