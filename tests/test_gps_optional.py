"""GPS is the truth, never a requirement: photos without EXIF GPS are localised and tracked
exactly as the same photos with it, and a frame that cannot be registered falls back to
retrieval without ending its track.

The real case: the Brighton DJI photos with their GPS directory removed from the EXIF (the
pixels, the XMP and the rest of the EXIF byte for byte as shot), against the same photos as
shot. The fixes of the two must be the same numbers: only the errors, which need the truth,
may differ.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from PIL import Image

from g2cl.cli import main
from geotiles.cli import main as geotiles_main
from geotiles.photo_pose import read_pose
from tests.test_data import make_dataset
from tests.test_photos import BRIGHTON, dji_xmp, write_photo

pytestmark = pytest.mark.usefixtures("one_thread")

# Every fourth photo of the flight: 5 photos, 28 s apart, enough for a track and quick.
PHOTOS = [f"DJI_00{k}.JPG" for k in range(18, 36, 4)]
_GPS_IFD = 0x8825
# What a fix is, in localise's and track's tables: equal with and without GPS.
LOCALISE_FIX = ["lon", "lat", "top1_tile_id", "confidence", "location_1", "score_1", "stage",
                "heading_deg", "altitude_m", "hfov_deg", "registered", "registered_lon",
                "registered_lat", "registered_failure", "fix_lon", "fix_lat"]
TRACK_FIX = ["frame_id", "time_s", "raw_lon", "raw_lat", "filtered_lon", "filtered_lat",
             "smoothed_lon", "smoothed_lat", "filtered_confidence", "smoothed_confidence",
             "source", "smoothed_stage", "heading_deg", "altitude_m", "registered", "registered_lon",
             "registered_lat", "registered_failure"]


def strip_gps(source: Path, target: Path) -> Path:
    """``source`` with the GPS directory gone from its EXIF: only the EXIF segment is written
    again (by Pillow, from the same EXIF less GPS); every other byte, the pixels and the XMP
    packet among them, is copied."""
    raw = source.read_bytes()
    with Image.open(source) as image:
        exif = image.getexif()
        exif.get_ifd(0x8769)  # loaded, so that it is written back
        del exif[_GPS_IFD]
        segment = exif.tobytes()
    start = 2  # after SOI
    while not (raw[start:start + 2] == b"\xff\xe1" and raw[start + 4:start + 10] == b"Exif\x00\x00"):
        start += 2 + int.from_bytes(raw[start + 2:start + 4], "big")
    end = start + 2 + int.from_bytes(raw[start + 2:start + 4], "big")
    target.write_bytes(raw[:start] + b"\xff\xe1" + (len(segment) + 2).to_bytes(2, "big")
                       + segment + raw[end:])
    return target


def model(folder: Path) -> Path:
    """An untrained MobileNetV2 at 32 px: the fixes are random, which is all a comparison of
    the two runs needs (any difference in what positioning reads would show)."""
    from tests.test_evaluate import random_checkpoint

    return random_checkpoint(folder / "model.pt")


@pytest.fixture(scope="module")
def brighton(tmp_path_factory):
    """The map (the site's orthophoto cut into 28 m tiles every 5 m), a model, and the photos
    as shot and with their GPS stripped, in folders of the same name."""
    if not BRIGHTON.is_dir():
        pytest.skip(f"real drone photos absent ({BRIGHTON})")
    root = tmp_path_factory.mktemp("brighton")
    result = CliRunner().invoke(geotiles_main, [
        "cut", str(BRIGHTON / "brighton_pointcloud_rgb_0p1m.tif"), "--size", "28", "--spacing",
        "5", "--tile-px", "128", "--scales", "1", "--max-nodata", "0.3", "--out",
        str(root / "data"), "-q"])
    assert result.exit_code == 0, result.output
    with_gps, without = root / "gps" / "flight", root / "no_gps" / "flight"
    with_gps.mkdir(parents=True)
    without.mkdir(parents=True)
    for name in PHOTOS:
        shutil.copyfile(BRIGHTON / name, with_gps / name)
        strip_gps(BRIGHTON / name, without / name)
    return {"data": root / "data", "model": model(root), "gps": with_gps, "no_gps": without}


@pytest.mark.shared_data
def test_the_stripped_photos_keep_everything_but_their_gps(brighton):
    for name in PHOTOS:
        shot, stripped = brighton["gps"] / name, brighton["no_gps"] / name
        with Image.open(shot) as a, Image.open(stripped) as b:
            assert not b.getexif().get_ifd(_GPS_IFD) and a.getexif().get_ifd(_GPS_IFD)
            assert a.info["xmp"] == b.info["xmp"]
            assert np.array_equal(np.asarray(a), np.asarray(b))
        truth, blind = read_pose(shot), read_pose(stripped, require_gps=False)
        assert blind.lon is None and blind.lat is None and blind.altitude_msl_m is None
        assert (blind.heading_deg, blind.height_above_ground_m, blind.focal_length_35mm,
                blind.taken_at) == (truth.heading_deg, truth.height_above_ground_m,
                                    truth.focal_length_35mm, truth.taken_at)
        with pytest.raises(Exception, match="no GPS position"):
            read_pose(stripped)  # `geotiles photos` places a photo by its GPS: still refused


def _run(args: list[str]) -> None:
    result = CliRunner().invoke(main, [*args, "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output


@pytest.mark.slow
@pytest.mark.shared_data
def test_localise_gives_the_same_fixes_without_gps(brighton, tmp_path):
    tables = {}
    for kind in ("gps", "no_gps"):
        out = tmp_path / f"{kind}.csv"
        _run(["localise", str(brighton[kind]), "--checkpoint", str(brighton["model"]),
              "--index", str(brighton["data"]), "--register", "--register-k", "8",
              "--out", str(out)])
        tables[kind] = pd.read_csv(out, keep_default_na=False, na_values={
            c: [""] for c in ("registered_lon", "registered_lat", "fix_lon", "fix_lat",
                              "error_m", "fix_error_m", "gps_lon", "gps_lat", "altitude_m",
                              "hfov_deg", "heading_deg")})
    shot, blind = tables["gps"], tables["no_gps"]
    assert len(shot) == len(PHOTOS)
    pd.testing.assert_frame_equal(shot[LOCALISE_FIX], blind[LOCALISE_FIX])
    # what registration and north-up read is the camera's own record, there without GPS
    assert np.isfinite(blind[["heading_deg", "altitude_m", "hfov_deg"]].to_numpy()).all()
    assert (blind["registered"] | (blind["registered_failure"] != "")).all()
    # GPS is the truth only: the errors exist where it does
    assert np.isfinite(shot["error_m"]).all()
    assert (np.isfinite(shot["fix_error_m"]) == (shot["stage"] != "none")).all()
    assert blind[["gps_lon", "gps_lat", "error_m", "fix_error_m"]].isna().all().all()


@pytest.mark.slow
@pytest.mark.shared_data
def test_track_photos_gives_the_same_fixes_without_gps(brighton, tmp_path):
    tracks, metrics = {}, {}
    for kind in ("gps", "no_gps"):
        out = tmp_path / kind
        _run(["track", "--checkpoint", str(brighton["model"]), "--index", str(brighton["data"]),
              "--photos", str(brighton[kind]), "--register", "--register-k", "8",
              "--max-speed", "4", "--out", str(out)])
        tracks[kind] = pd.read_csv(out / "track.csv", keep_default_na=False,
                                   na_values={c: [""] for c in TRACK_FIX + ["true_lon", "true_lat"]
                                              if c not in ("frame_id", "source",
                                                           "registered_failure")})
        metrics[kind] = json.loads((out / "metrics.json").read_text())
    shot, blind = tracks["gps"], tracks["no_gps"]
    assert shot["frame_id"].tolist() == PHOTOS  # EXIF time order, which needs no GPS either
    pd.testing.assert_frame_equal(shot[TRACK_FIX], blind[TRACK_FIX])
    assert np.isfinite(shot[["true_lon", "true_lat"]].to_numpy()).all()
    assert blind[["true_lon", "true_lat"]].isna().all().all()
    assert set(metrics["gps"]["sequences"]) == {"flight"} and metrics["no_gps"]["sequences"] == {}
    assert metrics["gps"]["registration"] == {
        **metrics["no_gps"]["registration"],
        "median_ms_per_frame": metrics["gps"]["registration"]["median_ms_per_frame"]}


# --- photos and frames made here: no shared data needed ------------------------------------------


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A tiny index whose UAV views are 128 px, and a model."""
    root = tmp_path_factory.mktemp("small")
    return {"data": make_dataset(root / "data", image_px=128), "model": model(root)}


def untimed_photo(path: Path, heading_deg: float, colour: tuple[int, int, int]) -> Path:
    """A DJI-style photo of a GPS-denied flight on a camera without a clock: no GPS, no time;
    its lens (EXIF) and its height and heading (XMP) only."""
    exif = Image.Exif()
    exif[0x8769] = {0xA405: 24}
    Image.new("RGB", (160, 120), colour).save(
        path, exif=exif, xmp=dji_xmp(RelativeAltitude=80, GimbalYawDegree=heading_deg))
    return path


def test_photos_without_gps_or_time_are_tracked_by_interval(small, tmp_path):
    flight = tmp_path / "flight"
    flight.mkdir()
    for k in range(3):
        untimed_photo(flight / f"p{k}.jpg", 30.0 * k, (60 + 40 * k, 90, 120))
    args = ["track", "--checkpoint", str(small["model"]), "--index", str(small["data"]),
            "--photos", str(flight), "--device", "cpu", "-q"]
    refused = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "refused")])
    assert refused.exit_code == 1 and "no EXIF DateTimeOriginal" in refused.output
    assert "give an interval" in refused.output and not (tmp_path / "refused").exists()
    result = CliRunner().invoke(main, [*args, "--interval", "2", "--out", str(tmp_path / "t")])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(tmp_path / "t" / "track.csv")
    assert table["time_s"].tolist() == [0.0, 2.0, 4.0]
    assert table["heading_deg"].tolist() == [0.0, 30.0, 60.0]  # the compass, not the GPS
    assert table["altitude_m"].tolist() == [80.0] * 3
    assert table[["true_lon", "true_lat"]].isna().all().all()
    assert np.isfinite(table[["smoothed_lon", "smoothed_lat"]].to_numpy()).all()
    metrics = json.loads((tmp_path / "t" / "metrics.json").read_text())
    assert metrics["frames"] == 3 and metrics["sequences"] == {}  # no truth, no errors


def test_localise_reads_a_photo_without_gps_like_one_with_it(small, tmp_path):
    """The same picture and camera record, once with GPS and once without: the same fix; the
    error only where the GPS is."""
    blind = write_photo(tmp_path / "blind.jpg", xmp=dji_xmp(RelativeAltitude=80,
                                                            GimbalYawDegree=10), size=(160, 120))
    seen = write_photo(tmp_path / "seen.jpg", lon=10.0004, lat=45.0002,
                       xmp=dji_xmp(RelativeAltitude=80, GimbalYawDegree=10), size=(160, 120))
    out = tmp_path / "fixes.csv"
    result = CliRunner().invoke(main, ["localise", str(blind), str(seen), "--checkpoint",
                                       str(small["model"]), "--index", str(small["data"]),
                                       "--out", str(out), "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(out)
    columns = ["lon", "lat", "confidence", "location_1", "score_1", "heading_deg", "altitude_m",
               "hfov_deg"]
    assert table.loc[0, columns].tolist() == table.loc[1, columns].tolist()
    assert table.loc[0, "heading_deg"] == 10.0 and table.loc[0, "altitude_m"] == 80.0
    assert np.isnan(table.loc[0, "error_m"]) and np.isfinite(table.loc[1, "error_m"])


def test_a_frame_too_small_to_register_falls_back_to_retrieval(small, tmp_path):
    """One frame of 20 x 20 px among frames that can be registered: its row says it was not
    registered and why, its position is retrieval's, and the track goes on to the end."""
    data = small["data"]
    frames = tmp_path / "frames"
    frames.mkdir()
    with Image.open(data / "L006_uav_80.jpg") as image:
        image.crop((40, 40, 60, 60)).save(frames / "tiny.jpg")
    for name in ("L005_uav_80.jpg", "L007_uav_80.jpg"):
        shutil.copyfile(data / name, frames / name)
    csv = tmp_path / "frames.csv"
    csv.write_text("path,time_s,heading_deg,altitude_m\nframes/L005_uav_80.jpg,0,0,80\n"
                   "frames/tiny.jpg,2,0,80\nframes/L007_uav_80.jpg,4,0,80\n")
    out = tmp_path / "track"
    result = CliRunner().invoke(main, ["track", "--checkpoint", str(small["model"]), "--index",
                                       str(data), "--frames", str(csv), "--register", "--out",
                                       str(out), "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(out / "track.csv", keep_default_na=False)
    assert table["frame_id"].tolist() == ["frames/L005_uav_80.jpg", "frames/tiny.jpg",
                                          "frames/L007_uav_80.jpg"]
    tiny = table.iloc[1]
    assert tiny["registered"] in (False, "False") and tiny["source"] == "retrieval"
    assert tiny["registered_failure"].startswith("view of ") and (
        "too small to register (at least 32 px a side)" in tiny["registered_failure"])
    assert (table["registered_failure"].iloc[[0, 2]] != tiny["registered_failure"]).all()
    assert json.loads((out / "metrics.json").read_text())["frames"] == 3

    fixes = tmp_path / "fixes.csv"
    result = CliRunner().invoke(main, ["localise", str(frames / "tiny.jpg"), "--heading", "0",
                                       "--checkpoint", str(small["model"]), "--index", str(data),
                                       "--register", "--out", str(fixes), "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    row = pd.read_csv(fixes).iloc[0]
    # Neither registered nor calibrated: no fix, the retrieval's guess kept apart.
    assert not row["registered"] and row["stage"] == "none"
    assert np.isnan(row["fix_lon"]) and np.isfinite(row["lon"])
    assert "too small to register" in row["registered_failure"]
