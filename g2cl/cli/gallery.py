"""`g2cl gallery build`: embed a dataset's satellite tiles once into a gallery folder."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from ..devices import resolve_device
from .evaluate import (
    batch_size_option,
    device_option,
    gallery_split_option,
    image_size_option,
    index_option,
    setting_option,
)

model_option = click.option(
    "--checkpoint", required=True, type=click.Path(path_type=Path),
    help="Checkpoint file, run directory (its last.pt) or an encoder exported with g2cl export.",
)
engine_option = click.option(
    "--engine", type=click.Choice(["torch", "onnx"]), default="torch", show_default=True,
    help="Run the encoder with torch or onnxruntime (a checkpoint is exported on the fly).",
)


@click.group(short_help="Build a gallery: the map embedded once.")
def gallery():
    """Galleries: the satellite tiles of a dataset embedded once, for localise --gallery."""


@gallery.command(short_help="Embed a dataset's satellite tiles into a gallery folder.")
@model_option
@index_option
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="The gallery folder to write.")
@click.option("--float16", is_flag=True, help="Store the embeddings in float16 (half the size).")
@click.option("--faiss", "faiss_kind", type=click.Choice(["ivfpq", "hnsw"]), default=None,
              help="Also build an approximate faiss index (for galleries of millions of tiles); "
                   "its Recall@1 against exact search is measured and printed.")
@engine_option
@setting_option
@gallery_split_option
@image_size_option
@batch_size_option
@device_option
@options.overwrite
@options.quiet
def build(checkpoint, index_dir, out_dir, float16, faiss_kind, engine, setting, gallery_splits,
          image_size, batch_size, device, overwrite, quiet):
    """Embed every satellite tile of --index with --checkpoint's encoder into --out.

    The gallery holds the embeddings, each tile's lon/lat, footprint, scale and epoch, the
    checkpoint's sha256 (it is refused with another model) and, with --faiss, a faiss index.
    """
    from geotiles.index import read_index
    from geotiles.outputs import check_destination

    from ..engines import load_engine
    from ..gallery import build_gallery
    from ..queries import Selection

    inputs = [index_dir, checkpoint]
    check_destination(out_dir, inputs, overwrite=overwrite)  # before minutes of embedding
    index = read_index(index_dir)
    model = load_engine(checkpoint, engine, device=resolve_device(device), image_size=image_size)
    meta = build_gallery(model, index, out_dir, selection=Selection.of(model.selection, setting=setting),
                         splits=gallery_splits, float16=float16, faiss_kind=faiss_kind,
                         batch_size=batch_size, overwrite=overwrite, inputs=inputs,
                         progress=options.show_progress(quiet))
    if not quiet:
        line = (f"{meta['count']} tiles, {meta['embed_dim']}-D {meta['dtype']}, "
                f"{meta['image_size']} px, {meta['engine']}")
        if meta["faiss"]:
            line += (f"; faiss {meta['faiss']['kind']}: Recall@1 vs exact "
                     f"{meta['faiss']['recall@1_vs_exact']:.4f} on "
                     f"{meta['faiss']['recall_queries']} noisy gallery vectors")
        click.echo(f"{line} -> {out_dir}")
