"""`g2cl evaluate`: retrieval and localisation metrics of a model on a dataset index."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from . import model_options as opts

MAX_DEPTH = 10_000  # rankings.csv has a row per query and rank


@click.command(cls=options.Command,
               short_help="Recall@K, AP, SDM@K and localisation error of a model.")
@opts.model_index_options
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for metrics.json, rankings.csv, results.gpkg and plots.")
@click.option("--gallery", "gallery_dir", type=click.Path(path_type=Path), default=None,
              help="A gallery of this model and index (g2cl gallery build): only the "
                   "queries are embedded.")
@opts.tiles_options
@click.option("--query-split", default="test", show_default=True,
              help="Split whose UAV views are the queries (all views when the index has none).")
@click.option("--depth", type=click.IntRange(10, MAX_DEPTH), default=100, show_default=True,
              help="Ranks kept per query in rankings.csv.")
@opts.refine_k_option
@opts.register_options
@opts.run_options
def evaluate(model: Path, index_dir: Path, out_dir: Path, gallery_dir: Path | None,
             engine: str | None, setting: int | None, gallery_splits: tuple[str, ...],
             query_split: str, depth: int, refine_k: int, register: bool, matcher: str, k: int, against: str,
             image_size: int | None, batch_size: int, device: str, overwrite: bool,
             quiet: bool) -> None:
    """Rank every query UAV view of --index against all its satellite tiles and score it.

    Writes OUT/metrics.json (with per-altitude and per-scale breakdowns), OUT/rankings.csv
    (top --depth of every query) and the tables needed to recompute every metric from it,
    OUT/results.gpkg (queries, predictions, errors, gallery) and PNG plots. With --register,
    also OUT/registered.csv, a `registered` block in metrics.json and a `registered` layer.

    Simulated flights of --index (`geotiles fly`) are not single-view queries: those whose
    frames all lie in --query-split are tracked as `g2cl track` does by default (no start
    prior, retrieval only, the training temperature) on the same embeddings, into
    OUT/flights.csv and a `flights` block (raw, filtered and smoothed errors per flight).
    """
    from ..evaluation.files import check_output

    if gallery_dir is not None and (setting is not None or gallery_splits):
        raise click.UsageError("a gallery's tiles were chosen when it was built: --setting and "
                               "--gallery-split go without --gallery")
    registration = opts.register_config(register, matcher, k, against)
    check_output(out_dir, overwrite, inputs=[index_dir, model])  # before minutes of embedding
    metrics = _run(model, index_dir, out_dir, gallery_dir, engine, setting, gallery_splits,
                   query_split, depth, refine_k, registration, image_size, batch_size, device,
                   overwrite, quiet)
    if not quiet:
        for line in _summary(metrics, out_dir):
            click.echo(line)


def _run(model, index_dir, out_dir, gallery_dir, engine, setting, gallery_splits, query_split,
         depth, refine_k, registration, image_size, batch_size, device, overwrite, quiet):
    from geotiles.index import read_index

    from ..evaluation.evaluate import evaluate as run_evaluation
    from ..search.gallery import read_gallery

    index = read_index(index_dir)
    gallery = None
    if gallery_dir is not None:
        gallery = read_gallery(gallery_dir)
        gallery.check_index(index)
        image_size = gallery.card.image_size
    model = opts.open_engine(model, engine, device, image_size)
    return run_evaluation(
        model, index, out_dir, gallery=gallery,
        selection=None if gallery is not None else opts.selection_of(model.card, setting),
        gallery_splits=gallery_splits, query_split=query_split, depth=depth, refine_k=refine_k,
        batch_size=batch_size, overwrite=overwrite, progress=options.show_progress(quiet),
        register=registration)


def _summary(metrics: dict, out_dir: Path) -> list[str]:
    top1 = metrics["localisation"]["top1"]
    refined = metrics["localisation"][f"refined_top{metrics['conventions']['refine_k']}"]
    lines = [f"{metrics['queries']} queries, {metrics['gallery_images']} gallery images: "
             f"R@1 {metrics['recall@1']:.4f}  AP {metrics['ap']:.4f}  SDM@1 {metrics['sdm@1']:.4f}; "
             f"median error top-1 {top1['median_m']:.1f} m, refined {refined['median_m']:.1f} m "
             f"-> {out_dir}"]
    if "registered" in metrics:
        block = metrics["registered"]
        lines.append(f"registered {block['registration_rate']:.1%} of the queries against their "
                     f"top {block['k']}: median error {block['localisation']['median_m']:.2f} m "
                     f"(unregistered ones keep the retrieval top-1), re-ranked R@1 "
                     f"{block['reranked_recall@1']:.4f}")
    if "flights" in metrics:
        block = metrics["flights"]
        pooled = {name: block["all"][name] for name in ("raw", "filtered", "smoothed")}
        worst = pooled["smoothed"]["worst_after_5_m"]
        lines.append(
            f"{block['flights']} flight(s), {block['frames']} frames tracked "
            f"({len(block['left_out'])} leaving the query split left out): within 10 m "
            + ", ".join(f"{name} {m['within_10m']:.1%}" for name, m in pooled.items())
            + f"; smoothed median {pooled['smoothed']['median_m']:.1f} m, worst after the 5th "
              f"frame {'-' if worst is None else f'{worst:.1f} m'}")
    return lines
