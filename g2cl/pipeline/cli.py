"""What the pipeline scripts share on their command lines: errors as one line and exit code 1,
number types that refuse NaN and infinity, and SIGTERM unwinding like Ctrl-C."""

from __future__ import annotations

import argparse
import math
import signal
import sys

import click

from geotiles.outputs import failure_message


class OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr and exit code 1, like the CLIs'."""

    def error(self, message):
        self.exit(1, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")


def finite_float(text: str) -> float:
    """An argparse type: a float that is neither NaN nor infinite."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def exit_cleanly(main) -> None:
    """Run ``main``; an expected failure (bad input, a file system or decoder error) becomes
    one line on stderr and exit code 1, and SIGTERM unwinds like Ctrl-C so temporary files go."""
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        click.echo("Aborted!", err=True)
        sys.exit(1)
    except Exception as exc:
        message = failure_message(exc)
        if message is None:
            raise
        click.ClickException(message).show()
        sys.exit(1)


def _interrupt(signum, frame):
    raise KeyboardInterrupt
