"""Two writers to one output: the second stops at once naming the holder, the first finishes, and
the output is whole: every tile the index lists is on disk, one run's files only."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from geotiles.index import read_index
from geotiles.outputs import lock_path, locked
from tests.rasters import position_raster
from tests.test_data import make_dataset

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def start(module: str, *args: str) -> subprocess.Popen:
    code = f"import sys; from {module} import main; sys.argv[0] = {module.split('.')[0]!r}; main()"
    return subprocess.Popen([sys.executable, "-c", code, *args], env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def pause_holding_lock(path: Path, process: subprocess.Popen, seconds: float = 120) -> None:
    """Stop ``process`` (SIGSTOP) as soon as ``path``, its lock, holds the holder's note (the
    file is made a moment before the note is written in it): it is then mid-job holding the
    lock, however fast the job, until :func:`resume`."""
    deadline = time.monotonic() + seconds

    def noted() -> bool:
        try:
            return path.stat().st_size > 0
        except FileNotFoundError:
            return False

    while not noted():
        assert process.poll() is None, f"the first writer ended early: {process.communicate()}"
        assert time.monotonic() < deadline, "the first writer never took its lock"
        time.sleep(0.005)
    process.send_signal(signal.SIGSTOP)


def resume(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGCONT)


@pytest.mark.slow
def test_two_cuts_to_one_out(tmp_path):
    raster = position_raster(tmp_path / "in.tif", "EPSG:32633", 15.0, 45.0, extent_m=400, res_m=0.25)
    out = tmp_path / "ds"
    args = ("cut", str(raster), "--out", str(out), "--size", "60", "--spacing", "10",
            "--tile-px", "64", "-q", "--overwrite")
    first = start("geotiles.cli", *args)
    pause_holding_lock(lock_path(out), first)
    second = start("geotiles.cli", *args)
    _, second_err = second.communicate(timeout=120)
    resume(first)
    _, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err
    assert second.returncode == 1
    assert "is in use by process" in second_err and "geotiles" in second_err
    assert len(second_err.strip().splitlines()) == 1
    index = read_index(out)
    missing = [p for p in index.tiles["location"] if not (out / p).is_file()]
    assert not missing and len(index.tiles) == len(list((out / "satellite").rglob("*.jpg")))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "in.tif"]  # no staging left


@pytest.mark.slow
def test_two_trainings_to_one_run_folder(tmp_path):
    dataset = make_dataset(tmp_path / "data", splits={0: "test", 1: "test", 2: "buffer"})
    run = tmp_path / "run"
    common = ("train", "--index", str(dataset), "--out", str(run), "--weights", "random",
              "--image-size", "32", "--batch-size", "8", "--device", "cpu", "--workers", "1", "-q")
    first = start("g2cl.cli", *common, "--epochs", "3", "--seed", "1")
    pause_holding_lock(lock_path(run), first)
    second = start("g2cl.cli", *common, "--epochs", "2", "--seed", "2", "--overwrite")
    _, second_err = second.communicate(timeout=300)
    resume(first)
    _, first_err = first.communicate(timeout=600)
    assert first.returncode == 0, first_err
    assert second.returncode == 1 and "is in use by process" in second_err, second_err
    config = yaml.safe_load((run / "config.yaml").read_text())
    assert (config["epochs"], config["seed"]) == (3, 1)  # the first run's files only
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert rows[-1].split(",")[0] == "3"


def test_a_second_process_cannot_update_a_held_index(tmp_path):
    dataset = make_dataset(tmp_path / "ds")
    before = (dataset / "index.gpkg").read_bytes()
    with locked(dataset):
        process = start("geotiles.cli", "neighbours", str(dataset), "--k", "3")
        _, err = process.communicate(timeout=120)
    assert process.returncode == 1
    assert "is in use by process" in err and str(os.getpid()) in err
    assert (dataset / "index.gpkg").read_bytes() == before


def test_a_half_made_output_held_by_another_process_is_named_busy_not_ownerless(tmp_path):
    # A job that holds the lock has made its folder and not yet its manifest. A second job's
    # early check must say it is in use, not that it was "not made by this version".
    from geotiles.outputs import OutputBusy, check_destination

    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.csv").write_text("epoch\n")
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from geotiles.outputs import locked\n"
         f"with locked({str(out)!r}):\n    print('held', flush=True); time.sleep(60)"],
        env=ENV, text=True, stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OutputBusy, match=f"is in use by process {holder.pid}"):
            check_destination(out, overwrite=True)
    finally:
        holder.kill()
        holder.wait()
    # Nobody holds it now (a killed holder's lock is let go): the ownership rule speaks again.
    with pytest.raises(Exception, match="has no manifest"):
        check_destination(out, overwrite=True)
    # Its own holder is not refused by its own lock.
    with locked(out):
        with pytest.raises(Exception, match="has no manifest"):
            check_destination(out, overwrite=True)
