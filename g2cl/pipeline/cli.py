"""What the pipeline scripts share on their command lines: options generated from a settings
dataclass (:mod:`geotiles.settings`: the field's help, unit and range are the option's), errors
as one line and exit code 1 worded in the script's own flags, number types that refuse NaN and
infinity, and SIGTERM unwinding like Ctrl-C."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import NoReturn

import click

from geotiles.errors import InputError
from geotiles.outputs import failure_message
from geotiles.settings import (
    Spec,
    field_types,
    flag_name,
    help_text,
    is_tuple,
    scalar_type,
    specs,
)


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr and exit code 1, like the CLIs'."""

    def error(self, message: str) -> NoReturn:
        self.exit(1, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")

    def add_settings(self, cls: type, names: Iterable[str]) -> None:
        """One option per field ``names`` of the settings dataclass ``cls``: its flag, type,
        range and help from the field; not given, the option is None."""
        types = field_types(cls)
        for name in names:
            spec = specs(cls)[name]
            kind = scalar_type(types[name])
            parse = _setting_type(kind, spec)
            if is_tuple(types[name]):
                parse = _list_of(parse)
            flag = flag_name(name, spec)
            self.add_argument(flag, *spec.aliases, dest=name, type=parse, choices=spec.choices,
                              metavar=flag.removeprefix("--").upper().replace("-", "_"),
                              help=help_text(spec))

    def add_run_options(self) -> None:
        """--device, --overwrite and --quiet, as every region pipeline takes them."""
        self.add_argument("--device", default="auto", help="auto | cpu | cuda")
        self.add_argument("--overwrite", action="store_true", help="start again in an existing RUN")
        self.add_argument("-q", "--quiet", action="store_true")

    @contextmanager
    def worded(self) -> Iterator[None]:
        """A library error raised in the block names this parser's flags, not Python's
        arguments (:meth:`geotiles.errors.InputError.worded`)."""
        try:
            yield
        except InputError as exc:
            words = {action.dest: action.option_strings[0] for action in self._actions
                     if action.option_strings}
            raise exc.worded(words) from None


def _setting_type(kind: type, spec: Spec):
    """An argparse type: a value of ``kind`` that the setting's range admits."""
    def parse(text: str):
        if kind is str:
            return text
        number = finite_float(text)
        if kind is int:
            if not number.is_integer():
                raise argparse.ArgumentTypeError(f"{text!r} is not a whole number")
            number = int(number)
        if not spec.admits(number):
            raise argparse.ArgumentTypeError(f"{text!r} is not {spec.describe_range()}")
        return number

    return parse


def _list_of(parse):
    def parse_list(text: str) -> tuple:
        return tuple(parse(item.strip()) for item in text.split(",") if item.strip())

    return parse_list


def finite_float(text: str) -> float:
    """An argparse type: a float that is neither NaN nor infinite."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def exit_cleanly(main: Callable[[], int | None]) -> None:
    """Run ``main``; an expected failure (bad input, a file system or decoder error) becomes
    one line on stderr and exit code 1, and SIGTERM unwinds like Ctrl-C so temporary files go
    (a signal after the run is complete says so, exit code 0). A device, FIFO or socket on the
    command line is refused before anything opens it."""
    from geotiles import journal
    from geotiles.cli import catch_signals, interrupted_after
    from geotiles.ownership import refuse_special_arguments

    catch_signals()
    journal.begin()
    try:
        refuse_special_arguments(sys.argv[1:])
        sys.exit(main())
    except KeyboardInterrupt:
        finished = interrupted_after()
        click.echo(finished or "Aborted!", err=True)
        sys.exit(0 if finished else 1)
    except Exception as exc:
        message = failure_message(exc)
        if message is None:
            raise
        click.ClickException(message).show()
        sys.exit(1)
