"""The real regions the ablation runs on, and how each one's inputs are made.

A region names its satellite epochs, the orthophoto the UAV views are rendered from, and the
tile and view geometry (a :class:`Preset` of ``pipelines/train_region.py``):

- ``banepa-xp``, cross-platform: UAV views from the 13 cm Banepa orthophoto, satellite tiles from
  a version of it made coarser and differently processed by :func:`satellite_version`
  (``geotiles degrade``: 0.5 m in UTM, other colours, softer, JPEG-compressed, shifted by a small
  co-registration error).
- ``naip-xt``, cross-time: UAV views from the 2020 NAIP image of the North Dakota tile, satellite
  tiles from four other years (2009, 2012, 2015, 2018; June to September).
- ``zanzibar-xp``, made like ``banepa-xp`` from the Zanzibar A orthophoto: the region the pushed
  recipe is tuned on, so that banepa-xp's test locations are seen once, by the final run.

Neither touches ``../shared/data/holdout``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from geotiles.degrade import DegradeSettings, degrade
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
                      jpeg_quality: int = 50, seed: int = 0) -> Path:
    """The "satellite" raster of a cross-platform region, written to ``target``.

    ``geotiles degrade`` with its default look (0.5 m in the UTM zone of the centre, blur 0.8
    px, less saturation, a cooler white balance, gamma 1.15 with lifted blacks, noise 3 of 255,
    JPEG 50) and a co-registration error of ``shift_m`` (east, north) metres.
    """
    settings = DegradeSettings(gsd_m=gsd_m, shift_m=shift_m, jpeg_quality=jpeg_quality, seed=seed)
    return degrade(ortho, target, settings, nodata=nodata).path
