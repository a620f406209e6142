"""`g2cl train`: options into a TrainConfig, then the library trainer."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.cli import options
from geotiles.limits import MAX_IMAGE_SIZE


def _settings(pairs: tuple[str, ...]) -> dict[str, str]:
    settings = {}
    for pair in pairs:
        name, equals, value = pair.partition("=")
        if not equals or not name.strip():
            raise click.BadParameter(f"{pair!r} is not NAME=VALUE", param_hint="--set")
        settings[name.strip().replace("-", "_")] = value.strip()
    return settings


@click.command()
@click.option("--index", type=click.Path(path_type=Path),
              help="Dataset directory (index.gpkg with neighbours and a split).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              help="Run directory: config.yaml, metrics.csv, last.pt, best.pt, cache/.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path),
              help="YAML file of TrainConfig settings (command-line options override it).")
@click.option("--resume", type=click.Path(file_okay=False, path_type=Path),
              help="Continue the run saved in this directory up to --epochs in total.")
@click.option("--epochs", type=click.IntRange(min=1), help="Epochs in total [config: 50].")
@click.option("--batch-size", type=click.IntRange(min=1),
              help="Pairs per global batch [config: 128].")
@click.option("--lr", type=options.finite(min=0, min_open=True),
              help="Peak learning rate of AdamW [config: 1e-4].")
@click.option("--backbone", help="Encoder backbone [config: mobilenet_v2].")
@click.option("--weights", help='"imagenet", "random" or a weights file [config: imagenet].')
@click.option("--image-size", type=click.IntRange(16, MAX_IMAGE_SIZE),
              help=f"Square input side in pixels, 16 to {MAX_IMAGE_SIZE} [config: the backbone's].")
@click.option("--seed", type=int, help="Random seed [config: 0].")
@click.option("--device", help="auto, cpu, cuda or cuda:N [config: auto].")
@click.option("--workers", type=click.IntRange(min=0), help="Image-decoding threads [config: 2].")
@click.option("--set", "settings", multiple=True, metavar="NAME=VALUE",
              help="Any other TrainConfig setting, e.g. --set parts=P,GS --set setting=5; "
                   "repeatable.")
@click.option("--stop-after", type=click.IntRange(min=1),
              help="End this invocation after that epoch, keeping the schedule of --epochs "
                   "(continue later with --resume).")
@options.overwrite
@options.quiet
def train(index, out, config_file, resume, epochs, batch_size, lr, backbone, weights, image_size,
          seed, device, workers, settings, stop_after, overwrite, quiet):
    """Train a G2CL encoder on the 'train' locations of INDEX, validating on its 'val' ones.

    Writes the resolved config to OUT/config.yaml, one row per epoch to OUT/metrics.csv
    (epoch 0 = the untrained encoder), OUT/last.pt and, when INDEX has 'val' locations
    (`geotiles split --val-fraction`), OUT/best.pt (best validation Recall@1). Without 'val'
    nothing is validated: test views are never read in training. Under `torchrun
    --nproc_per_node N` it trains on N processes.
    """
    from ..config import resolve_config
    from ..train import NonFiniteLoss, resume_config
    from ..train import train as run_training

    overrides = {"index": index, "epochs": epochs, "batch_size": batch_size, "lr": lr,
                 "backbone": backbone, "weights": weights, "image_size": image_size,
                 "seed": seed, "device": device, "workers": workers, **_settings(settings)}
    if resume is not None:
        if out is not None and out.resolve() != resume.resolve():
            raise click.UsageError("--resume RUN continues in RUN; leave out --out or make it RUN")
        if config_file is not None:
            raise click.UsageError("--resume RUN reads RUN/config.yaml; leave out --config")
        if index is not None and Path(index).resolve() != Path(resume_config(resume).index):
            raise click.UsageError("--resume RUN trains on the index it was started with")
        overrides.pop("index")
        config, out = resume_config(resume, overrides), resume
    else:
        if index is None and config_file is None or out is None:
            raise click.UsageError("give --index DIR (or a --config naming it) and --out RUN")
        config = resolve_config(config_file, overrides)
    try:
        result = run_training(config, out, resume=resume is not None, overwrite=overwrite,
                              stop_after=stop_after, progress=options.show_progress(quiet))
    except NonFiniteLoss as exc:
        raise click.ClickException(str(exc)) from exc
    if not quiet and result.history:
        last = result.history[-1]
        summary = f"{out}: epoch {last['epoch']}"
        if "val_recall_1" in last:
            summary += f", validation Recall@1 {float(last['val_recall_1']):.4f}"
        click.echo(summary, err=True)
