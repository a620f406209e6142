"""`g2cl evaluate`: retrieval and localisation metrics of a checkpoint on a dataset index."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options
from geotiles.limits import MAX_IMAGE_SIZE

device_option = click.option(
    "--device", default="auto", show_default=True,
    help="auto (a GPU when there is one), cpu, cuda or cuda:N.",
)
checkpoint_option = click.option(
    "--checkpoint", required=True, type=click.Path(path_type=Path),
    help="Checkpoint file, or a run directory (its last.pt; best.pt, picked on the test "
         "split's views, must be named).",
)
index_option = click.option(
    "--index", "index_dir", required=True, type=click.Path(path_type=Path),
    help="Dataset directory (or its index.gpkg).",
)
setting_option = click.option(
    "--setting", type=click.IntRange(1, 6), default=None,
    help="DenseUAV Table 1 setting that picks the gallery's satellite tiles "
         "[default: the checkpoint's training setting; every tile when it had none].",
)
gallery_split_option = click.option(
    "--gallery-split", "gallery_splits", multiple=True,
    help="Keep only gallery locations of this split (repeatable) [default: every location].",
)
image_size_option = click.option(
    "--image-size", type=click.IntRange(16, MAX_IMAGE_SIZE), default=None,
    help=f"Square side fed to the encoder, 16 to {MAX_IMAGE_SIZE} [default: the training size].",
)
batch_size_option = click.option(
    "--batch-size", type=click.IntRange(min=1), default=64, show_default=True,
    help="Images per forward pass.",
)
register_option = click.option(
    "--register", is_flag=True,
    help="Also register each view against its top --register-k tiles by local features and "
         "re-rank them by verified inliers (g2cl.register).",
)
register_k_option = click.option(
    "--register-k", type=int, default=5, show_default=True,
    help="Retrieved tiles each view is registered against.",
)
matcher_option = click.option(
    "--matcher", default="sift", show_default=True,
    help="Local features for --register: sift (LightGlue is not implemented).",
)


def register_config(register: bool, register_k: int, matcher: str):
    """The registration settings, or None without --register; checked before any work."""
    from ..register import RegisterConfig

    config = RegisterConfig(matcher=matcher, k=register_k)  # refuses unknown matchers
    return config if register else None


refine_k_option = click.option(
    "--refine-k", type=click.IntRange(min=1), default=5, show_default=True,
    help="The estimate is the similarity-weighted mean of this many best tile centres.",
)


def load_model(checkpoint: Path, index_dir: Path, device: str, setting: int | None,
               image_size: int | None):
    """(encoder, config, index, device, selection, image size), the checkpoint's defaults
    filled in where an option was not given (``setting``: --setting)."""
    from geotiles.index import read_index

    from ..checkpoint import load_encoder
    from ..devices import resolve_device
    from ..queries import Selection

    index = read_index(index_dir)  # the cheap check first
    device = resolve_device(device)
    encoder, config = load_encoder(checkpoint, device=device)
    image_size = image_size or config.image_size or encoder.input_size
    return encoder, config, index, device, Selection.of(config, setting=setting), image_size


@click.command(short_help="Recall@K, AP, SDM@K and localisation error of a checkpoint.")
@checkpoint_option
@index_option
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Directory for metrics.json, rankings.csv, results.gpkg and plots.")
@click.option("--gallery", "gallery_dir", type=click.Path(path_type=Path), default=None,
              help="A gallery of this checkpoint and index (g2cl gallery build): only the "
                   "queries are embedded.")
@click.option("--engine", type=click.Choice(["torch", "onnx"]), default="torch", show_default=True,
              help="Run the encoder with torch or onnxruntime (--checkpoint may then be an "
                   "exported .onnx; a checkpoint is exported on the fly).")
@setting_option
@gallery_split_option
@click.option("--query-split", default="test", show_default=True,
              help="Split whose UAV views are the queries (all views when the index has none).")
@click.option("--depth", type=click.IntRange(min=10), default=100, show_default=True,
              help="Ranks kept per query in rankings.csv.")
@refine_k_option
@register_option
@register_k_option
@matcher_option
@image_size_option
@batch_size_option
@device_option
@options.overwrite
@options.quiet
def evaluate(checkpoint, index_dir, out_dir, gallery_dir, engine, setting, gallery_splits,
             query_split, depth, refine_k, register, register_k, matcher, image_size, batch_size,
             device, overwrite, quiet):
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
    from ..evaluate import check_output, evaluate as run_evaluation
    from ..queries import Selection

    registration = register_config(register, register_k, matcher)
    if gallery_dir is not None and (setting is not None or gallery_splits):
        raise click.UsageError("a gallery's tiles were chosen when it was built: --setting and "
                               "--gallery-split go without --gallery")
    check_output(out_dir, overwrite, inputs=[index_dir, checkpoint])  # before minutes of embedding
    saved = None if gallery_dir is None else _saved_gallery(gallery_dir, index_dir)
    if saved is not None:
        image_size = saved.meta["image_size"]
    if engine == "onnx":
        from geotiles.index import read_index

        from ..engines import load_engine

        index = read_index(index_dir)
        encoder = load_engine(checkpoint, "onnx", image_size=image_size)
        sha256, tau, north_up = encoder.checkpoint_sha256, encoder.tau, encoder.north_up
        selection = Selection.of(encoder.selection, setting=setting)
        image_size, device = encoder.image_size, "cpu"
    else:
        from ..onnx_export import checkpoint_file, file_sha256

        encoder, config, index, device, selection, image_size = load_model(
            checkpoint, index_dir, device, setting, image_size)
        sha256, tau, north_up = file_sha256(checkpoint_file(checkpoint)), config.tau, config.north_up
    if saved is not None:
        saved.check_model(sha256)
    metrics = run_evaluation(
        encoder, index, out_dir, image_size=image_size, temperature=tau,
        north_up=north_up, selection=selection, gallery_splits=gallery_splits, query_split=query_split, depth=depth,
        refine_k=refine_k, batch_size=batch_size, device=device, overwrite=overwrite,
        progress=options.show_progress(quiet), register=registration, saved_gallery=saved,
    )
    if not quiet:
        top1 = metrics["localisation"]["top1"]
        refined = metrics["localisation"][f"refined_top{metrics['conventions']['refine_k']}"]
        click.echo(
            f"{metrics['queries']} queries, {metrics['gallery_images']} gallery images: "
            f"R@1 {metrics['recall@1']:.4f}  AP {metrics['ap']:.4f}  SDM@1 {metrics['sdm@1']:.4f}; "
            f"median error top-1 {top1['median_m']:.1f} m, refined {refined['median_m']:.1f} m "
            f"-> {out_dir}"
        )
        if registration is not None:
            block = metrics["registered"]
            click.echo(
                f"registered {block['registration_rate']:.1%} of the queries against their top "
                f"{block['k']}: median error {block['localisation']['median_m']:.2f} m "
                f"(unregistered ones keep the retrieval top-1), re-ranked R@1 "
                f"{block['reranked_recall@1']:.4f}"
            )
        if "flights" in metrics:
            block = metrics["flights"]
            pooled = {name: block["all"][name] for name in ("raw", "filtered", "smoothed")}
            click.echo(
                f"{block['flights']} flight(s), {block['frames']} frames tracked "
                f"({len(block['left_out'])} leaving the query split left out): within 10 m "
                + ", ".join(f"{name} {m['within_10m']:.1%}" for name, m in pooled.items())
                + f"; smoothed median {pooled['smoothed']['median_m']:.1f} m, worst after the "
                  f"5th frame {_metres(pooled['smoothed']['worst_after_5_m'])}"
            )


def _metres(value) -> str:
    return "-" if value is None else f"{value:.1f} m"


def _saved_gallery(gallery_dir: Path, index_dir: Path):
    """The gallery, checked, and refused unless it was made from this index."""
    from geotiles.index import read_index

    from ..gallery import read_gallery

    saved = read_gallery(gallery_dir)
    saved.check_index(read_index(index_dir))
    return saved
