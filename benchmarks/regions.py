"""Every region the benchmarks run on, how each one's inputs are made, and where the shared data is.

A region names its satellite epochs, the orthophoto the UAV views are rendered from, and the
tile and view geometry (a :class:`Preset` of ``pipelines/train_region.py``):

- ``banepa-xp``, cross-platform: UAV views from the 13 cm Banepa orthophoto, satellite tiles from
  a version of it made coarser and differently processed by :func:`satellite_version`
  (``geotiles degrade``: 0.5 m in UTM, other colours, softer, JPEG-compressed, shifted by a small
  co-registration error). Its flights (bench_track) and the exploratory ones are here too.
- ``naip-xt``, cross-time: UAV views from the 2020 NAIP image of the North Dakota tile, satellite
  tiles from four other years (2009, 2012, 2015, 2018; June to September).
- ``zanzibar-xp``, made like ``banepa-xp`` from the Zanzibar A orthophoto: the region the pushed
  recipe is tuned on, so that banepa-xp's test locations are seen once, by the final run.
- ``banepa-ss``, same source: views and tiles both from the 13 cm Banepa orthophoto.
- ``brighton``: the 18 real DJI photos (EXIF GPS as truth) against the site's point-cloud
  orthophoto, the README's Brighton recipe.
- The unseen looks of the robustness study (``benchmarks/robust.py``): ``banepa-ux``, ``-hx``,
  ``-mx``, ``-px``, ``-sx``, ``-wx``, ``-ax``, ``-ox``, the Banepa views against a satellite
  version made by a look of ``benchmarks/looks.py``, and ``banepa-rx``, the resolution alone.

None touches ``../shared/data/holdout``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from geotiles.degrade import DegradeSettings, degrade
from geotiles.errors import InputError

from .looks import (
    Look,
    archive_look,
    harsh_look,
    mosaic_look,
    ortho_look,
    pansharp_look,
    seasonal_look,
    unseen_look,
    wet_look,
)

REPO = Path(__file__).resolve().parents[1]
# The data every workplace shares, beside the repository; the tests read it from here too.
SHARED_DATA = REPO.parent / "shared" / "data"
# The small raster shipped in the repository (the quick pipeline's and several benchmarks').
SAMPLE = REPO / "sample" / "banepa_sample.tif"
# The co-registration error of the cross-platform regions' satellite versions (east, north), m.
SATELLITE_SHIFT_M = (1.2, -0.8)


@dataclass(frozen=True)
class Region:
    name: str
    kind: str  # what separates the two platforms
    ortho: str  # relative to the shared data folder
    # idem; a name starting with "derived:" is made by ``look``, or else by satellite_version
    satellite: tuple[str, ...]
    nodata: float | None
    preset: dict = field(default_factory=dict)  # Preset fields that differ from the default
    # Further Preset fields of the pushed recipe's dataset: same rasters, locations and split,
    # more simulated views per location.
    push_preset: dict = field(default_factory=lambda: dict(views_per_altitude=3))
    # Ablation budget fields that differ from ablation.ABLATION_BUDGET for this region.
    budget: dict = field(default_factory=dict)
    look: Look | None = None  # what makes the "derived:" satellite raster, if not satellite_version
    photos: str | None = None  # real drone photos (folder, relative to the shared data folder)
    # Simulated flights (bench_track): the `geotiles fly` settings of both patterns and the
    # filter's top speed.
    flights: dict | None = None
    # Ground sampling of the derived satellite version (satellite_version), m.
    satellite_gsd_m: float = 0.5

    def inputs(self, work: Path) -> tuple[list[str], str]:
        """(satellite rasters, orthophoto), deriving the satellite version when needed."""
        ortho = SHARED_DATA / self.ortho
        if not ortho.is_file():
            raise InputError(ortho, "is missing: the ablation needs the shared data folder")
        rasters = []
        for name in self.satellite:
            if name.startswith("derived:"):
                target = work / name.split(":", 1)[1]
                if self.look is not None:
                    self.look.make(ortho, target, self.nodata)
                elif not target.is_file():
                    satellite_version(ortho, target, nodata=self.nodata,
                                      gsd_m=self.satellite_gsd_m)
                rasters.append(str(target))
            else:
                path = SHARED_DATA / name
                if not path.is_file():
                    raise InputError(path, "is missing: the ablation needs the shared data folder")
                rasters.append(str(path))
        return rasters, str(ortho)

    @property
    def map_shift_m(self) -> tuple[float, float] | None:
        """(east, north) metres by which the region's map is shifted by design, or None."""
        if self.look is not None:
            return self.look.shift_m
        if any(name.startswith("derived:") for name in self.satellite):
            return SATELLITE_SHIFT_M
        return None


def satellite_version(ortho: str | os.PathLike, target: str | os.PathLike, *, nodata: float | None,
                      gsd_m: float = 0.5, shift_m: tuple[float, float] = SATELLITE_SHIFT_M,
                      jpeg_quality: int = 50, seed: int = 0) -> Path:
    """The "satellite" raster of a cross-platform region, written to ``target``.

    ``geotiles degrade`` with its default look (0.5 m in the UTM zone of the centre, blur 0.8
    px, less saturation, a cooler white balance, gamma 1.15 with lifted blacks, noise 3 of 255,
    JPEG 50) and a co-registration error of ``shift_m`` (east, north) metres.
    """
    settings = DegradeSettings(gsd_m=gsd_m, shift_m=shift_m, jpeg_quality=jpeg_quality, seed=seed)
    return degrade(ortho, target, settings, nodata=nodata).path


BANEPA_ORTHO = "oam/banepa_13cm.tif"
BRIGHTON_ORTHO = "brighton_uav/brighton_pointcloud_rgb_0p1m.tif"


def _flights(altitude_m: float, noise_m: float, view_px: tuple[int, int], speed_m_s: float,
             interval_s: float, surveys: tuple[int, float, float], paths: tuple[int, int],
             max_speed_m_s: float) -> dict:
    """A region's flights inside its test split: lawnmower surveys (``surveys``: flights, leg
    length, leg spacing; 3 legs, seed 100) and random paths (``paths``: flights, frames; seed 101),
    fitted to its test blocks and camera; the seeds are not those the filter's settings were
    looked at with."""
    common = dict(altitude_m=altitude_m, altitude_noise_m=noise_m, width_px=view_px[0],
                  height_px=view_px[1], speed_m_s=speed_m_s, frame_interval_s=interval_s,
                  split="test")
    flights, leg_length_m, leg_spacing_m = surveys
    return dict(common=common,
                lawnmower=dict(flights=flights, legs=3, leg_length_m=leg_length_m,
                               leg_spacing_m=leg_spacing_m, seed=100),
                random=dict(flights=paths[0], frames=paths[1], seed=101),
                max_speed_m_s=max_speed_m_s)


def _look_region(name: str, file: str, kind: str, look: Look) -> Region:
    """The 13 cm Banepa orthophoto's views against a satellite version of it made by ``look``."""
    return Region(name=name, kind=kind, ortho=BANEPA_ORTHO, satellite=(f"derived:{file}",),
                  nodata=0.0, preset=dict(tile_px=128), look=look)


def _massgis_region(name: str, file: str, what: str) -> Region:
    """A MassGIS 1 m aerial of suburban Boston: views rendered from it, tiles from a satellite
    version of it at the same 1 m. 0.77 A of a view from 156-196 m is the 120 m tile."""
    return Region(
        name=name,
        kind=f"cross-platform: views from a 1 m MassGIS aerial ({what}) against a degraded 1 m "
             "satellite version",
        ortho=f"massgis_1m/{file}.tif", satellite=(f"derived:{file}_satellite_1m.tif",),
        nodata=None,  # both files carry nodata 255
        preset=dict(size_m=120.0, spacing_m=60.0, tile_px=128, altitudes_m=(156.0, 176.0, 196.0),
                    view_size=(160, 120), jitter_m=10.0, buffer_m=120.0),
        # 22-23 training locations with views: batches of 16 pairs give 2-3 steps an epoch.
        budget=dict(batch_size=16),
        satellite_gsd_m=1.0)


_REGIONS = [
    Region(
        name="banepa-xp",
        kind="cross-platform: 13 cm UAV orthophoto against a 0.5 m degraded satellite version",
        ortho=BANEPA_ORTHO,
        satellite=("derived:banepa_satellite_50cm.tif",),
        nodata=0.0,
        # 62 m at 0.5 m is 124 px, so 128 px tiles keep the satellite resolution.
        preset=dict(tile_px=128),
        # The test blocks are 80-140 m across; the preset's altitudes and view size.
        flights=_flights(90.0, 2.0, (256, 192), 5.0, 2.0, surveys=(6, 80.0, 20.0), paths=(6, 15),
                         max_speed_m_s=15.0),
    ),
    Region(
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
        flights=_flights(440.0, 10.0, (160, 120), 15.0, 5.0, surveys=(4, 450.0, 150.0),
                         paths=(4, 12), max_speed_m_s=20.0),
    ),
    # Made like banepa-xp, for choosing the pushed recipe without looking at banepa-xp's test set.
    Region(
        name="zanzibar-xp",
        kind="cross-platform: 7 cm UAV orthophoto against a 0.5 m degraded satellite version",
        ortho="oam/zanzibar_A_7cm.tif",
        satellite=("derived:zanzibar_satellite_50cm.tif",),
        nodata=None,
        preset=dict(tile_px=128),
    ),
    # The base model's further development regions (benchmarks/base_recipe.py).
    _massgis_region("massgis-xp", "22978945_15", "8-bit"),
    _massgis_region("massgis16-xp", "23429155_15", "16-bit samples"),
    Region(
        name="banepa-ss",
        kind="same source: UAV views and satellite tiles both from the 13 cm Banepa orthophoto",
        ortho=BANEPA_ORTHO, satellite=(BANEPA_ORTHO,), nodata=0.0),
    # The README's Brighton recipe: the point-cloud orthophoto is 60% empty, so tiles are small
    # and may be partly empty; the photos are the queries, the simulated views only train.
    Region(
        name="brighton",
        kind="real DJI photos (EXIF GPS as truth) against the site's point-cloud orthophoto",
        ortho=BRIGHTON_ORTHO, satellite=(BRIGHTON_ORTHO,), nodata=None,
        preset=dict(size_m=28.0, spacing_m=5.0, tile_px=128, altitudes_m=(35.0, 40.0, 45.0),
                    hfov_deg=81.0, view_size=(256, 144), max_invalid=0.3, buffer_m=10.0,
                    test_fraction=0.2),
        budget=dict(epochs=20, batch_size=16, image_size=128),
        photos="brighton_uav"),
    # The robustness study's unseen looks: Look(GSD m, shift (east, north) m, JPEG, seed, look).
    _look_region("banepa-ux", "banepa_unseen_70cm.tif",
                 "cross-platform, unseen look: 13 cm UAV orthophoto against a 0.7 m satellite "
                 "version no recipe was tuned on",
                 Look(0.7, (-1.5, 1.0), 40, 13,
                      lambda rgb, rng, quality, valid: unseen_look(rgb, rng, quality))),
    _look_region("banepa-hx", "banepa_harsh_100cm.tif",
                 "cross-platform, harsh unseen look: 13 cm UAV orthophoto against a hazy, "
                 "desaturated 1.0 m satellite version, JPEG 20",
                 Look(1.0, (2.0, -1.5), 20, 14, harsh_look)),
    _look_region("banepa-mx", "banepa_mosaic_120cm.tif",
                 "cross-platform, third unseen look: 13 cm UAV orthophoto against a 1.2 m mosaic "
                 "of strips of other colours, flat and over-sharpened, JPEG 25",
                 Look(1.2, (-2.5, 1.0), 25, 15, mosaic_look)),
    _look_region("banepa-px", "banepa_pansharp_100cm.tif",
                 "cross-platform, fourth unseen look: 13 cm UAV orthophoto against a 1.0 m "
                 "pan-sharpened product of other bands, its colour 4 m, under an illumination "
                 "gradient, JPEG 30",
                 Look(1.0, (1.0, 2.5), 30, 16, pansharp_look)),
    _look_region("banepa-sx", "banepa_season_90cm.tif",
                 "cross-platform and cross-season, fifth unseen look: 13 cm UAV orthophoto "
                 "against a 0.9 m product of a dry season under scattered cloud, JPEG 35",
                 Look(0.9, (-1.0, -2.0), 35, 17, seasonal_look)),
    _look_region("banepa-wx", "banepa_wet_110cm.tif",
                 "cross-platform and cross-season, sixth unseen look: 13 cm UAV orthophoto "
                 "against a 1.1 m pushbroom product of the wet season under uneven valley haze, "
                 "JPEG 30",
                 Look(1.1, (1.5, -1.0), 30, 18, wet_look)),
    _look_region("banepa-ax", "banepa_archive_80cm.tif",
                 "cross-platform and cross-time, seventh unseen look: 13 cm UAV orthophoto "
                 "against a 0.8 m archive mosaic of vignetted film frames, faded and grainy, "
                 "JPEG 35",
                 Look(0.8, (-2.0, -0.5), 35, 19, archive_look)),
    _look_region("banepa-ox", "banepa_dusty_90cm.tif",
                 "cross-platform and cross-season, eighth unseen look: 13 cm UAV orthophoto "
                 "against a 0.9 m dusty product on a coarse terrain model, over-exposed and "
                 "posterised, JPEG 40",
                 Look(0.9, (0.5, 2.0), 40, 20, ortho_look)),
    # banepa-wx's resolution and shift with no look at all: what the coarser map alone costs.
    _look_region("banepa-rx", "banepa_plain_110cm.tif",
                 "cross-platform, resolution only: 13 cm UAV orthophoto against itself "
                 "area-averaged to 1.1 m and shifted as banepa-wx is, with no other change",
                 Look(1.1, (1.5, -1.0), 100, 0, lambda rgb, rng, quality, valid: rgb)),
]
REGIONS = {region.name: region for region in _REGIONS}
# The robustness study's looks, in the order its tables list them.
LOOKS = tuple(region.name for region in _REGIONS if region.look is not None)

# The flights the tracking filter's falloff and estimate radius were chosen on (banepa-xp, made
# before the benchmark's, with these settings; bench_track --parts explore).
EXPLORE_FLIGHTS = [
    dict(pattern="lawnmower", flights=3, legs=3, leg_length_m=80.0, leg_spacing_m=20.0, seed=0,
         split="test"),
    dict(pattern="random", flights=2, frames=12, speed_m_s=4.0, seed=1, split="test"),
    dict(pattern="lawnmower", flights=6, legs=3, leg_length_m=80.0, leg_spacing_m=20.0, seed=2,
         **REGIONS["banepa-xp"].flights["common"]),
    dict(pattern="random", flights=6, frames=15, seed=3, **REGIONS["banepa-xp"].flights["common"]),
]
