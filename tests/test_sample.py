"""sample/flight is what sample/make_flight.py makes: the same poses, times and pixels (up to JPEG
re-encoding), each photo read back as a drone photo with a heading and a time."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
from PIL import Image

from geotiles.photo_pose import find_photos, read_pose

SAMPLE = Path(__file__).resolve().parents[1] / "sample"


def test_the_shipped_flight_is_what_its_script_makes(tmp_path):
    spec = importlib.util.spec_from_file_location("make_flight", SAMPLE / "make_flight.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(str(SAMPLE / "banepa_sample.tif"), str(tmp_path / "flight"))

    shipped, made = find_photos(SAMPLE / "flight"), find_photos(tmp_path / "flight")
    assert [p.name for p in shipped] == [p.name for p in made] and len(shipped) == 15
    times = []
    for old, new in zip(shipped, made, strict=True):
        before, after = read_pose(old), read_pose(new)
        assert (before.lon, before.lat, before.heading_deg, before.taken_at) == \
            (after.lon, after.lat, after.heading_deg, after.taken_at)
        assert before.height_above_ground_m > 80 and before.focal_length_35mm == 24
        times.append(before.taken_at)
        difference = np.abs(np.asarray(Image.open(old), float) - np.asarray(Image.open(new), float))
        assert difference.mean() < 2.0
    assert times == sorted(times) and len(set(times)) == len(times)
