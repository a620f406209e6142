"""The real regions the ablation runs on, and how each one's inputs are made.

A region names its satellite epochs, the orthophoto the UAV views are rendered from, and the
tile and view geometry (a :class:`Preset` of ``pipelines/train_region.py``):

- ``banepa-xp``, cross-platform: UAV views from the 13 cm Banepa orthophoto, satellite tiles from
  a version of it made coarser and differently processed by :func:`satellite_version` (0.5 m in
  UTM, other colours, softer, JPEG-compressed, shifted by a small co-registration error).
- ``naip-xt``, cross-time: UAV views from the 2020 NAIP image of the North Dakota tile, satellite
  tiles from four other years (2009, 2012, 2015, 2018; June to September).
- ``zanzibar-xp``, made like ``banepa-xp`` from the Zanzibar A orthophoto: the region the pushed
  recipe is tuned on, so that banepa-xp's test locations are seen once, by the final run.

Neither touches ``../shared/data/holdout``.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rasterio
from PIL import Image, ImageFilter
from rasterio.warp import Resampling, calculate_default_transform, reproject

from geotiles.errors import InputError

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@dataclass(frozen=True)
class Region:
    name: str
    kind: str  # what separates the two platforms
    ortho: str  # relative to the shared data folder
    satellite: tuple[str, ...]  # idem; a name starting with "derived:" is made by satellite_version
    nodata: float | None
    preset: dict = field(default_factory=dict)  # Preset fields that differ from the default
    # Further Preset fields of the pushed recipe's dataset: same rasters, locations and split,
    # more simulated views per location.
    push_preset: dict = field(default_factory=lambda: dict(views_per_altitude=3))
    # Ablation budget fields that differ from ablation.ABLATION_BUDGET for this region.
    budget: dict = field(default_factory=dict)

    def inputs(self, work: Path) -> tuple[list[str], str]:
        """(satellite rasters, orthophoto), deriving the satellite version when needed."""
        ortho = SHARED_DATA / self.ortho
        if not ortho.is_file():
            raise InputError(ortho, "is missing: the ablation needs the shared data folder")
        rasters = []
        for name in self.satellite:
            if name.startswith("derived:"):
                target = work / name.split(":", 1)[1]
                if not target.is_file():
                    satellite_version(ortho, target, nodata=self.nodata)
                rasters.append(str(target))
            else:
                path = SHARED_DATA / name
                if not path.is_file():
                    raise InputError(path, "is missing: the ablation needs the shared data folder")
                rasters.append(str(path))
        return rasters, str(ortho)


REGIONS = {
    "banepa-xp": Region(
        name="banepa-xp",
        kind="cross-platform: 13 cm UAV orthophoto against a 0.5 m degraded satellite version",
        ortho="oam/banepa_13cm.tif",
        satellite=("derived:banepa_satellite_50cm.tif",),
        nodata=0.0,
        # 62 m at 0.5 m is 124 px, so 128 px tiles keep the satellite resolution.
        preset=dict(tile_px=128),
    ),
    "naip-xt": Region(
        name="naip-xt",
        kind="cross-time: views from NAIP 2020 against tiles from 2009, 2012, 2015 and 2018",
        ortho="naip_5m/m_4709963_se_14_1_20200831.tif",
        satellite=tuple(f"naip_5m/m_4709963_se_14_1_{date}.tif"
                        for date in ("20090818", "20120731", "20150926", "20180716")),
        nodata=None,  # NAIP files carry a nodata tag
        # 5 m pixels: a 300 m tile is 60 px. Views from 390-490 m keep the tile's ground size
        # (0.77 A of a north-up view, see Preset); 25 m jitter is the Banepa 5 m scaled up.
        preset=dict(size_m=300.0, spacing_m=150.0, tile_px=64, altitudes_m=(390.0, 440.0, 490.0),
                    view_size=(160, 120), jitter_m=25.0, buffer_m=300.0),
        # The tiles are 64 px: 80 px leaves MobileNetV2 the same 3 x 3 last feature map as 96 px
        # at 0.69 times the cost (64 px, a 2 x 2 map, halved Recall@1 in a first try).
        budget=dict(image_size=80),
    ),
    # Made like banepa-xp, for choosing the pushed recipe without looking at banepa-xp's test set.
    "zanzibar-xp": Region(
        name="zanzibar-xp",
        kind="cross-platform: 7 cm UAV orthophoto against a 0.5 m degraded satellite version",
        ortho="oam/zanzibar_A_7cm.tif",
        satellite=("derived:zanzibar_satellite_50cm.tif",),
        nodata=None,
        preset=dict(tile_px=128),
    ),
}


def satellite_version(ortho: str | os.PathLike, target: str | os.PathLike, *, nodata: float | None,
                      gsd_m: float = 0.5, shift_m: tuple[float, float] = (1.2, -0.8),
                      jpeg_quality: int = 50, seed: int = 0, process=None) -> Path:
    """A coarser, differently processed "satellite" raster of an orthophoto, written to ``target``.

    ``process(rgb, rng) -> uint8 RGB`` replaces the processing below (after the reprojection,
    before the shift) with another: benchmarks/robust.py makes a gap nobody tuned on with it.

    What changes, and why each is realistic for a satellite product against a drone mosaic:

    - resolution: area-averaged to ``gsd_m`` ground metres per pixel, reprojected into the UTM
      zone of the centre (another CRS and grid than the source);
    - optics and atmosphere: a Gaussian blur of 0.8 px, a haze that lifts the blacks and lowers
      contrast, a cooler white balance, less saturation, a gamma of 1.15;
    - sensor and product: Gaussian noise (sigma 3 of 255) and a JPEG round trip at
      ``jpeg_quality``;
    - co-registration: the georeferencing shifted by ``shift_m`` (east, north) metres.

    Empty areas stay empty: they are written as 0 with a nodata tag of 0, and valid pixels are
    kept at 1 or more. The file is written to a temporary name and renamed.
    """
    from pyproj import CRS

    target = Path(target)
    with rasterio.open(ortho) as src:
        west, south, east, north = rasterio.warp.transform_bounds(src.crs, "EPSG:4326", *src.bounds)
        lon, lat = (west + east) / 2, (south + north) / 2
        utm = CRS.from_dict({"proj": "utm", "zone": int((lon + 180) // 6) + 1,
                             "south": lat < 0, "datum": "WGS84"})
        utm = CRS.from_epsg(utm.to_epsg()) if utm.to_epsg() else utm
        transform, width, height = calculate_default_transform(
            src.crs, utm, src.width, src.height, *src.bounds, resolution=gsd_m)
        source = src.read(indexes=[1, 2, 3])
        valid_source = np.ones(source.shape[1:], np.uint8)
        if nodata is not None:
            valid_source = (source != nodata).any(axis=0).astype(np.uint8)
        pixels = np.zeros((3, height, width), np.float32)
        for band in range(3):
            reproject(source[band], pixels[band], src_transform=src.transform, src_crs=src.crs,
                      src_nodata=nodata, dst_transform=transform, dst_crs=utm, dst_nodata=0,
                      resampling=Resampling.average)
        coverage = np.zeros((height, width), np.float32)
        reproject(valid_source.astype(np.float32), coverage, src_transform=src.transform,
                  src_crs=src.crs, dst_transform=transform, dst_crs=utm, dst_nodata=0,
                  resampling=Resampling.average)
    valid = coverage > 0.5

    rgb = np.moveaxis(pixels, 0, -1)
    out = (_product_look if process is None else process)(rgb, np.random.default_rng(seed),
                                                          jpeg_quality)
    out = np.maximum(out, 1)
    out[~valid] = 0
    return _write_shifted(out, target, utm, transform, shift_m)


def _product_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int) -> np.ndarray:
    """The processing of :func:`satellite_version`'s docstring, on float RGB in 0..255."""
    blurred = Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8)).filter(ImageFilter.GaussianBlur(0.8))
    x = np.asarray(blurred, np.float32) / 255.0
    luma = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = luma[..., None] + 0.75 * (x - luma[..., None])  # less saturated
    x = x * np.array([0.94, 0.98, 1.06], np.float32)  # cooler white balance
    x = 0.08 + 0.85 * np.clip(x, 0, 1) ** 1.15  # gamma, haze lifts the blacks
    x = x * 255 + rng.normal(0, 3.0, x.shape).astype(np.float32)
    return jpeg_round_trip(x, jpeg_quality)


def jpeg_round_trip(x: np.ndarray, quality: int) -> np.ndarray:
    """uint8 RGB after a JPEG round trip of float RGB in 0..255."""
    buffer = io.BytesIO()
    Image.fromarray(np.clip(x, 0, 255).astype(np.uint8)).save(buffer, "JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB")).copy()


def _write_shifted(out: np.ndarray, target: Path, utm, transform, shift_m) -> Path:
    """``out`` written to ``target`` (temporary name, then renamed) with its georeferencing
    shifted by ``shift_m`` (east, north) metres."""
    shifted = rasterio.Affine(transform.a, transform.b, transform.c + shift_m[0],
                              transform.d, transform.e, transform.f + shift_m[1])
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(target.name + ".partial")
    height, width = out.shape[:2]
    profile = dict(driver="GTiff", width=width, height=height, count=3, dtype="uint8", crs=utm,
                   transform=shifted, nodata=0, tiled=True, blockxsize=256, blockysize=256,
                   compress="deflate")
    try:
        with rasterio.open(temporary, "w", **profile) as dst:
            dst.write(np.moveaxis(out, -1, 0))
        os.replace(temporary, target)
    finally:
        temporary.unlink(missing_ok=True)
    return target
