"""How sample/flight/ was made: one simulated survey over the embedded sample, saved as photos.

    python sample/make_flight.py sample/banepa_sample.tif sample/flight

The frames are rendered from banepa_sample.tif itself by `geotiles fly` (a lawnmower survey of
2 legs, 90 m above ground, a frame every 2 s at 5 m/s, nadir: no tilt) and written as JPEG
photos with the metadata a DJI camera writes: EXIF GPS (the frame's true position), the time
taken (2 s apart), the 35 mm-equivalent focal length of a 72-degree lens, and the DJI XMP height
above ground and gimbal yaw (the frame's heading). They stand in for a folder of real photos in
the README's quick start; as views of the map's own orthophoto they show the commands, not the
accuracy on a real flight.
"""

from __future__ import annotations

import math
import sys
import tempfile
from datetime import datetime, timedelta
from pathlib import Path

from PIL import Image

from geotiles.cut import CutOptions, cut
from geotiles.flight import FlightConfig, fly
from geotiles.index import read_index

START = datetime(2026, 12, 24, 10, 0, 0)
FOCAL_35MM = 24  # 2 atan(34.6 / (2 x 24)) = 71.6 degrees, the simulated camera's 72


def _dms(value: float) -> tuple[float, float, float]:
    degrees, rest = divmod(abs(value) * 3600, 3600)
    minutes, seconds = divmod(rest, 60)
    return (degrees, minutes, round(seconds, 4))


def _xmp(height_m: float, yaw_deg: float) -> bytes:
    yaw = (yaw_deg + 180.0) % 360.0 - 180.0  # DJI writes yaw in (-180, 180]
    return ('<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF '
            'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description '
            'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" '
            f'drone-dji:RelativeAltitude="+{height_m:.2f}" drone-dji:GimbalYawDegree="{yaw:+.2f}" '
            f'drone-dji:FlightYawDegree="{yaw:+.2f}"/></rdf:RDF></x:xmpmeta>').encode()


def save_photo(frame: Path, target: Path, lon: float, lat: float, time_s: float,
               height_m: float, heading_deg: float) -> None:
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = "simulated", "geotiles fly"
    taken = (START + timedelta(seconds=time_s)).strftime("%Y:%m:%d %H:%M:%S")
    exif[0x8769] = {0x9003: taken, 0xA405: FOCAL_35MM}
    exif[0x8825] = {1: "N" if lat >= 0 else "S", 2: _dms(lat), 3: "E" if lon >= 0 else "W", 4: _dms(lon)}
    with Image.open(frame) as image:
        image.convert("RGB").save(target, quality=90, exif=exif, xmp=_xmp(height_m, heading_deg))


def main(ortho: str, out: str) -> None:
    target = Path(out)
    target.mkdir(parents=True, exist_ok=False)
    with tempfile.TemporaryDirectory() as work:
        data = Path(work) / "data"
        cut([Path(ortho)], data, CutOptions(scales=1, spacing_m=20, size_m=62, tile_px=64))
        fly(ortho, data, FlightConfig(legs=2, leg_length_m=60, leg_spacing_m=20, altitude_m=90,
                                      altitude_noise_m=1.0, max_tilt_deg=0.0, seed=0))
        frames = read_index(data).uav().sort_values("frame")
        for row in frames.itertuples():
            assert not math.isnan(row.time_s)
            save_photo(data / row.location, target / f"DJI_{row.frame + 1:04d}.JPG", row.lon, row.lat,
                       row.time_s, row.altitude_m, row.heading_deg)
    print(f"{len(frames)} photos in {target}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
