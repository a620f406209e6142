"""Opening input rasters: validity masks, sample types, epochs, valid-data extent.

A :class:`RasterSource` is a small picklable description of one input; worker processes open
it themselves with :meth:`RasterSource.open`, so no GDAL handle ever crosses a fork.
"""

from __future__ import annotations

import functools
import math
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import rasterio
from rasterio.enums import ColorInterp, MaskFlags, Resampling
from rasterio.errors import RasterioIOError
from rasterio.io import DatasetReader
from rasterio.transform import Affine

from .errors import InputError
from .ownership import special_kind

# The longest side of the decimated mask read that finds the valid-data extent.
EXTENT_PROBE_PX = 2048

_DATE_IN_NAME = re.compile(r"(?<!\d)((?:19|20)\d{2})[-_]?(0[1-9]|1[0-2])[-_]?(0[1-9]|[12]\d|3[01])(?!\d)")
_DATE_TAGS = ("ACQUISITIONDATE", "ACQUISITION_DATE", "DATE_ACQUIRED", "TIFFTAG_DATETIME")


def epoch_from(path: Path, tags: dict) -> str:
    """The acquisition date as YYYY-MM-DD from the file name, else from the tags, else the stem."""
    found = _DATE_IN_NAME.search(path.stem)
    if found:
        return "-".join(found.groups())
    for key in _DATE_TAGS:
        value = tags.get(key, "")
        found = re.match(r"\s*(\d{4})[-:/](\d{2})[-:/](\d{2})", value)
        if found:
            try:
                datetime(*map(int, found.groups()))
            except ValueError:
                continue
            return "-".join(found.groups())
    return path.stem


@dataclass(frozen=True)
class SampleScaling:
    """A linear map of raw samples to 0..255, one for the whole file so all tiles share it."""

    low: float = 0.0
    high: float = 255.0

    def apply(self, samples: np.ndarray) -> np.ndarray:
        if samples.dtype == np.uint8:
            return samples
        scaled = (samples.astype(np.float32) - self.low) * (255.0 / (self.high - self.low))
        return np.clip(np.rint(scaled), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class RasterSource:
    """One input raster as the cutter sees it."""

    path: Path
    epoch: str
    bands: tuple[int, ...]
    nodata: float | None  # a --nodata override; None: honour the file's own tags and masks
    scaling: SampleScaling

    @contextmanager
    def open(self) -> Iterator[DatasetReader]:
        """Open the file, or a VRT over it that declares the ``--nodata`` override."""
        if self.nodata is None:
            with rasterio.open(self.path) as dataset:
                yield dataset
            return
        with rasterio.open(self.path) as plain:
            xml = _nodata_vrt(plain, self.path, self.nodata)
        with rasterio.MemoryFile(xml.encode(), ext=".vrt") as memfile, memfile.open() as dataset:
            yield dataset


def _nodata_vrt(dataset, path: Path, nodata: float) -> str:
    """A VRT that is the file with a nodata value on every band, so GDAL builds the masks."""
    gt = dataset.transform.to_gdal()
    bands = []
    for band in range(1, dataset.count + 1):
        kind = dataset.colorinterp[band - 1]
        gdal_type = {"uint8": "Byte", "uint16": "UInt16", "int16": "Int16"}.get(
            dataset.dtypes[band - 1], "Float32"
        )
        bands.append(
            f'<VRTRasterBand dataType="{gdal_type}" band="{band}">'
            f"<NoDataValue>{nodata!r}</NoDataValue>"
            f"<ColorInterp>{kind.name.capitalize()}</ColorInterp>"
            f'<SimpleSource><SourceFilename relativeToVRT="0">{escape(str(path.resolve()))}'
            f"</SourceFilename><SourceBand>{band}</SourceBand></SimpleSource></VRTRasterBand>"
        )
    return (
        f'<VRTDataset rasterXSize="{dataset.width}" rasterYSize="{dataset.height}">'
        f"<SRS>{escape(dataset.crs.to_wkt())}</SRS>"
        f"<GeoTransform>{', '.join(repr(v) for v in gt)}</GeoTransform>"
        + "".join(bands)
        + "</VRTDataset>"
    )


def _data_bands(dataset) -> tuple[int, ...]:
    """Colour bands: an alpha band is a mask, not data; NAIP's 4th (NIR) band is left out."""
    bands = [i + 1 for i, ci in enumerate(dataset.colorinterp) if ci != ColorInterp.alpha]
    return tuple(bands[:3]) if len(bands) >= 3 else tuple(bands[:1])


def _scaling_for(dataset, bands: tuple[int, ...], path: Path) -> SampleScaling:
    """uint8 as is; 16-bit samples mapped to 0..255 with one documented rule (see README).

    16-bit files whose valid samples never exceed 255 (8-bit data stored wide, as MassGIS does)
    are taken as they are; otherwise the 0.1-99.9 percentile range of the valid samples of a
    decimated read over the whole file is stretched to 0..255.
    """
    dtype = dataset.dtypes[bands[0] - 1]
    if dtype == "uint8":
        return SampleScaling()
    if dtype not in ("uint16", "int16"):
        raise InputError(path, f"unsupported sample type {dtype}: geotiles reads 8- and 16-bit integer rasters")
    samples, valid = _probe(dataset, bands)
    values = samples[:, valid]
    if values.size == 0:
        raise InputError(path, "the raster holds no valid data")
    if values.min() >= 0 and values.max() <= 255:
        return SampleScaling(0.0, 255.0)
    low, high = np.percentile(values, [0.1, 99.9])
    return SampleScaling(float(low), float(max(high, low + 1)))


def _probe(dataset, bands: tuple[int, ...]):
    """A decimated read of the whole raster (bounded size) with its validity mask."""
    factor = max(1, math.ceil(max(dataset.width, dataset.height) / EXTENT_PROBE_PX))
    shape = (max(1, dataset.height // factor), max(1, dataset.width // factor))
    samples = dataset.read(list(bands), out_shape=(len(bands), *shape), resampling=Resampling.nearest)
    valid = dataset.dataset_mask(out_shape=shape, resampling=Resampling.nearest) > 0
    return samples, valid


@functools.cache
def quiet_libtiff() -> None:
    """Stop libtiff printing its errors on stderr itself. GDAL hands libtiff a handler for each
    file, but the write errors of its I/O layer reach libtiff's default one, which prints them
    (``_tiffWriteProc: File too large.``) beside the exception GDAL raises for the same fault;
    the command's one line says what happened (:mod:`geotiles.failures`). Where the libtiff in
    use cannot be found (not Linux), nothing changes."""
    import ctypes

    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return
    libraries = {line.split()[-1] for line in maps.splitlines()
                 if line.rsplit("/", 1)[-1].startswith("libtiff") and "/" in line}
    for library in sorted(libraries):
        try:
            handler = ctypes.CDLL(library).TIFFSetErrorHandler
        except (OSError, AttributeError):
            continue
        handler.argtypes, handler.restype = [ctypes.c_void_p], ctypes.c_void_p
        handler(None)


def open_source(path: str | os.PathLike, nodata: float | None = None) -> RasterSource:
    """Check one input and describe it; every fault becomes an InputError naming the file."""
    path = Path(path)
    if not path.is_file():
        kind = special_kind(path) or ("a folder" if path.is_dir() else None)
        raise InputError(path, f"is {kind}, not a raster file" if kind else "no such file")
    try:
        with rasterio.open(path) as dataset:
            if dataset.crs is None or dataset.transform == Affine.identity():
                raise InputError(path, "the raster has no georeferencing (no CRS or geotransform)")
            bands = _data_bands(dataset)
            if not bands:
                raise InputError(path, "the raster has no colour band")
            tags = dataset.tags()
    except RasterioIOError as exc:
        raise InputError(path, f"not a raster that GDAL can read ({exc})") from exc
    source = RasterSource(path, epoch_from(path, tags), bands, nodata, SampleScaling())
    with source.open() as dataset:
        scaling = _scaling_for(dataset, bands, path)
    return RasterSource(path, source.epoch, bands, nodata, scaling)


def all_valid(dataset: DatasetReader) -> bool:
    """True when no band has a nodata value, alpha or mask: GDAL then calls every pixel valid."""
    return all(list(flags) == [MaskFlags.all_valid] for flags in dataset.mask_flag_enums)


def valid_pixel_bounds(source: RasterSource) -> tuple[float, float, float, float] | None:
    """Bounds (left, bottom, right, top) in the raster's CRS of its valid pixels, or None."""
    with source.open() as dataset:
        t = dataset.transform
        if all_valid(dataset):  # the probe would decode the whole file to learn nothing
            xs, ys = t @ (np.array([0, dataset.width]), np.array([0, dataset.height]))
            return (min(xs), min(ys), max(xs), max(ys))
        _, valid = _probe(dataset, source.bands)
        rows = np.flatnonzero(valid.any(axis=1))
        cols = np.flatnonzero(valid.any(axis=0))
        if rows.size == 0:
            return None
        sy = dataset.height / valid.shape[0]
        sx = dataset.width / valid.shape[1]
        xs, ys = t @ (np.array([cols[0], cols[-1] + 1]) * sx, np.array([rows[0], rows[-1] + 1]) * sy)
        return (min(xs), min(ys), max(xs), max(ys))
