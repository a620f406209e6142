"""Bad input on the command line and in the files that stand for it (issue 31): options without
bounds, NaN and infinity; a flight's CSV checked like the command line; files that are not
images; a DenseUAV GPS file whose contents must not be echoed; the pipeline's advice. Every
case keeps the table's assertions of tests/test_bad_input.py: exit 1 (2 for a usage error), one
line on stderr naming the problem, no traceback, inputs byte-identical, nothing left behind.

The audit behind the option cases: every numeric option of every `geotiles` and `g2cl` command
and of the two pipeline scripts has a finite range stated in its --help (the settings
dataclasses' ``setting(low=, high=)`` where they generate the option); the cases take each
kind of bound once or more: the range itself, a bound that needs the input (degrade's shift
against the raster's extent, a survey against the dataset's), a plan past a sane size (fly's
frames), and the worker count against the machine's cores (--force goes past the last two).
"""

from __future__ import annotations

import errno
import json
import os
import re
import resource
import shutil
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from click.testing import CliRunner

from g2cl.cli import main as g2cl_main
from geotiles.cli import main as geotiles_main
from tests.test_bad_input import (  # noqa: F401 (a fixture)
    G2,
    LAT0,
    LON0,
    REPO,
    Case,
    assert_one_line,
    run_case,
    tree_state,
    world,
)
from tests.test_photos import write_photo

pytestmark = pytest.mark.usefixtures("one_thread")
CORES = os.cpu_count() or 1


@pytest.fixture(scope="module")
def extended(world) -> Path:  # noqa: F811 (the imported fixture)
    """The shared world, with the inputs of these cases beside its own."""
    into = world / "options"
    into.mkdir()
    frames = "path,time_s,heading_deg,altitude_m\n../small/L000_uav_80.jpg,0,0,80\n"
    (into / "frames_nan.csv").write_text(frames + "../small/L001_uav_80.jpg,1,nan,80\n")
    (into / "frames_low.csv").write_text(
        "path,time_s,heading_deg,altitude_m\n../small/L000_uav_80.jpg,0,0,-50\n"
        "../small/L001_uav_80.jpg,1,0,80\n")
    (into / "frames_inf.csv").write_text(frames + "../small/L001_uav_80.jpg,inf,0,80\n")
    (into / "frames_heading.csv").write_text(frames + "../small/L001_uav_80.jpg,1,720,80\n")
    (into / "not_images").mkdir()
    (into / "not_images" / "frame.jpg").write_text("a JPEG this is not\n")
    dense = into / "denseuav_link"
    (dense / "train" / "drone" / "000000").mkdir(parents=True)
    (dense / "Dense_GPS_train.txt").symlink_to("/etc/passwd")
    (dense / "Dense_GPS_test.txt").write_text("")
    (into / "no_heading").mkdir()  # photos without EXIF yaw: no heading to turn them north-up by
    write_photo(into / "no_heading" / "a.jpg", lon=LON0, lat=LAT0)
    write_photo(into / "no_heading" / "b.jpg")
    (into / "frames_no_heading.csv").write_text(frames + "../small/L001_uav_80.jpg,1,,80\n")
    (into / "calibration_text.json").write_text("not JSON\n")
    (into / "calibration_other.json").write_text('{"kind": "something else"}\n')
    curves = '{"within_5m": {"a": 1, "b": 0}, "within_20m": {"a": NaN, "b": 0}}'
    (into / "calibration_nan.json").write_text(f'{{"kind": "g2cl calibration", "curves": {curves}}}\n')
    (into / "calibration_foreign.json").write_text(json.dumps({
        "kind": "g2cl calibration", "checkpoint_sha256": "0" * 64, "miss_ceiling": 0.0,
        "curves": {"within_5m": {"a": 1, "b": 0}, "within_20m": {"a": 1, "b": 0}}}))
    (into / "calibration_old.json").write_text(json.dumps({  # before the miss ceiling
        "kind": "g2cl calibration", "curves": {"within_5m": {"a": 1, "b": 0},
                                               "within_20m": {"a": 1, "b": 0}}}))
    return world


ORTHO = lambda w: str(w / "inputs" / "ortho.tif")  # noqa: E731
DEGRADE = lambda *extra: (lambda w: ["degrade", ORTHO(w), "--out", str(w / "sat.tif"), *extra])  # noqa: E731
FLY = lambda *extra: (lambda w: ["fly", ORTHO(w), "--out", str(w / "ds"), *extra])  # noqa: E731
CUT = lambda *extra: (lambda w: ["cut", ORTHO(w), "--out", str(w / "o"), *extra])  # noqa: E731
SIMULATE = lambda *extra: (lambda w: ["simulate", ORTHO(w), "--out", str(w / "ds"), *extra])  # noqa: E731
MODEL = lambda w: ["--checkpoint", str(w / "models" / "good.pt")]  # noqa: E731
TRACK = lambda *extra, frames="timed_frames.csv": (lambda w: [  # noqa: E731
    "track", *MODEL(w), "--index", str(w / "small"), "--frames", str(w / "inputs" / frames),
    "--out", str(w / "o"), *extra, *G2])
FRAMES = lambda name: (lambda w: [  # noqa: E731
    "track", *MODEL(w), "--index", str(w / "small"), "--frames", str(w / "options" / name),
    "--out", str(w / "o"), *G2])
LOCALISE = lambda *extra: (lambda w: [  # noqa: E731
    "localise", str(w / "small" / "L000_uav_80.jpg"), *MODEL(w), "--gallery",
    str(w / "galleries" / "good"), "--heading", "0", "--out", str(w / "o.csv"), *extra, *G2])
EVALUATE = lambda *extra: (lambda w: [  # noqa: E731
    "evaluate", *MODEL(w), "--index", str(w / "small"), "--out", str(w / "o"), *extra, *G2])
TRAIN = lambda *extra: (lambda w: [  # noqa: E731
    "train", "--index", str(w / "small"), "--out", str(w / "o"), "--weights", "random", *extra, *G2])
HUGE = "1" + "0" * 30  # past any 64-bit integer
SLOW = (pytest.mark.slow,)

CASES = {
    # --- degrade: the range, then the bounds that need the raster
    "degrade/shift 1e9,0": Case("geotiles", DEGRADE("--shift", "1e9,0"),
                                r"--shift.*1000000000\.0 is not in the range -100000\.0<=x<=100000\.0"),
    "degrade/shift past the raster's extent": Case(
        "geotiles", DEGRADE("--shift", "0,400"),
        r"ortho\.tif: a shift of 0,400 m \(--shift V,V\) moves the image beyond its own 300 x 300 m extent"),
    "degrade/GSD leaves a few pixels": Case(
        "geotiles", DEGRADE("--gsd", "100"),
        r"ortho\.tif: a GSD of 100 m makes a 4 x 4 px output, below 8 a side: lower --gsd"),
    "degrade/GSD 1e300": Case("geotiles", DEGRADE("--gsd", "1e300"), r"'--gsd'.*0<x<=1000"),
    "degrade/blur 1e9": Case("geotiles", DEGRADE("--blur", "1e9"), r"'--blur'.*0<=x<=50"),
    "degrade/noise 1e300": Case("geotiles", DEGRADE("--noise", "1e300"), r"'--noise'.*0<=x<=255"),
    "degrade/gamma 1e-300": Case("geotiles", DEGRADE("--gamma", "1e-300"), r"'--gamma'.*0\.1<=x<=10"),
    "degrade/saturation inf": Case("geotiles", DEGRADE("--saturation", "inf"), r"'--saturation'"),
    "degrade/white balance 1e300": Case("geotiles", DEGRADE("--white-balance", "1e300,1,1"),
                                        r"'--white-balance'.*0<x<=10"),
    "degrade/seed past 32 bits": Case("geotiles", DEGRADE("--seed", HUGE), r"'--seed'.*0<=x<=4294967295"),
    # --- fly: the ranges, a survey that cannot fit, a plan past a sane size
    "fly/leg length 1e7": Case("geotiles", FLY("--leg-length", "1e7"),
                               r"'--leg-length'.*10000000\.0 is not in the range 0<x<=100000"),
    "fly/survey wider than the dataset": Case(
        "geotiles", FLY("--leg-length", "5000"),
        r"ds: a survey of 3 leg\(s\) of 5000 m, 25 m apart, spans 5,000 m, wider than the \d+ m the "
        r"dataset's locations span: .* lower --leg-length, --legs or --leg-spacing"),
    "fly/interval 1e-300": Case("geotiles", FLY("--interval", "1e-300"),
                                r"'--interval': 1e-300 is not in the range 0\.01<=x<=3600"),
    "fly/interval nan": Case("geotiles", FLY("--interval", "nan"), r"'--interval'.*not a finite number"),
    "fly/compass flips by two rules": Case(
        "geotiles", FLY("--compass-flip-every", "2", "--compass-flip-probability", "0.5"),
        r"--compass-flip-every and --compass-flip-probability are two rules for the same flips"),
    "fly/compass flips on legs of a random path": Case(
        "geotiles", FLY("--pattern", "random", "--compass-flip-every", "2"),
        r"--compass-flip-every flips the compass on legs, which only a lawnmower survey has"),
    "fly/compass offset nan": Case("geotiles", FLY("--compass-offset", "nan"),
                                   r"'--compass-offset'.*not a finite number"),
    "fly/compass noise negative": Case("geotiles", FLY("--compass-noise", "-5"),
                                       r"'--compass-noise'.*not in the range"),
    "fly/a million frames of random paths": Case(
        "geotiles", FLY("--pattern", "random", "--frames", "100000", "--flights", "100"),
        r"ds: the plan is 100 flight\(s\) of 100,000 frames .*, about [\d.]+ GB: more than 100,000 "
        r"frames a flight or 1,000,000 in all; lower --frames, lower --flights, or pass --force"),
    "fly/a survey of 3 million frames": Case(
        "geotiles", FLY("--leg-length", "300", "--legs", "10", "--leg-spacing", "1", "--speed", "0.1",
                        "--interval", "0.01"),
        r"the plan is 1 flight\(s\) of 3,009,001 frames \(3,009 m each at 0\.1 m/s, a frame every "
        r"0\.01 s\).*raise --speed or --interval, lower --flights, or pass --force"),
    "fly/tilt that sees the horizon": Case("geotiles", FLY("--max-tilt", "80"), r"would see the horizon"),
    "fly/legs 100000": Case("geotiles", FLY("--legs", "100000"), r"'--legs'.*1<=x<=1000"),
    "fly/speed 1e300": Case("geotiles", FLY("--speed", "1e300"), r"'--speed'.*0\.1<=x<=100"),
    "fly/flights 1e6": Case("geotiles", FLY("--flights", "1000000"), r"'--flights'.*1<=x<=10000"),
    "fly/leg direction 1e300": Case("geotiles", FLY("--leg-direction", "1e300"), r"'--leg-direction'"),
    "fly/altitude noise 1e300": Case("geotiles", FLY("--altitude-noise", "1e300"), r"'--altitude-noise'"),
    "fly/crab 1e300": Case("geotiles", FLY("--max-crab", "1e300"), r"'--max-crab'.*0<=x<=90"),
    "fly/seed past 32 bits": Case("geotiles", FLY("--seed", HUGE), r"'--seed'"),
    # --- workers against the machine's cores
    "cut/--dask local:100000": Case(
        "geotiles", CUT("--dask", "local:100000"),
        rf"local:100000: a local cluster asks for 100,000 worker processes, more than the {CORES} cores "
        r"of this machine; ask for fewer, or pass --force if you mean it"),
    "cut/--workers 100000": Case("geotiles", CUT("--workers", "100000"),
                                 rf"--workers asks for 100,000 worker processes, more than the {CORES} cores"),
    "cut/scale ratio 1e300": Case("geotiles", CUT("--scale-ratio", "1e300"), r"'--scale-ratio'.*0<x<=10"),
    "cut/spacing 1e300": Case("geotiles", CUT("--spacing", "1e300"), r"'--spacing'"),
    "simulate/--workers 100000": Case("geotiles", SIMULATE("--workers", "100000"), r"--workers asks for 100,000"),
    "simulate/jitter 1e300": Case("geotiles", SIMULATE("--jitter-m", "1e300"), r"'--jitter-m'.*0<=x<=1000"),
    "simulate/heading 1e300": Case("geotiles", SIMULATE("--heading", "1e300"), r"'--heading'.*-360<=x<=360"),
    "split/seed -1": Case("geotiles", lambda w: ["split", str(w / "ds"), "--test-fraction", "0.3", "--buffer",
                                                "20", "--seed", "-1"], r"'--seed': -1 is not in the range"),
    "split/block 1e300": Case("geotiles", lambda w: ["split", str(w / "ds"), "--test-fraction", "0.3",
                                                    "--buffer", "20", "--block", "1e300"], r"'--block'"),
    "photos/max offset 1e300": Case("geotiles", lambda w: ["photos", str(w / "photos" / "far"), "--out",
                                                          str(w / "ds"), "--max-offset", "1e300"],
                                    r"'--max-offset'"),
    # --- a flight's CSV, checked as the command line is
    "track/CSV heading NaN": Case("g2cl", FRAMES("frames_nan.csv"),
                                  r"frames_nan\.csv: column heading_deg has a value that is not a finite "
                                  r"number on line 3"),
    "track/CSV altitude -50": Case("g2cl", FRAMES("frames_low.csv"),
                                   r"frames_low\.csv: column altitude_m has -50 on line 2, outside > 0 and "
                                   r"<= 10000 m"),
    "track/CSV time inf": Case("g2cl", FRAMES("frames_inf.csv"),
                               r"frames_inf\.csv: column time_s has a value that is not a finite number on line 3"),
    "track/CSV heading 720": Case("g2cl", FRAMES("frames_heading.csv"),
                                  r"frames_heading\.csv: column heading_deg has 720 on line 3, outside -360 to "
                                  r"360 deg"),
    # --- g2cl's options
    "track/max speed 1e300": Case("g2cl", TRACK("--max-speed", "1e300"), r"'--max-speed'.*0<x<=100"),
    "track/temperature 1e-300": Case("g2cl", TRACK("--temperature", "1e-300"), r"'--temperature'.*0\.001<=x<=10"),
    "track/interval 1e-300": Case("g2cl", lambda w: ["track", *MODEL(w), "--index", str(w / "small"), "--photos",
                                                    str(w / "photos" / "far"), "--interval", "1e-300",
                                                    "--out", str(w / "o"), *G2], r"'--interval'"),
    "track/register sigma 1e300": Case("g2cl", TRACK("--register", "--register-sigma", "1e300"),
                                       r"'--register-sigma'"),
    "track/register-k 1e6": Case("g2cl", TRACK("--register", "--register-k", "1000000"),
                                 r"'--register-k'.*1<=x<=100"),
    "track/confidence radius 1e300": Case("g2cl", TRACK("--confidence-radius", "1e300"),
                                          r"'--confidence-radius'"),
    "localise/dense on tiles": Case("g2cl", LOCALISE("--register", "--matcher", "dense"),
                                    r"dense matcher searches a window of the map.*--register-on map"),
    "localise/unknown target": Case("g2cl", LOCALISE("--register", "--register-on", "moon"),
                                    r"'--register-on'"),
    "localise/top-k 1e6": Case("g2cl", LOCALISE("--top-k", "1000000"), r"'--top-k'.*1<=x<=100"),
    "localise/refine-k 1e6": Case("g2cl", LOCALISE("--refine-k", "1000000"), r"'--refine-k'"),
    "localise/heading 1e300": Case("g2cl", LOCALISE("--heading", "1e300"), r"'--heading'.*-360<=x<=360"),
    "localise/heading nan": Case("g2cl", LOCALISE("--heading", "nan"),
                                 r"'--heading'.*'nan' is not a finite number"),
    "localise/heading north": Case("g2cl", LOCALISE("--heading", "north"),
                                   r"'--heading'.*'north' is not a valid float"),
    "localise/heading sigma nan": Case("g2cl", LOCALISE("--heading-sigma", "nan"),
                                       r"'--heading-sigma'.*not a finite number"),
    "localise/heading sigma negative": Case("g2cl", LOCALISE("--heading-sigma", "-5"),
                                            r"'--heading-sigma'.*0<=x<=180"),
    "localise/heading sigma inf": Case("g2cl", LOCALISE("--heading-sigma", "inf"),
                                       r"'--heading-sigma'.*not a finite number"),
    "localise/turns 5": Case("g2cl", LOCALISE("--turns", "5"), r"'--turns'.*'5' is not one of '4', '8'"),
    "track/turns 0": Case("g2cl", TRACK("--turns", "0"), r"'--turns'.*'0' is not one of '4', '8'"),
    "track/heading sigma inf": Case("g2cl", TRACK("--heading-sigma", "inf"), r"'--heading-sigma'.*not a finite number"),
    "localise/calibration missing": Case("g2cl", LOCALISE("--calibration", "nowhere.json"),
                                         r"nowhere\.json: no such calibration file"),
    "localise/calibration not JSON": Case(
        "g2cl", lambda w: LOCALISE("--calibration", str(w / "options" / "calibration_text.json"))(w),
        r"calibration_text\.json: corrupt calibration \(not JSON"),
    "track/calibration of another kind": Case(
        "g2cl", lambda w: TRACK("--calibration", str(w / "options" / "calibration_other.json"))(w),
        r"calibration_other\.json: not a calibration"),
    "localise/calibration curve NaN": Case(
        "g2cl", lambda w: LOCALISE("--calibration", str(w / "options" / "calibration_nan.json"))(w),
        r"calibration_nan\.json: calibration: curve within_20m must hold finite numbers"),
    "localise/calibration of another model": Case(
        "g2cl", lambda w: LOCALISE("--calibration", str(w / "options" / "calibration_foreign.json"))(w),
        r"calibration_foreign\.json: calibration fitted for checkpoint 000000000000\.\.\., not for this "
        r"model"),
    "track/calibration from an older g2cl": Case(
        "g2cl", lambda w: TRACK("--calibration", str(w / "options" / "calibration_old.json"))(w),
        r"calibration_old\.json: calibration: no miss_ceiling .*fit it again with g2cl evaluate"),
    "localise/batch size 1e9": Case("g2cl", LOCALISE("--batch-size", "1000000000"), r"'--batch-size'.*1<=x<=4096"),
    "localise/radius 1e300": Case("g2cl", LOCALISE("--near", "10,45", "--radius", "1e300"), r"'--radius'"),
    "evaluate/depth 1e9": Case("g2cl", EVALUATE("--depth", "1000000000"), r"'--depth'.*10<=x<=10000"),
    "evaluate/refine-k 1e6": Case("g2cl", EVALUATE("--refine-k", "1000000"), r"'--refine-k'"),
    "gallery/batch size 1e9": Case("g2cl", lambda w: ["gallery", "build", *MODEL(w), "--index", str(w / "small"),
                                                     "--out", str(w / "g"), "--batch-size", "1000000000", *G2],
                                   r"'--batch-size'"),
    "train/--set seed=-1": Case("g2cl", TRAIN("--set", "seed=-1"), r"seed must be 0 to 4294967295, not -1"),
    "train/epochs 1e9": Case("g2cl", TRAIN("--epochs", "1000000000"), r"'--epochs'.*1<=x<=10000"),
    "train/--set tau=1e-9": Case("g2cl", TRAIN("--set", "tau=1e-9"), r"tau must be 0\.001 to 10, not 1e-09"),
    "train/batch size 1e9": Case("g2cl", TRAIN("--batch-size", "1000000000"), r"'--batch-size'"),
    "train/stop after 1e9": Case("g2cl", TRAIN("--stop-after", "1000000000"), r"'--stop-after'"),
    "train/decoding threads 100000": Case("g2cl", TRAIN("--workers", "100000"), r"'--workers'.*0<=x<=256"),
    # --- inputs that are not what they claim
    "localise/not an image, for a north-up model": Case(
        "g2cl", lambda w: ["localise", str(w / "models" / "notes.txt"), *MODEL(w), "--gallery",
                           str(w / "galleries" / "good"), "--out", str(w / "o.csv"), *G2],
        r"notes\.txt: not an image"),
    "track/a photo that is not an image": Case(
        "g2cl", lambda w: ["track", *MODEL(w), "--index", str(w / "small"), "--photos",
                           str(w / "options" / "not_images"), "--interval", "1", "--out", str(w / "o"), *G2],
        r"not_images/frame\.jpg: not an image \(no image format Pillow knows\)"),
    # --- a north-up model and frames without a heading: refused as localise refuses them
    "track/photos without a heading, north-up model": Case(
        "g2cl", lambda w: ["track", *MODEL(w), "--index", str(w / "small"), "--photos",
                           str(w / "options" / "no_heading"), "--interval", "2", "--out", str(w / "o"), *G2],
        r"no_heading/a\.jpg: no usable heading \(no DJI XMP yaw\) and the model was trained north-up; "
        r"give it with --heading DEG\|unknown, or pass --unrotated if the image is north-up already$"),
    "track/CSV with an empty heading, north-up model": Case(
        "g2cl", FRAMES("frames_no_heading.csv"),
        r"L001_uav_80\.jpg: no usable heading \(an empty heading_deg in the frames CSV\) and the model "
        r"was trained north-up; give it with --heading DEG\|unknown, or pass --unrotated"),
    "track/CSV with an empty heading, from a gallery": Case(
        "g2cl", lambda w: ["track", *MODEL(w), "--gallery", str(w / "galleries" / "good"), "--frames",
                           str(w / "options" / "frames_no_heading.csv"), "--out", str(w / "o"), *G2],
        r"L001_uav_80\.jpg: no usable heading \(an empty heading_deg in the frames CSV\)"),
    "import-denseuav/GPS file a symlink to /etc/passwd": Case(
        "geotiles", lambda w: ["import-denseuav", str(w / "options" / "denseuav_link"), "--out", str(w / "o")],
        r"Dense_GPS_train\.txt: line 1: expected '<path> E<lon> N<lat> \[<altitude>\]', found \d+ field"),
    # --- the pipeline scripts (a real process each)
    "train_region/epochs 1e9": Case("pipelines/train_region.py",
                                    lambda w: [ORTHO(w), "--out", str(w / "o"), "--epochs", "1000000000", "-q"],
                                    r"--epochs: '1000000000' is not 1 to 10000", marks=SLOW),
    "train_region/view 100000x100000": Case("pipelines/train_region.py",
                                            lambda w: [ORTHO(w), "--out", str(w / "o"), "--view-px",
                                                       "100000x100000", "-q"],
                                            r"view_size must be 8 to 4096 px", marks=SLOW),
    "train_denseuav/k -5": Case("pipelines/train_denseuav.py",
                                lambda w: [str(w / "denseuav"), "--setting", "1", "--out", str(w / "o"), "--k=-5",
                                           "-q"],
                                r"--k: '-5' is not a whole number of neighbours from 1 to 1024", marks=SLOW),
    "train_region/a user's folder: no advice --overwrite would refuse": Case(
        "pipelines/train_region.py", lambda w: [ORTHO(w), "--out", str(w / "user_folder"), "-q"],
        r"^(?!.*pass --overwrite).*user_folder: has no manifest .* will not replace it", marks=SLOW),
}


@pytest.mark.parametrize("name", [pytest.param(n, marks=c.marks) for n, c in CASES.items()])
def test_bad_option_or_input(name, extended, monkeypatch):
    case = CASES[name]
    before = tree_state(extended)
    code, stderr, ended = run_case(case, extended, monkeypatch)
    assert_one_line(case, code, stderr, ended)
    assert tree_state(extended) == before, "an input changed or something was left behind"


def test_a_denseuav_gps_file_is_described_never_quoted(extended, monkeypatch):
    """A GPS file that is a link to /etc/passwd: the message names the file and the line, and
    none of the linked file's contents."""
    first_line = Path("/etc/passwd").read_text().splitlines()[0]
    case = CASES["import-denseuav/GPS file a symlink to /etc/passwd"]
    _, stderr, _ = run_case(case, extended, monkeypatch)
    problem = stderr.split("Dense_GPS_train.txt: ", 1)[1]  # the path may hold any word
    assert problem.startswith("line 1: expected") and first_line not in problem
    assert not any(word in problem for word in re.split(r"[:/]", first_line) if len(word) > 2)


def test_force_is_the_way_past_the_worker_count(tmp_path):
    """What the message advises works: --force lets more workers than cores past the check,
    into the next one (a raster smaller than one tile), which stops the cut before it writes."""
    from geotiles.cut.dask import parse_dask
    from tests.rasters import position_raster

    ortho = position_raster(tmp_path / "o.tif", "EPSG:32633", 15.0, 45.0, extent_m=120, res_m=1.0)
    args = ["cut", str(ortho), "--out", str(tmp_path / "out"), "--size", "1e6", "--workers",
            str(CORES + 1)]
    refused = CliRunner().invoke(geotiles_main, args)
    assert refused.exit_code == 1 and "worker processes, more than" in refused.output
    forced = CliRunner().invoke(geotiles_main, [*args, "--force"])
    assert forced.exit_code == 1 and "smaller than one 1e+06 m tile" in forced.output, forced.output
    assert not (tmp_path / "out").exists()
    assert parse_dask(f"local:{CORES + 1}", force=True) == CORES + 1
    assert parse_dask(f"local:{CORES}") == CORES


def test_force_is_the_way_past_a_flight_plan_of_many_frames():
    """The plan check refuses a million frames unless forced, never a survey that cannot fit."""
    import numpy as np
    import pandas as pd

    from geotiles.errors import InputError
    from geotiles.flight import FlightConfig, check_flight_plan

    # 11 x 11 locations 20 m apart: 200 m a side, about 283 m corner to corner
    lon, lat = np.meshgrid(15.0 + np.arange(11) * 20 / 78_850, 45.0 + np.arange(11) * 20 / 111_132)
    locations = pd.DataFrame({"lon": lon.ravel(), "lat": lat.ravel()})
    many = FlightConfig(pattern="random", frames=100_000, flights=20)
    assert many.frames_per_flight() == 100_000
    with pytest.raises(InputError, match="of 100,000 frames .* more than 100,000 frames a flight "
                                         "or 1,000,000 in all; lower frames, lower flights, or "
                                         "pass force=True"):
        check_flight_plan(many, locations, 20.0, Path("/tmp"))
    check_flight_plan(many, locations, 20.0, Path("/tmp"), force=True)
    survey = FlightConfig(legs=3, leg_length_m=200.0, leg_spacing_m=20.0, speed_m_s=5.0,
                          frame_interval_s=2.0)
    # 3 legs of 200 m and 2 cross-overs of 20 m, a frame every 10 m, the first at 0 m
    assert survey.path_length_m() == 640.0 and survey.frames_per_flight() == 65
    check_flight_plan(survey, locations, 20.0, Path("/tmp"))
    wide = FlightConfig(legs=3, leg_length_m=400.0, leg_spacing_m=20.0)
    for force in (False, True):
        with pytest.raises(InputError, match=r"spans 402 m, wider than the 32\d m"):
            check_flight_plan(wide, locations, 20.0, Path("/tmp"), force=force)


def test_a_training_stage_says_what_it_does_and_names_itself_when_memory_runs_out():
    """`g2cl train` under a memory limit printed nothing for minutes, then a traceback: each
    stage now says what it starts (unless quiet), and memory that runs out in it is one line."""
    from g2cl.train.stages import stage
    from geotiles.errors import InputError

    said = []
    with stage("building the encoder (mobilenet_v2, weights imagenet)", said.append):
        pass
    assert said == ["building the encoder (mobilenet_v2, weights imagenet)"]
    with pytest.raises(InputError) as caught, stage("building the encoder", None):
        raise MemoryError()
    assert str(caught.value) == ("not enough memory for building the encoder; free memory or "
                                 "raise the process's limit (ulimit -v)")
    with pytest.raises(InputError) as caught, stage("epoch 1 of 2", None, sized=True):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: "
                           "can't allocate memory: you tried to allocate 1073741824 bytes.")
    assert caught.value.worded({"batch_size": "--batch-size", "image_size": "--image-size"}).problem == (
        "not enough memory for epoch 1 of 2; lower --batch-size or --image-size")
    with pytest.raises(RuntimeError, match="something else"), stage("epoch 1", None):
        raise RuntimeError("something else")  # not memory: left as it is


# --- devices and FIFOs inside an input (issue: a FIFO among the photos hung the command) --------
#
# Not in the shared world, whose tree_state reads every file: they live in a folder of their own,
# and a thread opens each FIFO for writing whenever a reader blocks on it, so a regression fails
# its test (the reader sees an empty file) instead of hanging the suite.


def _unblock_fifos(fifos: list[Path], stop: threading.Event) -> None:
    while not stop.wait(0.2):
        for fifo in fifos:
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:  # ENXIO: nobody is reading it, as it should be
                pass


def special_state(root: Path) -> dict[str, tuple]:
    """Every entry under ``root`` by what it is, regular files by their bytes (nothing else is
    opened)."""
    state = {}
    for path in sorted(root.rglob("*")):
        mode = path.lstat().st_mode
        content = path.read_bytes() if stat.S_ISREG(mode) else None
        state[str(path.relative_to(root))] = (stat.S_IFMT(mode), content)
    return state


@pytest.fixture(scope="module")
def specials(world, tmp_path_factory):  # noqa: F811 (the imported fixture)
    """Photos beside a FIFO, frames CSVs naming a FIFO and /dev/zero, a copy of the world's
    `small` dataset whose last satellite tile is a FIFO."""
    from geotiles.index import read_index

    root = tmp_path_factory.mktemp("specials")
    photos = root / "photos_fifo"
    photos.mkdir()
    write_photo(photos / "a.jpg", lon=LON0, lat=LAT0)  # GPS, no heading
    (root / "only_fifo").mkdir()
    fifos = [photos / "x.jpg", root / "only_fifo" / "x.jpg"]
    (root / "frames_fifo.csv").write_text("path,time_s,heading_deg\nphotos_fifo/a.jpg,0,0\n"
                                          "photos_fifo/x.jpg,1,0\n")
    (root / "frames_zero.csv").write_text("path,time_s,heading_deg\nphotos_fifo/a.jpg,0,0\n"
                                          "/dev/zero,1,0\n")
    shutil.copytree(world / "small", root / "fifo_tile")
    tiles = read_index(root / "fifo_tile").tiles
    last = root / "fifo_tile" / tiles.loc[tiles["platform"] == "satellite", "location"].iloc[-1]
    last.unlink()
    fifos.append(last)
    for fifo in fifos:
        os.mkfifo(fifo)
    stop = threading.Event()
    rescuer = threading.Thread(target=_unblock_fifos, args=(fifos, stop), daemon=True)
    rescuer.start()
    yield root
    stop.set()
    rescuer.join()


S = lambda *parts: "{s}/" + "/".join(parts)  # noqa: E731 (a path in the specials folder)
SPECIAL_CASES = {
    "track/--photos with a FIFO among them": (
        "g2cl", ["track", "--checkpoint", "{w}/models/good.pt", "--index", "{w}/small", "--photos",
                 S("photos_fifo"), "--interval", "2", "--out", S("o"), *G2],
        r"photos_fifo/x\.jpg: is a FIFO \(named pipe\), not a photo$"),
    "photos/a FIFO among the photos": (
        "geotiles", ["photos", S("photos_fifo"), "--out", "{w}/ds"],
        r"photos_fifo/x\.jpg: is a FIFO \(named pipe\), not a photo$"),
    "photos/a FIFO alone, --skip-bad": (
        "geotiles", ["photos", S("only_fifo"), "--out", "{w}/ds", "--skip-bad"],
        r"only_fifo: no usable photo \(all were skipped\)"),
    "localise/a FIFO in the folder": (
        "g2cl", ["localise", S("photos_fifo"), "--checkpoint", "{w}/models/good.pt", "--gallery",
                 "{w}/galleries/good", "--heading", "0", "--out", S("o.csv"), *G2],
        r"photos_fifo/x\.jpg: is a FIFO \(named pipe\), not an image file$"),
    "track/frames CSV names a FIFO": (
        "g2cl", ["track", "--checkpoint", "{w}/models/good.pt", "--index", "{w}/small", "--frames",
                 S("frames_fifo.csv"), "--out", S("o"), *G2],
        r"photos_fifo/x\.jpg: is a FIFO \(named pipe\), not an image file$"),
    "track/frames CSV names /dev/zero": (
        "g2cl", ["track", "--checkpoint", "{w}/models/good.pt", "--index", "{w}/small", "--frames",
                 S("frames_zero.csv"), "--out", S("o"), *G2],
        r"Error: /dev/zero: is a character device, not an image file$"),
    "gallery build/a tile image is a FIFO": (
        "g2cl", ["gallery", "build", "--checkpoint", "{w}/models/good.pt", "--index", S("fifo_tile"),
                 "--out", S("g"), "--batch-size", "1", *G2],
        r"fifo_tile/\S+\.jpg: is a FIFO \(named pipe\), not an image file$"),
    "evaluate/a tile image is a FIFO": (
        "g2cl", ["evaluate", "--checkpoint", "{w}/models/good.pt", "--index", S("fifo_tile"),
                 "--out", S("e"), *G2],
        r"fifo_tile/\S+\.jpg: is a FIFO \(named pipe\), not an image file$"),
}


@pytest.mark.parametrize("name", list(SPECIAL_CASES))
def test_a_fifo_or_device_inside_an_input_is_refused_unopened(name, specials, world):  # noqa: F811
    program, args, problem = SPECIAL_CASES[name]
    before, before_specials = tree_state(world), special_state(specials)
    main = geotiles_main if program == "geotiles" else g2cl_main
    result = CliRunner().invoke(main, [a.format(w=world, s=specials) for a in args])
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.stderr
    assert result.exit_code == 1, result.stderr
    assert len(lines) == 1, f"expected one line on stderr:\n{result.stderr}"
    assert re.search(problem, lines[0]), lines[0]
    assert tree_state(world) == before, "an input changed or something was left behind"
    assert special_state(specials) == before_specials, "a FIFO was opened or something left behind"


def test_the_library_refuses_a_fifo_before_opening_it(specials):
    """Every opener of an image or photo, called directly: the FIFO named, never opened; a
    photo import with skip_bad lists it among the skipped."""
    import geopandas as gpd

    from g2cl.model.images import check_image_files, load_resized
    from g2cl.position.inputs import image_files
    from g2cl.train.cache import build_image_cache
    from geotiles.errors import InputError
    from geotiles.photo_pose import check_decodes, read_pose
    from geotiles.photos import photo_tiles

    fifo = specials / "photos_fifo" / "x.jpg"
    for call in (lambda: read_pose(fifo), lambda: read_pose(fifo, require_gps=False),
                 lambda: check_decodes(fifo)):
        with pytest.raises(InputError, match=r"x\.jpg: is a FIFO \(named pipe\), not a photo$"):
            call()
    for call in (lambda: load_resized(fifo, 16), lambda: check_image_files([Path("/dev/zero")]),
                 lambda: image_files([specials / "photos_fifo"]),
                 lambda: build_image_cache([fifo], 16, specials / "cache")):
        with pytest.raises(InputError, match=r"is (a FIFO \(named pipe\)|a character device), "
                                             r"not an image file$"):
            call()
    assert not (specials / "cache").exists()
    locations = gpd.GeoDataFrame({"location_id": ["L0"], "lon": [LON0], "lat": [LAT0]},
                                 geometry=gpd.points_from_xy([LON0], [LAT0]), crs="EPSG:4326")
    found = photo_tiles([specials / "photos_fifo" / "a.jpg", fifo], locations, specials,
                        skip_bad=True)
    assert len(found.tiles) == 1 and len(found.skipped) == 1
    assert found.skipped[0].endswith("x.jpg: is a FIFO (named pipe), not a photo")


# --- track: the way out that localise gives (--heading, --unrotated) ---------------------------


def test_track_takes_localises_heading_and_unrotated(extended, tmp_path):
    """Photos without a heading for a north-up model: refused (the table), tracked as they are
    with --unrotated, or turned by --heading; the options are localise's own."""
    import pandas as pd

    from g2cl.cli.localise import localise
    from g2cl.cli.track import track

    def options(command):
        return {p.name: (p.opts, p.help, p.type.__class__, p.is_flag) for p in command.params
                if p.name in ("headings", "unrotated")}

    assert options(track) == options(localise) and len(options(track)) == 2
    base = ["track", *MODEL(extended), "--index", str(extended / "small"), "--photos",
            str(extended / "options" / "no_heading"), "--interval", "2", *G2]
    for extra, heading in ((["--unrotated"], None), (["--heading", "30"], 30.0)):
        out = tmp_path / f"t{len(extra)}"
        result = CliRunner().invoke(g2cl_main, [*base, *extra, "--out", str(out)])
        assert result.exit_code == 0, result.output
        table = pd.read_csv(out / "track.csv")
        assert len(table) == 2
        if heading is None:
            assert table["heading_deg"].isna().all()
        else:
            assert (table["heading_deg"] == heading).all()
    refused = CliRunner().invoke(g2cl_main, ["track", *MODEL(extended), "--index", str(extended / "small"),
                                             "--heading", "30", "--out", str(tmp_path / "x"), *G2])
    assert refused.exit_code == 2 and "--heading DEG goes with --photos or --frames" in refused.output


def test_track_sequences_names_its_python_arguments_for_a_missing_heading(extended):
    from g2cl.deploy.engines import load_engine
    from g2cl.position.sequences import photo_sequence
    from g2cl.position.track import check_headings
    from geotiles.errors import InputError

    engine = load_engine(extended / "models" / "good.pt")
    assert engine.card.north_up
    sequence = photo_sequence(extended / "options" / "no_heading", interval_s=2.0)
    with pytest.raises(InputError, match=r"a\.jpg: no usable heading \(no DJI XMP yaw\) .* give it "
                                         r"with a heading_deg per frame \(Sequence\.heading_deg\), "
                                         r"or pass unrotated=True"):
        check_headings([sequence], north_up=True)
    check_headings([sequence], north_up=True, unrotated=True)
    check_headings([sequence], north_up=False)


# --- a write past the file size limit, or onto a full disk, whichever library made it -----------

SAMPLE = REPO / "sample" / "banepa_sample.tif"
LIMIT = 50 * 1024  # `ulimit -f 50`


def _geotiles_limited(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", "import sys; from geotiles.cli import main; "
         "sys.argv[0] = 'geotiles'; main()", *args],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT, LIMIT)))


@pytest.mark.parametrize("command, out", [
    # GDAL's GeoTIFF writer: libtiff printed "_tiffWriteProc: File too large." twice, then
    # "TIFFAppendToStrip:Write error at scanline 0"
    (["degrade", str(SAMPLE)], "lim.tif"),
    # the tiles fit, the GeoPackage does not: SQLite's "no such table: gpkg_contents"
    (["cut", str(SAMPLE), "--scales", "1", "--size", "62", "--tile-px", "32"], "lim"),
])
def test_a_file_size_limit_is_one_line_whichever_gdal_driver_hit_it(tmp_path, command, out):
    result = _geotiles_limited(tmp_path, *command, "--out", out)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(lines) == 1, result.stderr
    assert lines[0] == (f"Error: file too large writing {tmp_path / out} (files may hold at most "
                        f"{LIMIT:,} bytes here: see ulimit -f)")
    assert list(tmp_path.iterdir()) == []


def test_a_gdal_write_onto_a_full_disk_is_disk_full(tmp_path, monkeypatch):
    """GDAL names no cause for a write that found no room; the file system's room does."""
    import pyogrio.errors

    from geotiles import failures, journal
    from geotiles.failures import failure_message, out_of_room

    written = tmp_path / ".x.k3j.partial.tif"
    written.write_bytes(b"II*\x00")
    out = tmp_path / "x.tif"
    assert out_of_room(written, out) is None  # room left, no limit: not the cause
    real = os.statvfs

    def full(path):
        room = real(path)
        return os.statvfs_result((room.f_bsize, room.f_frsize, room.f_blocks, 0, 0, room.f_files,
                                  room.f_ffree, room.f_favail, room.f_flag, room.f_namemax))

    monkeypatch.setattr(failures.os, "statvfs", full)
    cause = out_of_room(written, out)
    assert cause.errno == errno.ENOSPC and cause.filename == str(out)
    assert failure_message(cause) == f"disk full writing {out}"
    journal.begin()
    journal.declare(tmp_path / "ds")
    gpkg = pyogrio.errors.DataLayerError("Error while writing batch to OGR layer: sqlite3_exec("
                                         "INSERT INTO gpkg_contents ...) failed: no such table: "
                                         "gpkg_contents")
    assert failure_message(gpkg) == f"disk full writing {tmp_path / 'ds'}"
    read = pyogrio.errors.DataSourceError(f"{tmp_path / 'in.gpkg'}: not recognized as a supported "
                                          "file format")
    assert "disk full" not in failure_message(read)  # a read that fails on a full disk is a read
    journal.begin()
