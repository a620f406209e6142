"""`g2cl export`: a checkpoint's encoder as an ONNX file for onnxruntime."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options

from .model_options import image_size_option


@click.command(short_help="Export a trained encoder to ONNX (uint8 images in, unit vectors out).")
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option("--out", "out_file", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The .onnx file to write.")
@image_size_option
@click.option("--view", type=click.Choice(["uav", "satellite"]), default=None,
              help="For a model with per-view batch norm (batch_norm per-view): the view the "
                   "graph embeds, 'uav' for photos, 'satellite' for map tiles. Others embed both.")
@options.overwrite
@options.quiet
def export(checkpoint, out_file, image_size, view, overwrite, quiet):
    """Export the encoder of CHECKPOINT (a file, or a run directory: its last.pt).

    The graph takes uint8 RGB images (N, S, S, 3), S the training image size, with any batch
    size N, normalises them inside and returns L2-normalised embeddings. Its metadata records
    the checkpoint's sha256, the backbone, S, the temperature and whether it was trained north-up.
    """
    from geotiles.errors import InputError
    from geotiles.outputs import check_destination

    from ..onnx_export import export_onnx

    if out_file.suffix.lower() != ".onnx":
        raise InputError(out_file, "give the output a .onnx name")
    out_file = check_destination(out_file, [checkpoint], overwrite=overwrite, folder=False)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    meta = export_onnx(checkpoint, out_file, image_size=image_size, view=view)
    if not quiet:
        click.echo(f"{meta['backbone']} at {meta['image_size']} px, {meta['embed_dim']}-D, "
                   f"checkpoint sha256 {meta['checkpoint_sha256'][:12]}..."
                   f"{'' if meta['view'] is None else ', ' + meta['view'] + ' view'} -> {out_file}")
