"""pipelines/train_region.py --photos: the simulated camera from the real photos' EXIF."""

import math

import pytest

from benchmarks.regions import SHARED_DATA
from g2cl.pipeline.presets import photo_camera

BRIGHTON = SHARED_DATA / "brighton_uav"


@pytest.mark.shared_data
@pytest.mark.skipif(not BRIGHTON.is_dir(), reason=f"{BRIGHTON} is absent")
def test_camera_of_the_brighton_dji_photos():
    camera = photo_camera(BRIGHTON, 256)
    # By hand: the Phantom 3's EXIF says 20 mm (35 mm equivalent) on 4000 x 2250 pixels. The
    # 35 mm frame's diagonal is 43.27 mm; a 4:3 sensor's width is 4/5 of it, 34.62 mm, and the
    # 16:9 image keeps the full width: hfov = 2 atan(34.616 / (2 x 20)) = 81.75 degrees.
    assert camera["hfov_deg"] == pytest.approx(2 * math.degrees(math.atan(34.616 / 40)), abs=1e-9)
    assert camera["hfov_deg"] == pytest.approx(81.75, abs=0.01)
    assert camera["view_size"] == (256, 144)  # 256 x 2250 / 4000
