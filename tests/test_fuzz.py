"""Property-based fuzzing of the readers of untrusted files: whatever the bytes, the EXIF/XMP
reader and the DenseUAV GPS parser give a valid pose (or position) or one InputError."""

from __future__ import annotations

import io
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from geotiles.denseuav import read_gps_file
from geotiles.errors import InputError
from geotiles.photos import read_pose

FUZZ = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
TIFF_TYPES = st.integers(min_value=0, max_value=14)  # 1-12 are TIFF's, the rest are not


def exif_bytes(entries, order: str) -> bytes:
    """EXIF with IFD0 pointing at a GPS IFD of the given (tag, type, count, value) entries."""
    gps_offset = 8 + 2 + 12 + 4
    data_offset = gps_offset + 2 + 12 * len(entries) + 4
    mark = b"II" if order == "<" else b"MM"
    out = mark + struct.pack(order + "HI", 42, 8)
    out += struct.pack(order + "HHHII", 1, 0x8825, 4, 1, gps_offset) + struct.pack(order + "I", 0)
    directory, data = struct.pack(order + "H", len(entries)), b""
    for tag, kind, count, value in entries:
        if len(value) <= 4:  # TIFF keeps a value of up to 4 bytes in the entry itself
            directory += struct.pack(order + "HHI", tag, kind, count) + value.ljust(4, b"\x00")
            continue
        directory += struct.pack(order + "HHII", tag, kind, count, data_offset + len(data))
        data += value
    return b"Exif\x00\x00" + out + directory + struct.pack(order + "I", 0) + data


gps_entries = st.lists(
    st.tuples(st.integers(0, 31), TIFF_TYPES, st.integers(0, 40), st.binary(max_size=48)),
    max_size=8,
)
xmp_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                       st.text(max_size=12))
xmp_packets = st.fixed_dictionaries({
    name: xmp_values for name in ("RelativeAltitude", "GimbalYawDegree", "FlightYawDegree")
}).map(lambda values: (
    '<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/'
    '22-rdf-syntax-ns#"><rdf:Description xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" '
    + " ".join(f'drone-dji:{k}="{_escape(v)}"' for k, v in values.items())
    + "/></rdf:RDF></x:xmpmeta>").encode())


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")


def check_pose(path) -> None:
    try:
        pose = read_pose(path)
    except InputError as exc:
        assert exc.path == str(path) and str(exc).count("\n") == 0
        return
    assert -90 <= pose.lat <= 90 and -180 <= pose.lon <= 180
    assert pose.width_px >= 1 and pose.height_px >= 1
    for value in (pose.altitude_msl_m, pose.height_above_ground_m, pose.heading_deg,
                  pose.focal_length_35mm):
        assert value is None or math.isfinite(value)
    assert pose.heading_deg is None or 0 <= pose.heading_deg < 360


@FUZZ
@given(entries=gps_entries, order=st.sampled_from("<>"), xmp=st.one_of(st.none(), xmp_packets))
def test_exif_and_xmp_reader_gives_a_valid_pose_or_one_input_error(tmp_path, entries, order, xmp):
    path = tmp_path / "photo.jpg"
    extra = {} if xmp is None else {"xmp": xmp}
    Image.new("RGB", (16, 12), (1, 2, 3)).save(path, exif=exif_bytes(entries, order), **extra)
    check_pose(path)


@FUZZ
@given(data=st.data())
def test_damaged_headers_give_a_valid_pose_or_one_input_error(tmp_path, data):
    """Random bytes overwritten in the header of a real, valid photo with GPS."""
    buffer = io.BytesIO()
    good = exif_bytes([(1, 2, 2, b"N\x00"), (2, 5, 3, struct.pack("<6I", 45, 1, 30, 1, 0, 1)),
                       (3, 2, 2, b"E\x00"), (4, 5, 3, struct.pack("<6I", 7, 1, 15, 1, 0, 1))], "<")
    Image.new("RGB", (16, 12), (1, 2, 3)).save(buffer, format="JPEG", exif=good)
    raw = bytearray(buffer.getvalue())
    header = min(len(raw), 400)
    for _ in range(data.draw(st.integers(1, 6))):
        position = data.draw(st.integers(2, header - 1))
        raw[position] = data.draw(st.integers(0, 255))
    path = tmp_path / "damaged.jpg"
    path.write_bytes(bytes(raw))
    check_pose(path)


def test_the_fuzzed_reader_reads_a_valid_photo():
    """The strategies' base case is readable: the fuzzing is not all refusals."""
    buffer = io.BytesIO()
    good = exif_bytes([(1, 2, 2, b"S\x00"), (2, 5, 3, struct.pack("<6I", 45, 1, 30, 1, 0, 1)),
                       (3, 2, 2, b"W\x00"), (4, 5, 3, struct.pack("<6I", 7, 1, 15, 1, 36, 1))], "<")
    Image.new("RGB", (16, 12), (1, 2, 3)).save(buffer, format="JPEG", exif=good)
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "ok.jpg"
        path.write_bytes(buffer.getvalue())
        pose = read_pose(path)
    assert pose.lat == pytest.approx(-45.5) and pose.lon == pytest.approx(-(7.25 + 36 / 3600))


gps_lines = st.lists(st.one_of(
    st.binary(max_size=60),
    st.builds(lambda path, e, n, alt: f"{path} E{e} N{n} {alt}".encode("utf-8", "surrogatepass"),
              st.sampled_from(["train/drone/000001/H80.JPG", "test/query_drone/9/H90.JPG", "a/b",
                               "train/../x/H80.JPG", "////"]),
              st.one_of(st.floats(), st.text(max_size=6)), st.one_of(st.floats(), st.text(max_size=6)),
              st.one_of(st.floats(), st.just(""))),
), max_size=6)


@FUZZ
@given(lines=gps_lines)
def test_denseuav_gps_parser_gives_positions_on_the_globe_or_one_input_error(tmp_path, lines):
    path = tmp_path / "Dense_GPS_train.txt"
    path.write_bytes(b"\n".join(lines))
    try:
        result = read_gps_file(path)
    except InputError as exc:
        assert exc.path == str(path)
        return
    for lon, lat in [*result.location_position.values(), *result.image_position.values()]:
        assert -180 <= lon <= 180 and -90 <= lat <= 90
