"""The images a command names, checked before anything heavy is imported (pathlib only): a
missing file fails at once, not after seconds of loading a model."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from geotiles.errors import InputError

# What a folder of frames holds; a GeoTIFF beside them is more likely the map than a frame.
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}


def image_files(arguments: Iterable[str | os.PathLike]) -> list[Path]:
    """The images named on a command line: files as given, folders as their images (sorted)."""
    images = []
    for argument in map(Path, arguments):
        if argument.is_dir():
            found = sorted(p for p in argument.iterdir()
                           if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise InputError(argument, f"no images here ({', '.join(sorted(IMAGE_SUFFIXES))})")
            images.extend(found)
        elif argument.is_file():
            images.append(argument)
        else:
            raise InputError(argument, "no such image file")
    return images
