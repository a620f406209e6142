"""`g2cl train`: options into a TrainConfig, then the library trainer. Every setting's option is
generated from its field (:class:`g2cl.train.config.TrainConfig`): the field's help, range and
default are the option's."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from geotiles.cli import options
from geotiles.cli.settings import pop_settings, setting_options

from ..train.config import MAX_EPOCHS, TrainConfig


def _settings(pairs: tuple[str, ...]) -> dict[str, str]:
    settings = {}
    for pair in pairs:
        name, equals, value = pair.partition("=")
        if not equals or not name.strip():
            raise click.BadParameter(f"{pair!r} is not NAME=VALUE", param_hint="--set")
        settings[name.strip().replace("-", "_")] = value.strip()
    return settings


@click.command(cls=options.Command)
@click.option("--index", type=click.Path(path_type=Path),
              help="Dataset directory (index.gpkg with neighbours and a split).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              help="Run directory: config.yaml, metrics.csv, last.pt, best.pt, cache/.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path),
              help="YAML file of TrainConfig settings (command-line options override it).")
@click.option("--resume", type=click.Path(file_okay=False, path_type=Path),
              help="Continue the run saved in this directory up to --epochs in total.")
@click.option("--stop-after", type=click.IntRange(1, MAX_EPOCHS),
              help="End this invocation after that epoch, keeping the schedule of --epochs "
                   "(continue later with --resume).")
@setting_options(TrainConfig, unset=True)
@click.option("--set", "pairs", multiple=True, metavar="NAME=VALUE",
              help="A TrainConfig setting by name, e.g. --set parts=P,GS; repeatable.")
@options.overwrite
@options.quiet
def train(index: Path | None, out: Path | None, config_file: Path | None, resume: Path | None,
          stop_after: int | None, pairs: tuple[str, ...], overwrite: bool, quiet: bool,
          **settings: Any) -> None:
    """Train a G2CL encoder on the 'train' locations of INDEX, validating on its 'val' ones.

    Writes the resolved config to OUT/config.yaml, one row per epoch to OUT/metrics.csv
    (epoch 0 = the untrained encoder), OUT/last.pt and, when INDEX has 'val' locations
    (`geotiles split --val-fraction`), OUT/best.pt (best validation Recall@1). Without 'val'
    nothing is validated: test views are never read in training. Under `torchrun
    --nproc_per_node N` it trains on N processes. A setting's default is the --config file's,
    else TrainConfig's.
    """
    from ..train.config import resolve_config
    from ..train.trainer import resume_config

    overrides = {"index": index, **pop_settings(TrainConfig, settings), **_settings(pairs)}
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
    _run(config, out, resume is not None, stop_after, overwrite, quiet)


def _say(line: str) -> None:
    """A stage of the training, on stderr: there whether or not a terminal shows the bars."""
    click.echo(line, err=True)


def _run(config: TrainConfig, out: Path, resume: bool, stop_after, overwrite: bool,
         quiet: bool) -> None:
    from ..train.state import NonFiniteLoss
    from ..train.trainer import train as run_training

    try:
        result = run_training(config, out, resume=resume, overwrite=overwrite,
                              stop_after=stop_after, progress=options.show_progress(quiet),
                              log=None if quiet else _say)
    except NonFiniteLoss as exc:
        raise click.ClickException(str(exc)) from exc
    if not quiet and result.history:
        last = result.history[-1]
        summary = f"{out}: epoch {last['epoch']}"
        if "val_recall_1" in last:
            summary += f", validation Recall@1 {float(last['val_recall_1']):.4f}"
        click.echo(summary, err=True)
