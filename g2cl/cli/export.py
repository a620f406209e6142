"""`g2cl export`: a model's encoder as an ONNX file for onnxruntime."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from .model_options import image_size_option, model_path


@click.command(cls=options.Command,
               short_help="Export a trained encoder to ONNX (uint8 images in, unit vectors out).")
@click.argument("model", type=click.Path(path_type=Path), metavar="MODEL")
@click.option("--out", "out_file", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The .onnx file to write.")
@image_size_option
@click.option("--view", type=click.Choice(["uav", "satellite"]), default=None,
              help="For a model with per-view batch norm (batch_norm per-view): the view the "
                   "graph embeds, 'uav' for photos, 'satellite' for map tiles. Others embed both.")
@options.overwrite
@options.quiet
def export(model: Path, out_file: Path, image_size: int | None, view: str | None,
           overwrite: bool, quiet: bool) -> None:
    """Export the encoder of MODEL: a checkpoint, a training run folder (its last.pt) or a
    pipeline run folder (its train/last.pt).

    The graph takes uint8 RGB images (N, S, S, 3), S the training image size, with any batch
    size N, normalises them inside and returns L2-normalised embeddings. Its metadata holds the
    model's card: the checkpoint's sha256, the backbone, S, the temperature, whether it was
    trained north-up and the tiles it was trained on.
    """
    from geotiles.errors import InputError
    from geotiles.outputs import check_destination

    if out_file.suffix.lower() != ".onnx":
        raise InputError(out_file, "give the output a .onnx name")
    model = model_path(model)
    out_file = check_destination(out_file, [model], overwrite=overwrite, folder=False)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    from ..deploy.export import export_onnx

    meta = export_onnx(model, out_file, image_size=image_size, view=view)
    if not quiet:
        card = meta["model_card"]
        click.echo(f"{card['backbone']} at {card['image_size']} px, {card['embed_dim']}-D, "
                   f"checkpoint sha256 {card['checkpoint_sha256'][:12]}..."
                   f"{'' if meta['view'] is None else ', ' + meta['view'] + ' view'} -> {out_file}")
