"""Images as the encoder sees them: decoded, turned north-up by a heading and squeezed to a
square, identically in training, evaluation and on board (PIL and numpy only, no torch)."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from itertools import groupby

import numpy as np
from PIL import Image

from geotiles.errors import InputError
from geotiles.ownership import special_kind

RESAMPLE = Image.Resampling.BILINEAR


def resized_array(image: Image.Image, size: int, heading_deg: float | None = None) -> np.ndarray:
    """(size, size, 3) uint8 RGB: the image squeezed to a square, as paper 3.1's uniform size.

    With a ``heading_deg`` (the compass bearing of the image's top edge, which a UAV knows from
    its magnetometer even when GPS is jammed) the view is first turned north-up and cut to the
    central square that every heading keeps (side = short side / sqrt 2), so that it has the
    orientation of the north-up satellite tiles; see :func:`north_up`.

    A JPEG that is not decoded yet is decoded at the smallest 1/2^n scale still at least
    ``size`` wide (PIL's draft mode), several times faster than a full decode for large photos;
    training and evaluation both come through here, so they see identical pixels.
    """
    return _square(_decoded(image, size, turning=heading_deg is not None), size, heading_deg)


def _decoded(image: Image.Image, size: int, *, turning: bool) -> Image.Image:
    """The image decoded to RGB, a JPEG at PIL's draft scale: at least ``size`` wide, or twice
    that where it may be turned (the turn keeps a central square of side / sqrt 2)."""
    if image.format in ("JPEG", "MPO"):  # DJI cameras write MPO: a JPEG plus a preview
        image.draft("RGB", (2 * size, 2 * size) if turning else (size, size))
    return image.convert("RGB")


def _square(image: Image.Image, size: int, heading_deg: float | None) -> np.ndarray:
    """A decoded image turned north-up by a finite ``heading_deg`` and squeezed to size x size."""
    if heading_deg is not None and np.isfinite(heading_deg):
        image = north_up(image, heading_deg)
    return np.array(image.resize((size, size), RESAMPLE), dtype=np.uint8)


def north_up(image: Image.Image, heading_deg: float, *, whole: bool = False) -> Image.Image:
    """The view turned so that north is up, cropped to a square no heading leaves corners in.

    The image's top edge faces ``heading_deg`` (clockwise from north), so north lies
    ``heading_deg`` counter-clockwise from it: turning the picture clockwise by that much puts
    north up. The largest square inside a W x H frame turned by any angle has side
    min(W, H) / sqrt(2); a fixed side keeps the ground size of the crop the same for all headings.
    ``whole``: cut the square of side min(W, H) instead; its corners may lie outside the frame,
    its inscribed disc never does (:func:`ground_square`).
    """
    side = min(image.size) / (1.0 if whole else np.sqrt(2.0))
    turned = image.rotate(-heading_deg, resample=RESAMPLE, expand=False)
    cx, cy = image.size[0] / 2, image.size[1] / 2
    return turned.crop((round(cx - side / 2), round(cy - side / 2), round(cx + side / 2), round(cy + side / 2)))


def ground_square(path: str | os.PathLike, size: int, heading_deg: float, *,
                  checked: bool = False) -> np.ndarray:
    """(size, size, 3) uint8: the view turned north-up by ``heading_deg`` and cut to the central
    square of its short side, not to :func:`north_up`'s square of side / sqrt 2. Corners may lie
    outside the frame, but the inscribed disc is ground, so that square turned by any angle and
    cut to side / sqrt 2 (g2cl.train.ground) is a view the camera could have taken: the turn a
    heading error makes, with no corner made up."""
    with _opened(path, checked) as image:
        square = north_up(_decoded(image, size, turning=True), heading_deg, whole=True)
    return np.array(square.resize((size, size), RESAMPLE), dtype=np.uint8)


def check_image_files(paths: Iterable[str | os.PathLike]) -> None:
    """Refuse the first of ``paths`` that is a device, FIFO or socket (or a link to one), before
    anything opens it: opening a FIFO waits for a writer forever (in a decoding thread, past
    Ctrl-C), a device never ends. One stat a file, a few microseconds beside its decoding; the
    callers that decode in threads call this first, in their own thread."""
    for path in paths:
        kind = special_kind(path)
        if kind is not None:
            raise InputError(path, f"is {kind}, not an image file")


def load_resized(path: str | os.PathLike, size: int, heading_deg: float | None = None, *,
                 checked: bool = False) -> np.ndarray:
    """:func:`resized_array` of an image file; ``checked``: :func:`check_image_files` has
    passed it already (else it is checked here)."""
    with _opened(path, checked) as image:
        return resized_array(image, size, heading_deg)


@contextmanager
def _opened(path: str | os.PathLike, checked: bool) -> Iterator[Image.Image]:
    """The image file opened by PIL; what goes wrong while it is read is an InputError naming
    it. ``checked``: as :func:`load_resized`."""
    if not checked:
        check_image_files([path])
    try:
        with Image.open(path) as image:
            yield image
    except Image.DecompressionBombError as exc:
        raise InputError(path, f"its header claims a huge image ({exc})".split(", could be")[0]
                         ) from None
    except (OSError, ValueError, SyntaxError) as exc:  # UnidentifiedImageError is an OSError
        raise InputError(path, f"cannot be read as an image ({exc})") from None


def _headings(headings, count: int) -> np.ndarray:
    if headings is None:
        return np.full(count, np.nan)
    headings = np.asarray(headings, dtype=np.float64)
    if headings.shape != (count,):
        raise ValueError(f"{len(headings)} headings for {count} images")
    return headings


def load_resized_rows(paths: Sequence[str | os.PathLike], size: int, headings: np.ndarray, *,
                      checked: bool = False) -> np.ndarray:
    """(N, size, size, 3) uint8: :func:`load_resized` of each file at its (float, NaN: as it
    is) heading, each run of one file listed several times in a row decoded once
    (:func:`load_turns`)."""
    out: list[np.ndarray] = []
    rows = list(zip(paths, np.asarray(headings, np.float64)))
    for path, run in groupby(rows, key=lambda row: row[0]):
        out += load_turns(path, size, [heading for _, heading in run], checked=checked)
    return np.stack(out) if out else np.empty((0, size, size, 3), np.uint8)


def load_turns(path: str | os.PathLike, size: int, headings: Sequence[float], *,
               checked: bool = False) -> list[np.ndarray]:
    """:func:`load_resized` of one file at each of ``headings`` (floats; NaN: as it is), the
    file decoded once; a heading a whole number of quarter turns from one already made is that
    square turned by them (``np.rot90``), not resampled again. Turning a view by another 90 deg
    and cutting the same centred square is that square turned, so heading hypotheses (a flip,
    ``--heading unknown``'s evenly spaced bearings) cost one decode a file and one resampling a
    family of bearings; the pixels agree with the separate resampling's to a fraction of a grey
    level (half-pixel rounding of the crop), exactly for a half turn."""
    with _opened(path, checked) as image:
        decoded = _decoded(image, size, turning=True)  # as resized_array with a float heading
    out, made = [], {}
    for heading in headings:
        square = _quarter_turned(made, float(heading))
        if square is None:
            square = _square(decoded, size, heading)
            if np.isfinite(heading):
                made[float(heading)] = square
        out.append(square)
    return out


def _quarter_turned(made: dict[float, np.ndarray], heading: float) -> np.ndarray | None:
    """The square at ``heading`` made from one at a bearing a whole number of quarter turns away
    (a bearing 90 deg further clockwise is the square turned clockwise: ``np.rot90(a, -1)``)."""
    if not np.isfinite(heading):
        return None
    for bearing, image in made.items():
        turns = (heading - bearing) / 90.0
        if abs(turns - round(turns)) < 1e-9:
            return np.ascontiguousarray(np.rot90(image, -round(turns) % 4, axes=(0, 1)))
    return None
