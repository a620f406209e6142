"""Rendering views of an orthophoto through a camera: one homography from image pixels to
orthophoto pixels per view, composed of

- the camera (:mod:`geotiles.camera`): image pixel -> ground metres in a local azimuthal
  equidistant frame centred on the location (ellipsoidal distances from the centre are exact
  there, so the footprint is in true ground metres whatever the orthophoto's CRS), and
- ground metres -> orthophoto pixel: the pyproj transform into the orthophoto's CRS followed by
  its geotransform, replaced by a least-squares affine fit over the views' footprints. Within
  100 m of the centre that fit is off by about 0.02 mm in UTM, 0.5 mm in EPSG:4326 at 28 deg and
  3 mm (EPSG:3857 units) at 60 deg N, where Mercator's scale changes fastest; it is checked at
  run time against ``MAX_AFFINE_ERROR_PX``.

The orthophoto is read once per location (and decimation), only over the window of its views'
footprints and decimated by GDAL (average) when it is much finer than the views, then sampled
bilinearly at every view pixel. :mod:`geotiles.simulate` and :mod:`geotiles.flight` render
their views here.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pyproj import CRS, Proj, Transformer
from rasterio.crs import CRS as RasterioCRS
from rasterio.enums import Resampling
from rasterio.io import DatasetReader
from rasterio.transform import Affine
from rasterio.windows import Window
from scipy import ndimage
from shapely.geometry import Polygon

from .appearance import Appearance, apply_appearance
from .camera import Camera, Pose, apply_homography, gsd_at_centre, homography_jacobian, image_to_ground
from .errors import InputError
from .geodesy import local_crs
from .image_effects import encode_jpeg
from .raster import RasterSource

# The local affine replacing the CRS transform must stay this close to the exact transform:
# a quarter pixel is below what bilinear sampling resolves.
MAX_AFFINE_ERROR_PX = 0.25
# Extra orthophoto pixels read around the footprint so bilinear sampling never runs off the read.
READ_MARGIN_PX = 2


def local_frame(lon: float, lat: float) -> Proj:
    """The ground metres around the location (:func:`geotiles.geodesy.local_crs`) as a Proj,
    which maps (east, north) arrays to lon/lat with ``inverse=True``."""
    return Proj(local_crs(lon, lat))


@lru_cache(maxsize=8)
def _lonlat_to(crs_wkt: str) -> Transformer:
    """One transformer per orthophoto CRS and process: building one takes milliseconds."""
    return Transformer.from_crs("EPSG:4326", CRS.from_wkt(crs_wkt), always_xy=True)


def local_ground_to_pixel(
    frame: Proj, crs: RasterioCRS, transform: Affine, reach_m: float, samples: int = 5
) -> tuple[np.ndarray, float]:
    """Affine (3x3) from local ground metres to raster (col, row) over [-reach, reach]^2, and its
    largest error in pixels, measured between the fitting points where a fit is worst."""
    lonlat_to_crs = _lonlat_to(crs.to_wkt())
    inverse = ~transform

    def exact(east, north):
        x, y = lonlat_to_crs.transform(*frame(east, north, inverse=True))
        col, row = inverse @ (np.asarray(x), np.asarray(y))
        return np.column_stack([col, row])

    ticks = np.linspace(-reach_m, reach_m, samples)
    east, north = (a.ravel() for a in np.meshgrid(ticks, ticks))
    coefficients, *_ = np.linalg.lstsq(
        np.column_stack([east, north, np.ones_like(east)]), exact(east, north), rcond=None
    )
    matrix = np.vstack([coefficients.T, [0.0, 0.0, 1.0]])
    between = (ticks[:-1] + ticks[1:]) / 2
    east, north = (a.ravel() for a in np.meshgrid(between, between))
    error = np.abs(apply_homography(matrix, np.column_stack([east, north])) - exact(east, north))
    return matrix, float(error.max())


def decimation(image_to_raster: np.ndarray, camera: Camera) -> int:
    """Whole orthophoto pixels per view pixel where the view is finest: GDAL averages that many
    into one before bilinear sampling, so a fine orthophoto does not alias."""
    points = np.vstack([camera.corners_px(), [[camera.width_px / 2, camera.height_px / 2]]])
    stretch = min(
        np.linalg.svd(homography_jacobian(image_to_raster, p), compute_uv=False).min()
        for p in points
    )
    return max(1, math.floor(stretch))


@dataclass
class Patch:
    """A decimated read: (rows, cols, 4) float32 of RGB in [0, 1] and validity (0 or 1), placed
    by the raster (col, row) of its corner and its read pixels per raster pixel."""

    stack: np.ndarray
    origin: tuple[int, int]
    scale: tuple[float, float]


def read_patch(dataset: DatasetReader, source: RasterSource, corners: np.ndarray,
               factor: int) -> Patch | None:
    """The bounding box of raster (col, row) ``corners``, clipped to the raster, decimated by
    ``factor``; None when it misses the raster."""
    margin = READ_MARGIN_PX * factor
    col0 = max(0, math.floor(corners[:, 0].min()) - margin)
    row0 = max(0, math.floor(corners[:, 1].min()) - margin)
    col1 = min(dataset.width, math.ceil(corners[:, 0].max()) + margin)
    row1 = min(dataset.height, math.ceil(corners[:, 1].max()) + margin)
    if col1 - col0 < 2 * factor or row1 - row0 < 2 * factor:
        return None
    window = Window(col0, row0, col1 - col0, row1 - row0)
    shape = (math.ceil(window.height / factor), math.ceil(window.width / factor))
    resampling = Resampling.average if factor > 1 else Resampling.nearest
    data = dataset.read(
        list(source.bands), window=window, out_shape=(len(source.bands), *shape),
        resampling=resampling,
    )
    # Averaged mask: any invalid orthophoto pixel under a read pixel makes it invalid.
    valid = dataset.dataset_mask(window=window, out_shape=shape, resampling=resampling) == 255
    rgb = source.scaling.apply(data)
    if rgb.shape[0] == 1:
        rgb = np.repeat(rgb, 3, axis=0)
    stack = np.empty((*shape, 4), dtype=np.float32)
    stack[..., :3] = np.moveaxis(rgb, 0, -1) / np.float32(255.0)
    stack[..., 3] = valid
    return Patch(stack, (col0, row0), (shape[1] / window.width, shape[0] / window.height))


def sample_patch(patch: Patch, image_to_raster: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear RGB at every view pixel centre, and where all four read pixels were valid."""
    cols, rows = np.meshgrid(np.arange(camera.width_px) + 0.5, np.arange(camera.height_px) + 0.5)
    at = apply_homography(image_to_raster, np.column_stack([cols.ravel(), rows.ravel()]))
    # Read pixel i has its centre at continuous coordinate i + 0.5 of the read grid.
    r = (at[:, 1] - patch.origin[1]) * patch.scale[1] - 0.5
    c = (at[:, 0] - patch.origin[0]) * patch.scale[0] - 0.5
    r0, c0 = np.floor(r).astype(np.intp), np.floor(c).astype(np.intp)
    n_rows, n_cols = patch.stack.shape[:2]
    inside = (r0 >= 0) & (c0 >= 0) & (r0 + 1 < n_rows) & (c0 + 1 < n_cols)
    r0, c0 = np.clip(r0, 0, n_rows - 2), np.clip(c0, 0, n_cols - 2)
    fr = np.clip(r - r0, 0.0, 1.0).astype(np.float32)[:, None]
    fc = np.clip(c - c0, 0.0, 1.0).astype(np.float32)[:, None]
    # np.take on flat indices gathers several times faster than 2-D fancy indexing.
    flat = patch.stack.reshape(-1, 4)
    at_top_left = r0 * n_cols + c0

    def gather(offset):
        return np.take(flat, at_top_left + offset, axis=0)

    top = gather(0) * (1 - fc) + gather(1) * fc
    bottom = gather(n_cols) * (1 - fc) + gather(n_cols + 1) * fc
    values = top * (1 - fr) + bottom * fr
    inside &= values[:, 3] > 1.0 - 1e-4
    shape = (camera.height_px, camera.width_px)
    return values[:, :3].reshape(*shape, 3), inside.reshape(shape)


def fill_invalid(image: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Invalid pixels take the colour of the nearest valid one: a smear, never a black hole."""
    if inside.all():
        return image
    _, (near_rows, near_cols) = ndimage.distance_transform_edt(~inside, return_indices=True)
    return image[near_rows, near_cols]



def _ground_to_raster(dataset, source: RasterSource, frame: Proj, reach_m: float) -> np.ndarray:
    matrix, error = local_ground_to_pixel(frame, dataset.crs, dataset.transform, reach_m)
    if error > MAX_AFFINE_ERROR_PX:
        raise InputError(
            source.path,
            f"its CRS bends by {error:.2f} px across one location's views; "
            "reproject the orthophoto to a local projected CRS (e.g. UTM)",
        )
    return matrix


@dataclass
class RenderedView:
    """One rendered view: RGB in [0, 1] (height, width, 3), where the orthophoto was valid, and
    the ground (east, north) metres of the image corners in the view's local frame."""

    image: np.ndarray
    inside: np.ndarray
    corners_m: np.ndarray

    @property
    def invalid_fraction(self) -> float:
        return 1.0 - float(self.inside.mean())


def render_views(source: RasterSource, camera: Camera, frame: Proj,
                 poses: list[Pose]) -> list[RenderedView | None]:
    """Render ``poses`` (relative to the centre of the local ``frame``) from the orthophoto;
    None for a view that misses the raster.

    Views that need the same decimation share one read of the orthophoto."""
    to_ground = [image_to_ground(camera, pose) for pose in poses]
    corners_m = [apply_homography(matrix, camera.corners_px()) for matrix in to_ground]
    reach = max(float(np.abs(c).max()) for c in corners_m) + 1.0
    with source.open() as dataset:
        ground_to_raster = _ground_to_raster(dataset, source, frame, reach)
        to_raster = [ground_to_raster @ matrix for matrix in to_ground]
        factors = [decimation(matrix, camera) for matrix in to_raster]
        patches = {
            factor: read_patch(dataset, source, np.vstack([
                apply_homography(matrix, camera.corners_px())
                for matrix, f in zip(to_raster, factors) if f == factor
            ]), factor)
            for factor in sorted(set(factors))
        }
    rendered = []
    for matrix, factor, corners in zip(to_raster, factors, corners_m):
        patch = patches[factor]
        if patch is None:
            rendered.append(None)
            continue
        image, inside = sample_patch(patch, matrix, camera)
        rendered.append(RenderedView(image, inside, corners))
    return rendered



def ortho_meta(source: RasterSource, epoch: str, nodata: float | None, settings: Any) -> dict:
    """What the index records of views rendered from ``source``: the orthophoto, its epoch
    label, the nodata value given for it and the settings (a dataclass) they were drawn with."""
    return {"ortho": str(source.path.resolve()), "epoch": epoch, "nodata": nodata,
            **dataclasses.asdict(settings)}


def save_view(view: RenderedView, appearance: Appearance, target: Path) -> None:
    """The view as a camera would have taken it (its invalid pixels filled, its ``appearance``
    applied), written as a JPEG to ``target``."""
    image = apply_appearance(fill_invalid(view.image, view.inside), appearance)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(encode_jpeg(image, appearance.jpeg_quality))


def view_record(relative: str, location_id: str, epoch: str, camera: Camera, pose: Pose,
                view: RenderedView, local: Proj, lonlat: tuple[float, float], **columns: Any) -> dict:
    """The index row of a saved view (image ``relative`` to the dataset) of ``location_id``,
    taken from ``pose`` in the ``local`` frame at ``lonlat``; ``columns`` adds to it. Its
    footprint, the view's corners on the ground, is under ``geometry``."""
    corner_lon, corner_lat = local(view.corners_m[:, 0], view.corners_m[:, 1], inverse=True)
    return {
        "tile_id": relative.removesuffix(".jpg"),
        "location_id": location_id,
        "platform": "uav",
        "scale": pd.NA,
        "epoch": epoch,
        "altitude_m": float(pose.altitude_m),
        "heading_deg": pose.heading_deg,
        "gsd_m": gsd_at_centre(camera, pose),
        "lon": float(lonlat[0]),
        "lat": float(lonlat[1]),
        "nodata_fraction": round(view.invalid_fraction, 6),
        "location": relative,
        **columns,
        "tilt_deg": pose.tilt_deg,
        "tilt_azimuth_deg": pose.tilt_azimuth_deg,
        "geometry": Polygon(np.column_stack([corner_lon, corner_lat])),
    }
