"""The options and the model loading that g2cl's model commands share (evaluate, localise,
gallery, track, export)."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.limits import MAX_IMAGE_SIZE

device_option = click.option(
    "--device", default="auto", show_default=True,
    help="auto (a GPU when there is one), cpu, cuda or cuda:N.",
)
checkpoint_option = click.option(
    "--checkpoint", required=True, type=click.Path(path_type=Path),
    help="Checkpoint file, or a run directory (its last.pt; best.pt, picked on the 'val' "
         "views, must be named).",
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
