"""Bad input, table-driven: every case must end in one line on stderr that names the problem,
exit code 1, no traceback, nothing left behind, and every input byte-identical afterwards.

All cases share one world of inputs (rasters, datasets, photos, checkpoints, a DenseUAV tree),
and the world's whole tree - every file's bytes and mode - is compared before and after each
case, so "nothing left behind" and "inputs untouched" are checked for all of them at once.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import rasterio
import torch
from click.testing import CliRunner
from PIL import Image
from rasterio.transform import from_origin

from g2cl.cli import main as g2cl_main
from geotiles.cli import main as geotiles_main
from geotiles.cut import CutOptions, cut
from geotiles.index import read_index, update_index
from geotiles.outputs import write_manifest
from tests.rasters import position_raster, write_raster
from tests.test_data import make_dataset
from tests.test_photos import dji_xmp, write_photo

REPO = Path(__file__).resolve().parents[1]
LON0, LAT0 = 15.0, 45.0  # centre of the world's raster (UTM 33N)

pytestmark = pytest.mark.usefixtures("one_thread")


# --- the world of inputs ------------------------------------------------------------------------


def _exif_with_gps(entries: list[tuple[int, int, int, bytes]]) -> bytes:
    """EXIF bytes written by hand (Pillow refuses to write wrong types): IFD0 holds only the GPS
    IFD pointer; ``entries`` are the GPS IFD's (tag, TIFF type, count, value), each value's
    bytes stored after the directory."""
    gps_offset = 8 + 2 + 12 + 4
    data_offset = gps_offset + 2 + 12 * len(entries) + 4
    ifd0 = struct.pack("<HHHII", 1, 0x8825, 4, 1, gps_offset) + struct.pack("<I", 0)
    directory, data = struct.pack("<H", len(entries)), b""
    for tag, kind, count, value in entries:
        if len(value) <= 4:  # TIFF keeps a value of up to 4 bytes in the entry itself
            directory += struct.pack("<HHI", tag, kind, count) + value.ljust(4, b"\x00")
            continue
        directory += struct.pack("<HHII", tag, kind, count, data_offset + len(data))
        data += value
    return b"Exif\x00\x00" + b"II*\x00" + struct.pack("<I", 8) + ifd0 + directory + struct.pack("<I", 0) + data


def _corrupt_blocks(path: Path) -> Path:
    """A tiled, compressed GeoTIFF whose tile data is overwritten with garbage past the header."""
    rng = np.random.default_rng(1)
    data = rng.integers(0, 255, (3, 512, 512), dtype=np.uint8)
    write_raster(path, data, "EPSG:32633", from_origin(500000, 5000000, 1.0, 1.0),
                 tiled=True, blockxsize=128, blockysize=128, compress="deflate")
    with rasterio.open(path) as dataset:
        offset = int(dataset.get_tag_item("BLOCK_OFFSET_1_1", "TIFF", bidx=1))
    raw = bytearray(path.read_bytes())
    raw[offset:] = rng.integers(0, 255, len(raw) - offset, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(raw))
    return path


def _bomb_photo(path: Path) -> Path:
    """A JPEG whose frame header claims 65535 x 65535 pixels."""
    small = write_photo(path, lon=LON0, lat=LAT0)
    raw = bytearray(small.read_bytes())
    sof = raw.index(b"\xff\xc0")
    raw[sof + 5:sof + 9] = struct.pack(">HH", 65535, 65535)
    path.write_bytes(bytes(raw))
    return path


def _checkpoints(folder: Path) -> dict[str, Path]:
    from g2cl.model.encoder import build_encoder
    from g2cl.train.checkpoints import capture_rng_state, save_checkpoint
    from g2cl.train.config import TrainConfig

    torch.manual_seed(0)
    encoder = build_encoder("mobilenet_v2", "random")
    optimizer = torch.optim.AdamW(encoder.parameters())
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    config = TrainConfig(backbone="mobilenet_v2", weights="random", image_size=32)
    good = save_checkpoint(folder / "good.pt", model=encoder, optimizer=optimizer,
                           scheduler=scheduler, epoch=1, config=config,
                           rng_state=capture_rng_state(), metrics={})
    content = torch.load(good, weights_only=True)
    content["config"]["backbone"] = "vgg_from_the_future"
    torch.save(content, folder / "unknown_backbone.pt")
    content = torch.load(good, weights_only=True)
    content["model"] = {k: v for i, (k, v) in enumerate(content["model"].items()) if i % 3}
    torch.save(content, folder / "mismatch.pt")
    torch.manual_seed(1)
    other = build_encoder("mobilenet_v2", "random")
    save_checkpoint(folder / "other.pt", model=other, optimizer=torch.optim.AdamW(other.parameters()),
                    scheduler=scheduler, epoch=1, config=config, rng_state=capture_rng_state(), metrics={})
    (folder / "garbage.pt").write_bytes(os.urandom(4096))
    (folder / "notes.txt").write_text("a checkpoint this is not\n")
    return {"good": good}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("world")
    inputs = root / "inputs"
    inputs.mkdir()
    position_raster(inputs / "ortho.tif", "EPSG:32633", LON0, LAT0, extent_m=300, res_m=1.0)
    position_raster(inputs / "tiny.tif", "EPSG:32633", LON0, LAT0, extent_m=40, res_m=1.0)
    (inputs / "garbage.tif").write_bytes(os.urandom(2048))
    (inputs / "empty.tif").write_bytes(b"")
    write_raster(inputs / "plain.tif", np.zeros((3, 64, 64), np.uint8), None,
                 rasterio.Affine.identity())
    _corrupt_blocks(inputs / "corrupt_blocks.tif")
    (inputs / "a_file").write_text("not a folder\n")

    cut([inputs / "ortho.tif"], root / "ds", CutOptions(scales=1, spacing_m=20, size_m=60, tile_px=32))

    user = root / "user_folder"  # a folder of the user's: --overwrite must never take it
    user.mkdir()
    (user / "notes.txt").write_text("precious\n")

    photos = root / "photos"
    for name in ("truncated", "wrong_type", "no_entries", "bomb"):
        (photos / name).mkdir(parents=True)
    near = dji_xmp(RelativeAltitude=40, GimbalYawDegree=0)
    whole = write_photo(photos / "truncated" / "t.jpg", lon=LON0, lat=LAT0, xmp=near, size=(320, 240))
    whole.write_bytes(whole.read_bytes()[: len(whole.read_bytes()) // 2])
    wrong_type = _exif_with_gps([(2, 2, 12, b"forty five\x00\x00"), (4, 2, 8, b"fifteen\x00")])
    Image.new("RGB", (64, 48), (80, 90, 100)).save(photos / "wrong_type" / "w.jpg", exif=wrong_type)
    Image.new("RGB", (64, 48), (80, 90, 100)).save(photos / "no_entries" / "n.jpg",
                                                    exif=_exif_with_gps([]))
    _bomb_photo(photos / "bomb" / "b.jpg")
    (photos / "far").mkdir()
    write_photo(photos / "far" / "sydney.jpg", lon=151.2, lat=-33.9)  # ~16,000 km away
    (photos / "none").mkdir()

    dense = root / "denseuav"
    (dense / "train" / "drone" / "000000").mkdir(parents=True)
    (dense / "Dense_GPS_train.txt").write_bytes(
        b"train/drone/000000/H80.JPG E120.38 N30.32 94.6\ntrain/drone/000000/H90.JPG E120.3\xe9 N30.32\n")
    (dense / "Dense_GPS_test.txt").write_text("")

    small = make_dataset(root / "small", splits={0: "test", 1: "test", 2: "buffer"})
    evil = make_dataset(root / "evil", splits={0: "test", 1: "test", 2: "buffer"})
    index = read_index(evil)
    tiles = index.tiles.copy()
    first_satellite = tiles.index[tiles["platform"] == "satellite"][0]
    tiles.loc[first_satellite, "location"] = "../../../../../../etc/passwd"
    update_index(evil, tiles=tiles)
    assert small.is_dir()

    holey = make_dataset(root / "holey", splits={0: "test", 1: "test", 2: "buffer"})
    for image in holey.glob("L001_satellite_*.jpg"):
        image.unlink()
    (inputs / "frames.csv").write_text("path\nsmall/L000_uav_80.jpg\n")
    (inputs / "timed_frames.csv").write_text(
        "path,time_s\n../small/L000_uav_80.jpg,0\n../small/L001_uav_80.jpg,1\n")

    models = root / "models"
    models.mkdir()
    _checkpoints(models)
    _galleries(root, small, models)
    return root


def _galleries(root: Path, dataset: Path, models: Path) -> None:
    """A gallery of good.pt, one of another model, and a copy of the first with damaged data."""
    import shutil

    from g2cl.deploy.engines import load_engine
    from g2cl.search.gallery import EMBEDDINGS, build_gallery

    index = read_index(dataset)
    build_gallery(load_engine(models / "good.pt"), index, root / "galleries" / "good")
    build_gallery(load_engine(models / "other.pt"), index, root / "galleries" / "other")
    shutil.copytree(root / "galleries" / "good", root / "galleries" / "damaged")
    raw = bytearray((root / "galleries" / "damaged" / EMBEDDINGS).read_bytes())
    raw[len(raw) // 2] ^= 0x40
    (root / "galleries" / "damaged" / EMBEDDINGS).write_bytes(bytes(raw))


def tree_state(root: Path) -> dict[str, tuple[str, int]]:
    """Every file and folder under ``root``: its content digest (files) and mode."""
    state = {}
    for path in sorted(root.rglob("*")):
        relative = str(path.relative_to(root))
        if path.is_dir():
            state[relative] = ("dir", path.stat().st_mode)
        else:
            state[relative] = (hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mode)
    return state


# --- the table ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    program: str  # "geotiles" | "g2cl" | a pipeline script under pipelines/
    args: Callable[[Path], list[str]]
    problem: str  # regular expression the one-line message must match
    code: int = 1
    cwd: str | None = None  # relative to the world
    marks: tuple = field(default=())


W = Path  # the world root, for readability of the table below
CUT = lambda *extra: (lambda w: ["cut", str(w / "inputs" / "ortho.tif"), *extra])  # noqa: E731
G2 = ["--device", "cpu", "-q"]

CASES = {
    # --- rasters
    "cut/missing raster": Case("geotiles", lambda w: ["cut", str(w / "inputs" / "nope.tif"), "--out", str(w / "o")],
                               r"nope\.tif"),
    "cut/garbage raster": Case("geotiles", lambda w: ["cut", str(w / "inputs" / "garbage.tif"), "--out", str(w / "o")],
                               r"garbage\.tif"),
    "cut/empty raster": Case("geotiles", lambda w: ["cut", str(w / "inputs" / "empty.tif"), "--out", str(w / "o")],
                             r"empty\.tif"),
    "cut/no georeferencing": Case("geotiles", lambda w: ["cut", str(w / "inputs" / "plain.tif"), "--out", str(w / "o")],
                                  r"plain\.tif"),
    "cut/corrupt raster blocks": Case("geotiles", lambda w: ["cut", str(w / "inputs" / "corrupt_blocks.tif"),
                                                             "--out", str(w / "o"), "--size", "60"],
                                      r"corrupt_blocks\.tif"),
    "cut/corrupt raster blocks, 2 workers": Case("geotiles", lambda w: ["cut", str(w / "inputs" / "corrupt_blocks.tif"),
                                                                        "--out", str(w / "o"), "--size", "60",
                                                                        "--workers", "2"],
                                                 r"corrupt_blocks\.tif", marks=(pytest.mark.slow,)),
    "cut/--dask address no scheduler listens at": Case("geotiles", CUT("--out", "{w}/o", "--dask", "tcp://127.0.0.1:1"),
                                                       r"tcp://127\.0\.0\.1:1: cannot reach this Dask scheduler",
                                                       marks=(pytest.mark.slow,)),
    "cut/--dask address malformed": Case("geotiles", CUT("--out", "{w}/o", "--dask", "local:zero"), r"local:zero: a local cluster is local:N"),
    "cut/corrupt raster blocks, --dask": Case("geotiles", lambda w: ["cut", str(w / "inputs" / "corrupt_blocks.tif"),
                                                                    "--out", str(w / "o"), "--size", "60",
                                                                    "--dask", "local:1"],
                                              r"corrupt_blocks\.tif", marks=(pytest.mark.slow,)),
    "cut/raster smaller than a tile": Case("geotiles", CUT("--out", "{w}/o", "--size", "1e6"), r"smaller than one"),
    # --- outputs that must never be replaced or cannot be written
    "cut/out is the input's folder": Case("geotiles", CUT("--out", "{w}/inputs"), r"holds the input"),
    "cut/out above the input, --overwrite": Case("geotiles", CUT("--out", "{w}", "--overwrite"), r"holds the input"),
    "cut/out is the current folder": Case("geotiles", lambda w: ["cut", "ortho.tif", "--out", "."],
                                          r"holds the input", cwd="inputs"),
    "cut/out a user's folder, --overwrite": Case("geotiles", CUT("--out", "{w}/user_folder", "--overwrite"),
                                                 r"no manifest"),
    "cut/out exists": Case("geotiles", CUT("--out", "{w}/ds"), r"already exists; pass --overwrite"),
    "cut/out below a file": Case("geotiles", CUT("--out", "{w}/inputs/a_file/o"), r"is a file"),
    "cut/out under /proc": Case("geotiles", CUT("--out", "/proc/geotiles_out"), r"cannot be written"),
    "cut/out is a file": Case("geotiles", CUT("--out", "{w}/inputs/a_file"), r"is a file"),
    # --- sizes and numbers
    "cut/tile px 100000": Case("geotiles", CUT("--out", "{w}/o", "--tile-px", "100000"), r"--tile-px"),
    "cut/spacing 0.001": Case("geotiles", CUT("--out", "{w}/o", "--spacing", "0.001"), r"more than 20,000,000 tiles"),
    "cut/spacing nan": Case("geotiles", CUT("--out", "{w}/o", "--spacing", "nan"), r"not a finite number"),
    "cut/spacing inf": Case("geotiles", CUT("--out", "{w}/o", "--spacing", "inf"), r"not a finite number"),
    "cut/size -inf": Case("geotiles", CUT("--out", "{w}/o", "--size", "-inf"), r"--size"),
    "cut/nodata nan": Case("geotiles", CUT("--out", "{w}/o", "--nodata", "nan"), r"not a finite number"),
    "cut/scales 1000": Case("geotiles", CUT("--out", "{w}/o", "--scales", "1000"), r"--scales"),
    "simulate/view 100000x100000": Case("geotiles", lambda w: ["simulate", str(w / "inputs" / "ortho.tif"), "--out",
                                                                str(w / "ds"), "--size", "100000x100000"],
                                         r"8 to 4096 pixels"),
    "simulate/altitudes nan": Case("geotiles", lambda w: ["simulate", str(w / "inputs" / "ortho.tif"), "--out",
                                                           str(w / "ds"), "--altitudes", "80,nan"],
                                    r"--altitudes.*not a finite number"),
    "simulate/heading inf": Case("geotiles", lambda w: ["simulate", str(w / "inputs" / "ortho.tif"), "--out",
                                                         str(w / "ds"), "--heading", "inf"], r"not a finite"),
    "simulate/views past the disk": Case("geotiles", lambda w: ["simulate", str(w / "inputs" / "ortho.tif"), "--out",
                                                                 str(w / "ds"), "--size", "4096x4096",
                                                                 "--views-per-altitude", "100",
                                                                 "--altitudes", "1,2,3,4,5,6,7,8,9,10"],
                                          r"GB are free there|more than"),
    "simulate/garbage ortho": Case("geotiles", lambda w: ["simulate", str(w / "inputs" / "garbage.tif"), "--out",
                                                           str(w / "ds")], r"garbage\.tif"),
    "simulate/no index": Case("geotiles", lambda w: ["simulate", str(w / "inputs" / "ortho.tif"), "--out",
                                                      str(w / "user_folder")], r"no index here"),
    "split/test fraction nan": Case("geotiles", lambda w: ["split", str(w / "ds"), "--test-fraction", "nan",
                                                            "--buffer", "20"], r"not a finite"),
    "split/val fraction past what test leaves": Case("geotiles", lambda w: ["split", str(w / "ds"), "--test-fraction",
                                                                          "0.5", "--buffer", "20", "--val-fraction",
                                                                          "0.6"],
                                                     r"validation fraction must lie in \[0, 0\.5\)"),
    "neighbours/no index": Case("geotiles", lambda w: ["neighbours", str(w / "inputs"), "--k", "4"], r"no index here"),
    "info/garbage index": Case("geotiles", lambda w: ["info", str(w / "inputs" / "garbage.tif")], r"garbage\.tif"),
    # --- degrade
    "degrade/garbage raster": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "garbage.tif"), "--out",
                                                          str(w / "o" / "sat.tif")], r"garbage\.tif"),
    "degrade/no georeferencing": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "plain.tif"), "--out",
                                                             str(w / "sat.tif")], r"plain\.tif: the raster has no"),
    "degrade/levels reversed": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "ortho.tif"), "--out",
                                                           str(w / "sat.tif"), "--levels", "0.9,0.1"],
                                    r"--levels.*the black level must be below the white level"),
    "degrade/shift nan": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "ortho.tif"), "--out",
                                                     str(w / "sat.tif"), "--shift", "1,nan"], r"--shift.*not a finite number"),
    "degrade/unknown CRS": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "ortho.tif"), "--out",
                                                       str(w / "sat.tif"), "--crs", "EPSG:99999"], r"not a CRS"),
    "degrade/GSD of a micrometre": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "ortho.tif"), "--out",
                                                               str(w / "sat.tif"), "--gsd", "1e-6"],
                                        r"ortho\.tif: a GSD of 1e-06 m makes a .* past 200,000 a side"),
    "degrade/out exists": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "ortho.tif"), "--out",
                                                      str(w / "inputs" / "a_file")], r"already exists; pass --overwrite"),
    "degrade/out is the input": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "ortho.tif"), "--out",
                                                            str(w / "inputs" / "ortho.tif"), "--overwrite"],
                                     r"holds the input"),
    "degrade/corrupt raster blocks": Case("geotiles", lambda w: ["degrade", str(w / "inputs" / "corrupt_blocks.tif"),
                                                                 "--out", str(w / "o" / "sat.tif")],
                                          r"corrupt_blocks\.tif"),
    # --- photos
    "photos/truncated photo": Case("geotiles", lambda w: ["photos", str(w / "photos" / "truncated"), "--out", str(w / "ds")],
                                   r"t\.jpg: the image data is damaged"),
    "photos/GPS of the wrong type": Case("geotiles", lambda w: ["photos", str(w / "photos" / "wrong_type"), "--out",
                                                                 str(w / "ds")], r"w\.jpg: EXIF GPS latitude"),
    "photos/GPS IFD of 0 entries": Case("geotiles", lambda w: ["photos", str(w / "photos" / "no_entries"), "--out",
                                                                str(w / "ds")], r"n\.jpg: no GPS position"),
    "photos/header claims a huge image": Case("geotiles", lambda w: ["photos", str(w / "photos" / "bomb"), "--out",
                                                                      str(w / "ds")], r"b\.jpg: .*pixels"),
    "photos/bad photos, --skip-bad": Case("geotiles", lambda w: ["photos", str(w / "photos" / "truncated"), "--out",
                                                                  str(w / "ds"), "--skip-bad"], r"no usable photo"),
    "photos/16,000 km away": Case("geotiles", lambda w: ["photos", str(w / "photos" / "far"), "--out", str(w / "ds")],
                                  r"sydney\.jpg: .* outside the dataset"),
    "photos/no photos": Case("geotiles", lambda w: ["photos", str(w / "photos" / "none"), "--out", str(w / "ds")],
                             r"no \.jpg"),
    "photos/max offset nan": Case("geotiles", lambda w: ["photos", str(w / "photos" / "far"), "--out", str(w / "ds"),
                                                          "--max-offset", "nan"], r"not a finite"),
    # --- DenseUAV
    "import-denseuav/GPS file not UTF-8": Case("geotiles", lambda w: ["import-denseuav", str(w / "denseuav"), "--out",
                                                                       str(w / "o")],
                                               r"Dense_GPS_train\.txt: line 2 is not UTF-8"),
    "import-denseuav/missing root": Case("geotiles", lambda w: ["import-denseuav", str(w / "nope"), "--out", str(w / "o")],
                                         r"nope"),
    "import-denseuav/out is the root": Case("geotiles", lambda w: ["import-denseuav", str(w / "denseuav"), "--out",
                                                                    str(w / "denseuav"), "--overwrite"],
                                            r"holds the input"),
    # --- training
    "train/image size 100000": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"),
                                                        "--image-size", "100000", *G2], r"--image-size"),
    "train/--set image_size=100000": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"),
                                                              "--set", "image_size=100000", *G2], r"image_size must be"),
    "train/lr nan": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"),
                                             "--lr", "nan", *G2], r"not a finite"),
    "train/--set lr=nan": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"),
                                                   "--set", "lr=nan", *G2], r"lr must be a finite"),
    "train/--set tau=inf": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"),
                                                    "--set", "tau=inf", *G2], r"tau must be a finite"),
    "train/--set appearance=sky": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"),
                                                           "--set", "appearance=sky", *G2],
                                       r"appearance must be one of off, satellite, uav, both"),
    "train/unknown backbone": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"),
                                                       "--backbone", "nope", *G2], r"'--backbone': 'nope' is not one of 'convnext_tiny'"),
    "train/missing index": Case("g2cl", lambda w: ["train", "--index", str(w / "nope"), "--out", str(w / "o"), *G2],
                                r"no index here"),
    "train/out a user's folder, --overwrite": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out",
                                                                       str(w / "user_folder"), "--overwrite",
                                                                       "--weights", "random", *G2], r"no manifest"),
    "train/out below a file": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out",
                                                       str(w / "inputs" / "a_file" / "run"), "--weights", "random", *G2],
                                   r"is a file"),
    "train/resume a folder with no run": Case("g2cl", lambda w: ["train", "--resume", str(w / "user_folder"), *G2],
                                              r"config file not found|checkpoint not found"),
    # --- checkpoints, evaluation, localisation
    "evaluate/garbage checkpoint": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "garbage.pt"),
                                                            "--index", str(w / "small"), "--out", str(w / "o"), *G2],
                                        r"garbage\.pt: not a readable g2cl checkpoint"),
    "evaluate/text file as checkpoint": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "notes.txt"),
                                                                 "--index", str(w / "small"), "--out", str(w / "o"), *G2],
                                             r"notes\.txt: not a readable g2cl checkpoint"),
    "evaluate/unknown backbone inside": Case("g2cl", lambda w: ["evaluate", "--checkpoint",
                                                                 str(w / "models" / "unknown_backbone.pt"),
                                                                 "--index", str(w / "small"), "--out", str(w / "o"), *G2],
                                             r"vgg_from_the_future"),
    "evaluate/weights do not fit": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "mismatch.pt"),
                                                            "--index", str(w / "small"), "--out", str(w / "o"), *G2],
                                        r"weights do not fit mobilenet_v2: \d+ missing"),
    "evaluate/tile path leaves the dataset": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "good.pt"),
                                                                      "--index", str(w / "evil"), "--out", str(w / "o"), *G2],
                                                  r"outside the dataset folder"),
    "evaluate/out a user's folder, --overwrite": Case("g2cl", lambda w: ["evaluate", "--checkpoint",
                                                                          str(w / "models" / "good.pt"), "--index",
                                                                          str(w / "small"), "--out", str(w / "user_folder"),
                                                                          "--overwrite", *G2], r"no manifest"),
    "evaluate/out under /proc": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "good.pt"),
                                                         "--index", str(w / "small"), "--out", "/proc/g2cl_eval", *G2],
                                     r"cannot be written"),
    "evaluate/out is the index": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "good.pt"),
                                                          "--index", str(w / "small"), "--out", str(w / "small"),
                                                          "--overwrite", *G2], r"holds the input"),
    "evaluate/image size 100000": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "good.pt"),
                                                           "--index", str(w / "small"), "--out", str(w / "o"),
                                                           "--image-size", "100000", *G2], r"--image-size"),
    "localise/missing image": Case("g2cl", lambda w: ["localise", str(w / "nope.jpg"), "--checkpoint",
                                                       str(w / "models" / "good.pt"), "--index", str(w / "small"),
                                                       "--out", str(w / "o.csv"), *G2], r"nope\.jpg"),
    "localise/garbage image": Case("g2cl", lambda w: ["localise", str(w / "inputs" / "garbage.tif"), "--checkpoint",
                                                       str(w / "models" / "good.pt"), "--index", str(w / "small"),
                                                       "--out", str(w / "o.csv"), *G2], r"garbage\.tif"),
    "localise/truncated photo": Case("g2cl", lambda w: ["localise", str(w / "photos" / "truncated" / "t.jpg"),
                                                         "--checkpoint", str(w / "models" / "good.pt"), "--index",
                                                         str(w / "small"), "--out", str(w / "o.csv"), *G2], r"t\.jpg"),
    "localise/out is a folder": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"), "--checkpoint",
                                                         str(w / "models" / "good.pt"), "--index", str(w / "small"),
                                                         "--out", str(w / "user_folder"), *G2], r"is a folder|not a file|directory"),
    "localise/heading nan": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"), "--checkpoint",
                                                     str(w / "models" / "good.pt"), "--index", str(w / "small"),
                                                     "--out", str(w / "o.csv"), "--heading", "nan", *G2],
                                 r"not a finite"),
    # --- flights and tracks
    "fly/frame 100000x100000": Case("geotiles", lambda w: ["fly", str(w / "inputs" / "ortho.tif"), "--out", str(w / "ds"),
                                                          "--size", "100000x100000"], r"4096|--size"),
    "fly/speed nan": Case("geotiles", lambda w: ["fly", str(w / "inputs" / "ortho.tif"), "--out", str(w / "ds"),
                                                 "--speed", "nan"], r"not a finite"),
    "track/CSV without times": Case("g2cl", lambda w: ["track", "--checkpoint", str(w / "models" / "good.pt"), "--index",
                                                      str(w / "small"), "--frames", str(w / "inputs" / "frames.csv"),
                                                      "--out", str(w / "o"), *G2], r"frames\.csv: lacks the column"),
    "track/max speed inf": Case("g2cl", lambda w: ["track", "--checkpoint", str(w / "models" / "good.pt"), "--index",
                                                  str(w / "small"), "--frames", str(w / "inputs" / "frames.csv"),
                                                  "--out", str(w / "o"), "--max-speed", "inf", *G2], r"not a finite"),
    # --- images missing or unreadable inside a dataset
    "evaluate/a gallery image is missing": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "good.pt"),
                                                                    "--index", str(w / "holey"), "--out", str(w / "o"), *G2],
                                                r"L001_satellite_\w+\.jpg"),
    "train/weights file missing": Case("g2cl", lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"),
                                                           "--weights", str(w / "nope.pth"), "--batch-size", "8", *G2],
                                       r"nope\.pth"),
    # --- exported encoders and galleries
    "export/garbage checkpoint": Case("g2cl", lambda w: ["export", str(w / "models" / "garbage.pt"), "--out",
                                                          str(w / "o.onnx")], r"garbage\.pt: not a readable g2cl checkpoint"),
    "export/not an .onnx name": Case("g2cl", lambda w: ["export", str(w / "models" / "good.pt"), "--out",
                                                         str(w / "o.txt")], r"o\.txt: give the output a \.onnx name"),
    "gallery build/out is the index": Case("g2cl", lambda w: ["gallery", "build", "--checkpoint",
                                                               str(w / "models" / "good.pt"), "--index", str(w / "small"),
                                                               "--out", str(w / "small"), "--overwrite", *G2],
                                           r"holds the input"),
    "gallery build/garbage checkpoint": Case("g2cl", lambda w: ["gallery", "build", "--checkpoint",
                                                                 str(w / "models" / "garbage.pt"), "--index",
                                                                 str(w / "small"), "--out", str(w / "o"), *G2],
                                             r"garbage\.pt: not a readable"),
    "localise/gallery from another model": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"),
                                                                    "--checkpoint", str(w / "models" / "good.pt"),
                                                                    "--gallery", str(w / "galleries" / "other"),
                                                                    "--heading", "0", "--out", str(w / "o.csv"), *G2],
                                                r"galleries/other: was built with another model"),
    "track/gallery from another model": Case("g2cl", lambda w: ["track", "--checkpoint", str(w / "models" / "good.pt"),
                                                                 "--gallery", str(w / "galleries" / "other"), "--frames",
                                                                 str(w / "inputs" / "timed_frames.csv"), "--out",
                                                                 str(w / "o"), *G2],
                                             r"galleries/other: was built with another model"),
    "track/--register with a gallery alone": Case("g2cl", lambda w: ["track", "--checkpoint", str(w / "models" / "good.pt"),
                                                                      "--gallery", str(w / "galleries" / "good"), "--frames",
                                                                      str(w / "inputs" / "timed_frames.csv"), "--register",
                                                                      "--out", str(w / "o"), *G2],
                                                  r"galleries/good: holds no tile images.*give --index \S*small"),
    "evaluate/gallery from another model": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "good.pt"),
                                                                    "--index", str(w / "small"), "--gallery",
                                                                    str(w / "galleries" / "other"), "--out", str(w / "o"), *G2],
                                                r"galleries/other: was built with another model"),
    "evaluate/onnx engine, garbage model": Case("g2cl", lambda w: ["evaluate", "--checkpoint", str(w / "models" / "garbage.pt"),
                                                                    "--index", str(w / "small"), "--engine", "onnx",
                                                                    "--out", str(w / "o"), *G2],
                                                r"garbage\.pt: not a readable g2cl checkpoint"),
    "localise/damaged gallery file": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"),
                                                              "--checkpoint", str(w / "models" / "good.pt"),
                                                              "--gallery", str(w / "galleries" / "damaged"),
                                                              "--heading", "0", "--out", str(w / "o.csv"), *G2],
                                          r"embeddings\.npy: gallery file is damaged"),
    "localise/not a gallery": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"),
                                                       "--checkpoint", str(w / "models" / "good.pt"),
                                                       "--gallery", str(w / "user_folder"), "--heading", "0",
                                                       "--out", str(w / "o.csv"), *G2], r"not a gallery"),
    "localise/folder with no images": Case("g2cl", lambda w: ["localise", str(w / "photos" / "none"), "--checkpoint",
                                                               str(w / "models" / "good.pt"), "--gallery",
                                                               str(w / "galleries" / "good"), "--out", str(w / "o.csv"),
                                                               *G2], r"none: no images here"),
    "localise/no heading for a north-up model": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"),
                                                                         "--checkpoint", str(w / "models" / "good.pt"),
                                                                         "--gallery", str(w / "galleries" / "good"),
                                                                         "--out", str(w / "o.csv"), *G2],
                                                     r"L000_uav_80\.jpg: no usable heading .*--heading DEG"),
    "localise/unknown output format": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"),
                                                               "--checkpoint", str(w / "models" / "good.pt"),
                                                               "--gallery", str(w / "galleries" / "good"), "--heading",
                                                               "0", "--out", str(w / "o.kml"), *G2],
                                           r"o\.kml: unknown output format"),
    "localise/no tile near the prior": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"),
                                                                "--checkpoint", str(w / "models" / "good.pt"),
                                                                "--gallery", str(w / "galleries" / "good"), "--heading",
                                                                "0", "--near", "100,0", "--radius", "50",
                                                                "--out", str(w / "o.csv"), *G2],
                                            r"no gallery tile within 50 m"),
    "localise/prior not lon,lat": Case("g2cl", lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"),
                                                           "--checkpoint", str(w / "models" / "good.pt"),
                                                           "--gallery", str(w / "galleries" / "good"), "--heading",
                                                           "0", "--near", "east", "--radius", "50",
                                                           "--out", str(w / "o.csv"), *G2], r"not LON,LAT"),
    # --- the pipeline scripts (a real process each)
    "train_region/--overwrite on a user's folder": Case("pipelines/train_region.py",
                                                         lambda w: [str(w / "inputs" / "ortho.tif"), "--out",
                                                                    str(w / "user_folder"), "--overwrite", "-q"],
                                                         r"no manifest", marks=(pytest.mark.slow,)),
    "train_region/--out holds the raster, --overwrite": Case("pipelines/train_region.py",
                                                              lambda w: [str(w / "inputs" / "ortho.tif"), "--out",
                                                                         str(w / "inputs"), "--overwrite", "-q"],
                                                              r"holds the input|no manifest", marks=(pytest.mark.slow,)),
    "train_region/spacing nan": Case("pipelines/train_region.py",
                                     lambda w: [str(w / "inputs" / "ortho.tif"), "--out", str(w / "o"),
                                                "--spacing", "nan", "-q"],
                                     r"not a finite number", marks=(pytest.mark.slow,)),
    "train_region/tile px 100000": Case("pipelines/train_region.py",
                                        lambda w: [str(w / "inputs" / "ortho.tif"), "--out", str(w / "o"),
                                                   "--tile-px", "100000", "-q"],
                                        r"--tile-px: .100000. is not 8 to 4096", marks=(pytest.mark.slow,)),
    "train_region/orthophoto too small": Case("pipelines/train_region.py",
                                              lambda w: [str(w / "inputs" / "tiny.tif"), "--out", str(w / "o"), "-q"],
                                              r"tiny\.tif: the region is 40 x 40 m of valid ground: .* would do",
                                              marks=(pytest.mark.slow,)),
    "train_region/garbage raster": Case("pipelines/train_region.py",
                                        lambda w: [str(w / "inputs" / "garbage.tif"), "--out", str(w / "o"), "-q"],
                                        r"garbage\.tif", marks=(pytest.mark.slow,)),
    "train_region/--flights -1": Case("pipelines/train_region.py",
                                      lambda w: [str(w / "inputs" / "ortho.tif"), "--out", str(w / "o"),
                                                 "--flights=-1", "-q"],
                                      r"--flights: '-1' is not a whole number of flights from 0 to 100",
                                      marks=(pytest.mark.slow,)),
    "train_region/--flights 1000000": Case("pipelines/train_region.py",
                                           lambda w: [str(w / "inputs" / "ortho.tif"), "--out", str(w / "o"),
                                                      "--flights", "1000000", "-q"],
                                           r"--flights: '1000000' is not a whole number", marks=(pytest.mark.slow,)),
}


def _args(case: Case, world: Path) -> list[str]:
    return [a.replace("{w}", str(world)) for a in case.args(world)]


def run_case(case: Case, world: Path, monkeypatch) -> tuple[int, str, str]:
    """(exit code, stderr, what ended it) of one case, in process for the CLIs."""
    cwd = world / case.cwd if case.cwd else world
    if case.program.startswith("pipelines/"):
        result = subprocess.run([sys.executable, str(REPO / case.program), *_args(case, world)],
                                cwd=cwd, capture_output=True, text=True, timeout=300,
                                env={**os.environ, "PYTHONPATH": str(REPO)})
        return result.returncode, result.stderr, "exit"
    monkeypatch.chdir(cwd)
    main = geotiles_main if case.program == "geotiles" else g2cl_main
    result = CliRunner().invoke(main, _args(case, world))
    ended = "exit" if isinstance(result.exception, SystemExit) else repr(result.exception)
    return result.exit_code, result.stderr, ended


def assert_one_line(case: Case, code: int, stderr: str, ended: str) -> None:
    """The table's assertions on how a case ended: by a message (no exception, no traceback),
    with the case's exit code and one line on stderr that names its problem."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert ended == "exit", f"ended by an exception, not a message: {ended}\n{stderr}"
    assert "Traceback" not in stderr
    assert code == case.code, stderr
    assert len(lines) == 1, f"expected one line on stderr:\n{stderr}"
    assert re.search(case.problem, lines[0]), lines[0]


@pytest.mark.parametrize("name", [pytest.param(n, marks=c.marks) for n, c in CASES.items()])
def test_bad_input(name, world, monkeypatch):
    case = CASES[name]
    before = tree_state(world)
    code, stderr, ended = run_case(case, world, monkeypatch)
    assert_one_line(case, code, stderr, ended)
    assert tree_state(world) == before, "an input changed or something was left behind"
    assert not Path("/proc/geotiles_out").exists()


def test_the_table_covers_every_category():
    """The categories of bad input this project promises to handle, each with cases."""
    categories = {
        "bad rasters": ["cut/garbage raster", "cut/corrupt raster blocks", "cut/no georeferencing"],
        "outputs that are inputs": ["cut/out is the input's folder", "cut/out above the input, --overwrite",
                                    "cut/out is the current folder", "evaluate/out is the index"],
        "outputs we do not own": ["cut/out a user's folder, --overwrite", "train/out a user's folder, --overwrite"],
        "unwritable outputs": ["cut/out below a file", "cut/out under /proc", "evaluate/out under /proc"],
        "unbounded sizes": ["cut/tile px 100000", "cut/spacing 0.001", "simulate/view 100000x100000",
                            "train/image size 100000"],
        "NaN and infinity": ["cut/spacing nan", "simulate/altitudes nan", "train/lr nan", "train/--set lr=nan"],
        "images": ["photos/truncated photo", "photos/header claims a huge image", "localise/garbage image"],
        "EXIF": ["photos/GPS of the wrong type", "photos/GPS IFD of 0 entries"],
        "text files": ["import-denseuav/GPS file not UTF-8"],
        "checkpoints": ["evaluate/garbage checkpoint", "evaluate/unknown backbone inside",
                        "evaluate/weights do not fit"],
        "galleries": ["localise/gallery from another model", "localise/damaged gallery file",
                      "localise/not a gallery", "track/gallery from another model"],
        "paths inside an index": ["evaluate/tile path leaves the dataset"],
        "pipelines": ["train_region/--overwrite on a user's folder", "train_region/garbage raster"],
    }
    for names in categories.values():
        assert set(names) <= set(CASES)


# --- outputs that survive what a bad run did before ---------------------------------------------


def test_overwrite_replaces_only_what_this_project_made(tmp_path):
    raster = position_raster(tmp_path / "in.tif", "EPSG:32633", LON0, LAT0, extent_m=150, res_m=1.0)
    runner = CliRunner()
    args = ["cut", str(raster), "--size", "60", "--tile-px", "32", "--scales", "1", "-q"]
    assert runner.invoke(geotiles_main, [*args, "--out", str(tmp_path / "ds")]).exit_code == 0
    manifest = json.loads((tmp_path / "ds" / ".geotiles-g2cl.json").read_text())
    assert manifest["made_by"] == "geotiles cut"
    # A file the cut did not write blocks the replacement, named, and stays where it is.
    (tmp_path / "ds" / "stale.txt").write_text("the user's notes\n")
    refused = runner.invoke(geotiles_main, [*args, "--out", str(tmp_path / "ds"), "--overwrite"])
    assert refused.exit_code == 1 and "holds stale.txt, which geotiles cut did not write" in refused.output
    assert (tmp_path / "ds" / "stale.txt").read_text() == "the user's notes\n"
    (tmp_path / "ds" / "stale.txt").unlink()
    again = runner.invoke(geotiles_main, [*args, "--out", str(tmp_path / "ds"), "--overwrite"])
    assert again.exit_code == 0, again.output
    assert (tmp_path / "ds" / "index.gpkg").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "in.tif"]  # no staging, no lock


def test_index_files_keep_the_usual_permissions(tmp_path):
    dataset = make_dataset(tmp_path / "ds")
    update_index(dataset, meta={"note": 1})
    expected = 0o666 & ~_umask()
    assert (dataset / "index.gpkg").stat().st_mode & 0o777 == expected


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_a_manifest_of_another_tool_is_not_ours(tmp_path):
    from geotiles.outputs import check_destination

    folder = tmp_path / "x"
    folder.mkdir()
    (folder / ".geotiles-g2cl.json").write_text('{"tool": "someone-else"}')
    with pytest.raises(Exception, match="no manifest"):
        check_destination(folder, overwrite=True)
    write_manifest(folder, "geotiles cut")
    assert check_destination(folder, overwrite=True) == folder


def test_an_input_error_survives_the_trip_from_a_worker_process():
    import pickle

    from geotiles.errors import InputError
    from geotiles.outputs import OutputBusy

    for error in (InputError("/data/x.tif", "unreadable"), OutputBusy("/runs/r", "is in use")):
        back = pickle.loads(pickle.dumps(error))
        assert type(back) is type(error) and (back.path, back.problem) == (error.path, error.problem)
