"""The `geotiles` command line: a thin layer over the library modules.

Each command lives in its own module and is imported only when it runs, so `geotiles --help`
stays fast and a command's heavy imports are paid only by that command.
"""

from __future__ import annotations

import importlib
import signal
from typing import Any

import click

# command name -> "module:attribute"; each module defines one click command.
COMMANDS = {
    "cut": "geotiles.cli.cut:cut",
    "neighbours": "geotiles.cli.neighbours:neighbours",
    "info": "geotiles.cli.info:info",
    "photos": "geotiles.cli.photos:photos",
    "import-denseuav": "geotiles.cli.import_denseuav:import_denseuav",
    "split": "geotiles.cli.split:split",
    "simulate": "geotiles.cli.simulate:simulate",
    "fly": "geotiles.cli.fly:fly",
    "degrade": "geotiles.cli.degrade:degrade",
    "merge": "geotiles.cli.merge:merge",
}


class LazyGroup(click.Group):
    """Loads a command's module on demand and turns InputError into a one-line error (exit 1)."""

    def __init__(self, *args: Any, commands_spec: dict[str, str], **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.commands_spec = commands_spec

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(self.commands_spec)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        spec = self.commands_spec.get(name)
        if spec is None:
            return None
        module, attribute = spec.split(":")
        return getattr(importlib.import_module(module), attribute)

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        from ..errors import InputError
        from ..ownership import refuse_special_arguments

        try:
            refuse_special_arguments(args)
        except InputError as exc:
            raise click.ClickException(str(exc)) from None
        return super().parse_args(ctx, args)

    def invoke(self, ctx: click.Context) -> Any:
        from .. import journal

        # SIGTERM (a scheduler, `kill`) unwinds like Ctrl-C, so temporary files are removed.
        catch_signals()
        journal.begin()
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            finished = interrupted_after()
            if finished is None:
                raise
            click.echo(finished, err=True)
            ctx.exit(0)
        except click.MissingParameter:
            raise
        except click.BadParameter as exc:
            # A bad value is bad input: one line and exit 1. A malformed command line (an
            # unknown option, a missing argument) stays a usage error: usage, hint, exit 2.
            raise click.ClickException(" ".join(exc.format_message().split())) from exc
        except (click.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise
        except Exception as exc:
            from ..errors import InputError
            from ..outputs import failure_message
            from .options import flag_words

            command = self.get_command(ctx, ctx.invoked_subcommand or "")
            if isinstance(exc, InputError) and isinstance(command, click.Command):
                exc = exc.worded(flag_words(command))  # the library's arguments, as flags
            message = failure_message(exc)
            if message is None:
                raise
            raise click.ClickException(message) from exc


def catch_signals() -> None:
    """SIGTERM and SIGINT unwind as KeyboardInterrupt, noting first what was being written; a
    write past the file size limit is noted (:func:`geotiles.failures.watch_file_size_limit`)."""
    from ..failures import watch_file_size_limit

    watch_file_size_limit()
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _interrupt)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _interrupt)


def _interrupt(signum, frame):
    from .. import journal
    from ..locks import held

    journal.signalled(held())
    raise KeyboardInterrupt


def interrupted_after() -> str | None:
    """What to say of a signal that came once the command's output was complete (None: it came
    before, and the command failed)."""
    from .. import journal

    finished = journal.complete()
    if finished is None:
        return None
    return f"{finished}: complete (interrupted after it was written; nothing to run again)"


@click.group(cls=LazyGroup, commands_spec=COMMANDS)
@click.version_option(package_name="geotiles-g2cl")
def main() -> None:
    """Cut georeferenced rasters into multi-scale tiles and index them for UAV self-positioning."""
