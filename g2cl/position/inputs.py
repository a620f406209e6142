"""The images a command names, checked before anything heavy is imported (pathlib only): a
missing file fails at once, not after seconds of loading a model."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from geotiles.errors import InputError
from geotiles.ownership import special_kind

# What a folder of frames holds; a GeoTIFF beside them is more likely the map than a frame.
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}


def image_files(arguments: Iterable[str | os.PathLike]) -> list[Path]:
    """The images named on a command line: files as given, folders as their images (sorted).
    A device, FIFO or socket, named or in a folder under an image's name, is refused, not
    passed over: nothing opens it (a FIFO would wait for a writer forever)."""
    images = []
    for argument in map(Path, arguments):
        _refuse_special(argument)
        if argument.is_dir():
            found = []
            for path in sorted(p for p in argument.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
                _refuse_special(path)
                if path.is_file():
                    found.append(path)
            if not found:
                raise InputError(argument, f"no images here ({', '.join(sorted(IMAGE_SUFFIXES))})")
            images.extend(found)
        elif argument.is_file():
            images.append(argument)
        else:
            raise InputError(argument, "no such image file")
    return images


def _refuse_special(path: Path) -> None:
    kind = special_kind(path)
    if kind is not None:
        raise InputError(path, f"is {kind}, not an image file")
