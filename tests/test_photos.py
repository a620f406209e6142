"""Drone photos as UAV views: pose parsing checked against PIL's EXIF parse, index joining."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyproj
import pytest
from click.testing import CliRunner
from PIL import Image
from shapely.geometry import Point

from benchmarks.regions import SHARED_DATA
from geotiles.cli import main
from geotiles.errors import InputError
from geotiles.geodesy import haversine_m
from geotiles.index import make_locations, make_tiles, read_index, write_index
from geotiles.photos import EQUIVALENT_FRAME_WIDTH_MM, ground_rectangle, read_pose

BRIGHTON = SHARED_DATA / "brighton_uav"
GEOD = pyproj.Geod(ellps="WGS84")


def pil_position(path: Path) -> tuple[float, float]:
    """Camera position straight from PIL's own GPS IFD rationals."""
    gps = Image.open(path).getexif().get_ifd(0x8825)
    lat = sum(float(part) / 60**k for k, part in enumerate(gps[2]))
    lon = sum(float(part) / 60**k for k, part in enumerate(gps[4]))
    return (-lon if gps[3] == "W" else lon), (-lat if gps[1] == "S" else lat)


def xmp_number(path: Path, name: str) -> float:
    """A drone-dji attribute read with a plain regular expression over the file's bytes."""
    match = re.search(rb'drone-dji:' + name.encode() + rb'="([^"]+)"', path.read_bytes())
    return float(match.group(1))


def dji_xmp(**values) -> bytes:
    attributes = " ".join(f'drone-dji:{key}="{value:+.2f}"' for key, value in values.items())
    return (
        '<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF '
        'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description '
        f'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" {attributes}/></rdf:RDF></x:xmpmeta>'
    ).encode()


def write_photo(path: Path, lon=None, lat=None, xmp: bytes | None = None, size=(80, 45)):
    """A small JPEG with EXIF written by PIL; no GPS IFD when lon/lat are None."""
    exif = Image.Exif()
    exif[0x8769] = {0xA405: 20, 0x9003: "2021:05:06 10:11:12"}
    if lon is not None:
        def dms(value):
            degrees, rest = divmod(abs(value) * 3600, 3600)
            minutes, seconds = divmod(rest, 60)
            return (degrees, minutes, round(seconds, 5))

        exif[0x8825] = {
            1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W", 4: dms(lon),
        }
    extra = {} if xmp is None else {"xmp": xmp}
    Image.new("RGB", size, (90, 120, 60)).save(path, exif=exif, **extra)
    return path


def grid_dataset(directory: Path, lon0: float, lat0: float, step_m=10.0, n=9) -> Path:
    """An index with an n x n grid of locations centred on (lon0, lat0), like `geotiles cut`."""
    offsets = (np.arange(n) - n // 2) * step_m
    east, north = np.meshgrid(offsets, offsets)
    east, north = east.ravel(), north.ravel()
    lon, lat, _ = GEOD.fwd(
        np.full(east.size, lon0), np.full(east.size, lat0),
        np.degrees(np.arctan2(east, north)), np.hypot(east, north),
    )
    ids = [f"L{i:03d}" for i in range(east.size)]
    records = [
        {"tile_id": f"{i}-s50", "location_id": i, "platform": "satellite", "scale": 50,
         "lon": x, "lat": y, "location": f"tiles/{i}.png"}
        for i, x, y in zip(ids, lon, lat)
    ]
    footprints = [ground_rectangle(x, y, 50, 50) for x, y in zip(lon, lat)]
    directory.mkdir(parents=True, exist_ok=True)
    write_index(directory, make_locations(ids, lon, lat), make_tiles(records, footprints), {})
    return directory


def test_ground_rectangle_has_true_ground_sides_and_faces_the_heading():
    lon, lat = 10.0, 60.0
    polygon = ground_rectangle(lon, lat, 40.0, 20.0, heading_deg=30.0)
    local = pyproj.Transformer.from_crs(
        "EPSG:4326", f"+proj=aeqd +lat_0={lat} +lon_0={lon} +ellps=WGS84", always_xy=True
    )
    x, y = local.transform(*np.array(polygon.exterior.coords[:4]).T)
    sides = np.hypot(np.diff(np.r_[x, x[0]]), np.diff(np.r_[y, y[0]]))
    np.testing.assert_allclose(sides, [20, 40, 20, 40], atol=1e-3)
    np.testing.assert_allclose([x.mean(), y.mean()], [0, 0], atol=1e-3)
    # edge 2 is the image top, 10 m along the heading; edge 1 its right side, 20 m to the right
    heading = np.radians(30)
    top = np.array([(x[1] + x[2]) / 2, (y[1] + y[2]) / 2])
    right = np.array([(x[0] + x[1]) / 2, (y[0] + y[1]) / 2])
    np.testing.assert_allclose(top, 10 * np.array([np.sin(heading), np.cos(heading)]), atol=1e-3)
    np.testing.assert_allclose(right, 20 * np.array([np.cos(heading), -np.sin(heading)]), atol=1e-3)


def test_synthetic_photo_pose_matches_what_was_written(tmp_path):
    photo = write_photo(
        tmp_path / "p.jpg", lon=-45.1190278, lat=-12.5034294,
        xmp=dji_xmp(RelativeAltitude=55.5, FlightYawDegree=-90.0), size=(80, 45),
    )
    pose = read_pose(photo)
    assert (pose.lon, pose.lat) == pytest.approx(pil_position(photo), abs=1e-9)
    assert (pose.lon, pose.lat) == pytest.approx((-45.1190278, -12.5034294), abs=1e-7)
    assert pose.height_above_ground_m == 55.5
    assert pose.heading_deg == 270.0  # no gimbal yaw: the airframe's, normalised to 0..360
    assert (pose.width_px, pose.height_px) == (80, 45)
    assert pose.date == "2021-05-06"
    width = 55.5 * 34.616 / 20
    assert pose.ground_size_m() == pytest.approx((width, width * 45 / 80))
    assert EQUIVALENT_FRAME_WIDTH_MM == pytest.approx(34.616)


def test_photo_without_gps_is_refused_with_its_name(tmp_path):
    photo = write_photo(tmp_path / "nogps.jpg")
    with pytest.raises(InputError, match="no GPS position") as caught:
        read_pose(photo)
    assert caught.value.path == str(photo)


def test_cli_skips_bad_photos_only_when_asked(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    dataset = grid_dataset(tmp_path / "ds", 7.0, 45.0)
    write_photo(photos / "good.jpg", lon=7.00003, lat=45.00002,
                xmp=dji_xmp(RelativeAltitude=40, GimbalYawDegree=10))
    write_photo(photos / "plain.jpg", lon=7.0001, lat=45.0)  # GPS but no DJI XMP
    write_photo(photos / "nogps.jpg")
    runner = CliRunner()
    refused = runner.invoke(main, ["photos", str(photos), "--out", str(dataset)])
    assert refused.exit_code == 1
    assert "nogps.jpg" in refused.output and "no GPS position" in refused.output
    assert read_index(dataset).uav().empty  # nothing half-written

    done = runner.invoke(main, ["photos", str(photos), "--out", str(dataset), "--skip-bad"])
    assert done.exit_code == 0, done.output
    assert "skipped" in done.output and "nogps.jpg" in done.output
    uav = read_index(dataset).uav().set_index("tile_id")
    assert sorted(uav.index) == ["photo_good", "photo_plain"]
    assert uav.loc["photo_good", "altitude_m"] == 40
    # without a height above ground the footprint is unknown: no geometry rather than a guess
    assert np.isnan(uav.loc["photo_plain", "altitude_m"])
    assert uav.geometry.loc["photo_plain"] is None

    again = runner.invoke(main, ["photos", str(photos), "--out", str(dataset), "--skip-bad"])
    assert again.exit_code == 1 and "--overwrite" in again.output
    replaced = runner.invoke(
        main, ["photos", str(photos), "--out", str(dataset), "--skip-bad", "--overwrite"]
    )
    assert replaced.exit_code == 0, replaced.output
    assert len(read_index(dataset).uav()) == 2


def test_photo_far_from_every_location_is_reported(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    dataset = grid_dataset(tmp_path / "ds", 7.0, 45.0)
    write_photo(photos / "far.jpg", lon=7.01, lat=45.0)  # ~790 m east of the 80 m wide grid
    result = CliRunner().invoke(
        main, ["photos", str(photos), "--out", str(dataset), "--max-offset", "100"]
    )
    assert result.exit_code == 1
    assert "far.jpg" in result.output and "outside the dataset" in result.output


@pytest.mark.shared_data
@pytest.mark.skipif(not BRIGHTON.is_dir(), reason=f"real drone photos absent ({BRIGHTON})")
def test_brighton_photos_join_the_index_at_their_true_positions(tmp_path):
    photos = sorted(BRIGHTON.glob("DJI_*.JPG"))
    assert len(photos) == 18
    for photo in photos:
        pose = read_pose(photo)
        assert (pose.lon, pose.lat) == pytest.approx(pil_position(photo), abs=1e-7)
        assert pose.height_above_ground_m == xmp_number(photo, "RelativeAltitude")
        assert pose.heading_deg == xmp_number(photo, "GimbalYawDegree") % 360

    # a 20 m grid over the site, so every photo falls between locations
    dataset = grid_dataset(tmp_path / "ds", -91.9940, 46.8426, step_m=20.0, n=11)
    result = CliRunner().invoke(main, ["photos", str(BRIGHTON), "--out", str(dataset)])
    assert result.exit_code == 0, result.output
    index = read_index(dataset)
    uav = index.uav().set_index("tile_id")
    assert len(uav) == 18
    locations = index.locations
    for photo in photos:
        row = uav.loc["photo_" + photo.stem]
        lon, lat = pil_position(photo)
        assert (row.lon, row.lat) == pytest.approx((lon, lat), abs=1e-7)
        distances = [haversine_m(lon, lat, x, y) for x, y in zip(locations.lon, locations.lat)]
        assert row.location_id == locations.location_id.iloc[int(np.argmin(distances))]
        assert row.offset_m == pytest.approx(min(distances), abs=1e-6)
        assert index.image_path(row.location) == photo.resolve()
        assert row.altitude_m == xmp_number(photo, "RelativeAltitude")
        assert row.geometry.contains(Point(lon, lat))
    # footprints: about 69 x 39 m each at 40 m above ground (the data README says ~65 x 37 m)
    areas = index.uav().to_crs(index.uav().estimate_utm_crs()).area
    assert areas.between(0.85 * 65 * 37, 1.25 * 65 * 37).all()


def test_a_photo_over_a_hole_of_the_map_is_kept_off_map_and_one_outside_the_region_refused(tmp_path):
    """A 10 m grid of 9 x 9 locations (80 m a side, 113 m across): a photo 60 m past its edge
    lies off the grid (farther than twice the spacing) but inside the region's extent: kept,
    flagged off_map, with a warning; one 400 m away is refused."""
    photos = tmp_path / "photos"
    photos.mkdir()
    dataset = grid_dataset(tmp_path / "ds", 7.0, 45.0)
    east_edge, _, _ = GEOD.fwd(7.0, 45.0, 90.0, 40.0)
    hole_lon, _, _ = GEOD.fwd(east_edge, 45.0, 90.0, 60.0)
    write_photo(photos / "over_hole.jpg", lon=hole_lon, lat=45.0)
    write_photo(photos / "on_map.jpg", lon=7.0, lat=45.0)
    result = CliRunner().invoke(main, ["photos", str(photos), "--out", str(dataset)])
    assert result.exit_code == 0, result.output
    assert "warning: 1 photo(s) lie farther than 20 m from every location" in result.stderr
    uav = read_index(dataset).uav().set_index("tile_id")
    assert uav.loc["photo_over_hole", "offset_m"] == pytest.approx(60.0, abs=0.5)
    assert bool(uav.loc["photo_over_hole", "off_map"]) and not bool(uav.loc["photo_on_map", "off_map"])

    far = tmp_path / "far"
    far.mkdir()
    far_lon, _, _ = GEOD.fwd(east_edge, 45.0, 90.0, 400.0)
    write_photo(far / "outside.jpg", lon=far_lon, lat=45.0)
    refused = CliRunner().invoke(main, ["photos", str(far), "--out", str(dataset)])
    assert refused.exit_code == 1
    assert "outside.jpg" in refused.output and "outside the dataset" in refused.output


def test_off_map_queries_are_counted_apart(tmp_path):
    """summarise's by_coverage block: the on-map and off-map queries' metrics, each the same as
    the metrics of that subset alone."""
    from g2cl.evaluation.summary import summarise

    locations = pd.DataFrame({"location_id": ["A", "B"], "lon": [7.0, 7.001], "lat": [45.0, 45.0]})
    gallery = pd.DataFrame({"tile_id": ["a", "b"], "location_id": ["A", "B"], "lon": [7.0, 7.001],
                            "lat": [45.0, 45.0], "scale": [50, 50], "epoch": ["", ""],
                            "location": ["a.jpg", "b.jpg"]})
    queries = pd.DataFrame({"query_id": ["q1", "q2", "q3"], "location_id": ["A", "B", "A"],
                            "lon": [7.0, 7.001, 7.0], "lat": [45.0] * 3, "altitude_m": [80.0] * 3,
                            "heading_deg": [0.0] * 3, "image": ["1", "2", "3"], "ap": [1.0, 1.0, 0.5],
                            "ap_scale_50": [1.0, 1.0, 0.5], "off_map": [False, False, True]})
    # q1, q2 find their location first; q3 (off the map) ranks the wrong one first.
    rankings = pd.DataFrame({"query_id": ["q1", "q1", "q2", "q2", "q3", "q3"],
                             "rank": [1, 2, 1, 2, 1, 2], "tile_id": ["a", "b", "b", "a", "b", "a"],
                             "location_id": ["A", "B", "B", "A", "B", "A"],
                             "score": [0.9, 0.1, 0.8, 0.2, 0.7, 0.3]})
    metrics = summarise(rankings, queries, gallery, locations, {"50": rankings})
    assert metrics["recall@1"] == pytest.approx(2 / 3)
    assert metrics["by_coverage"]["on_map"]["recall@1"] == 1.0
    assert metrics["by_coverage"]["off_map"]["recall@1"] == 0.0
    assert metrics["by_coverage"]["off_map"]["queries"] == 1
    plain = summarise(rankings, queries.drop(columns="off_map"), gallery, locations, {"50": rankings})
    assert "by_coverage" not in plain
