"""`g2cl gallery build`: embed a dataset's satellite tiles once into a gallery folder."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from . import model_options as opts


@click.group(short_help="Build a gallery: the map embedded once.")
def gallery() -> None:
    """Galleries: the satellite tiles of a dataset embedded once, for localise --gallery."""


@gallery.command(cls=options.Command,
                 short_help="Embed a dataset's satellite tiles into a gallery folder.")
@opts.model_option(required=False, extra=opts.BASE_DEFAULT)
@opts.index_option()
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="The gallery folder to write.")
@click.option("--float16", is_flag=True, help="Store the embeddings in float16 (half the size).")
@click.option("--faiss", "faiss_kind", type=click.Choice(["ivfpq", "hnsw"]), default=None,
              help="Also build an approximate faiss index (for galleries of millions of tiles); "
                   "its Recall@1 against exact search is measured and printed.")
@opts.calibration_option
@opts.tiles_options
@opts.run_options
def build(model: Path | None, index_dir: Path, out_dir: Path, float16: bool, faiss_kind: str | None,
          calibration_file: Path | None, engine: str | None, setting: int | None, gallery_splits: tuple[str, ...],
          image_size: int | None, batch_size: int, device: str, overwrite: bool,
          quiet: bool) -> None:
    """Embed every satellite tile of --index with the encoder of --checkpoint (the shipped
    base model where none is given) into --out.

    The gallery holds the embeddings, each tile's lon/lat, footprint, scale and epoch, and the
    model's card (with the checkpoint's sha256: it is refused with another model) and where the
    model's file is, so localise --gallery finds it; with --faiss, also a faiss index; with
    --calibration, the model's calibration, which localise and track --gallery then use.
    """
    from geotiles.outputs import check_destination

    from ..model.base import model_or_base

    calibration = opts.read_calibration_option(calibration_file)
    model = model_or_base(model)
    inputs = [p for p in (index_dir, model, calibration_file) if p]
    check_destination(out_dir, inputs, overwrite=overwrite,  # before minutes of embedding
                      command="g2cl gallery build")
    from geotiles.index import read_index

    from ..search.gallery import build_gallery

    index = read_index(index_dir)
    engine = opts.open_engine(model, engine, device, image_size)
    meta = build_gallery(engine, index, out_dir, selection=opts.selection_of(engine.card, setting),
                         splits=gallery_splits, float16=float16, faiss_kind=faiss_kind,
                         batch_size=batch_size, overwrite=overwrite, inputs=inputs,
                         calibration=calibration, progress=options.show_progress(quiet))
    if not quiet:
        card = meta["model_card"]
        line = (f"{meta['count']} tiles, {card['embed_dim']}-D {meta['dtype']}, "
                f"{card['image_size']} px, {meta['engine']}")
        if meta["faiss"]:
            line += (f"; faiss {meta['faiss']['kind']}: Recall@1 vs exact "
                     f"{meta['faiss']['recall@1_vs_exact']:.4f} on "
                     f"{meta['faiss']['recall_queries']} noisy gallery vectors")
        click.echo(f"{line} -> {out_dir}")
