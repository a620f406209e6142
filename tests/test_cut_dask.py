"""geotiles cut --dask: shards merged into the local cut's very dataset, a killed worker, an
interrupted merge, reruns that reuse only their own plan's shards."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from benchmarks.regions import SHARED_DATA
from geotiles.cut import CutOptions, cut
from geotiles.cut.dask import cut_on_dask, shard_folder
from geotiles.index import read_index
from tests.rasters import position_raster
from tests.test_cut import _tree_digest

TILE = CutOptions(scales=2, spacing_m=20, size_m=40, scale_ratio=1.5, tile_px=33, image_format="jpg")


def _same_dataset(a, b) -> None:
    """The same tables (geometry included) and the same files, byte for byte."""
    one, two = read_index(a), read_index(b)
    assert one.tiles.equals(two.tiles) and one.locations.equals(two.locations)
    assert one.meta == two.meta
    assert _tree_digest(a) == _tree_digest(b)


@pytest.fixture
def thread_client():
    """Two one-thread workers in this process: the library's own path, without process start-up."""
    from distributed import Client

    with Client(processes=False, n_workers=2, threads_per_worker=1, dashboard_address=None) as client:
        yield client


def test_interrupted_merge_leaves_no_output_and_a_rerun_reuses_only_its_own_plans_shards(
        tmp_path, monkeypatch, thread_client):
    import geotiles.cut as cut_module
    import geotiles.cut.dask as cut_dask

    monkeypatch.setattr(cut_module.plan, "CHUNK_BUFFER_PX", 100)  # several chunks on a tiny raster
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 200, 1.0)
    out = tmp_path / "out"
    linked = []
    real_link = cut_dask._link

    def failing_link(source, target):  # the merge dies after a few files
        if len(linked) == 5:
            raise OSError(28, "No space left on device", str(target))
        linked.append(target)
        real_link(source, target)

    monkeypatch.setattr(cut_dask, "_link", failing_link)
    with pytest.raises(OSError, match="No space left"):
        cut_on_dask([raster], out, TILE, dask=thread_client)
    assert not out.exists()
    assert not list(tmp_path.glob(".out.*.partial")) and not (tmp_path / ".out.lock").exists()
    shards = sorted(shard_folder(out).iterdir())
    assert len(shards) > 2 and all(not s.name.startswith(".") for s in shards)  # all complete
    inodes = {s.name: s.stat().st_ino for s in shards}

    # A rerun of the same plan cuts nothing again: it merges the very shard folders it finds.
    monkeypatch.setattr(cut_dask, "_link", real_link)
    seen = {}
    real_merge = cut_dask.merge_shard
    monkeypatch.setattr(cut_dask, "merge_shard",
                        lambda plan, path, staging, made: seen.update({path.name: path.stat().st_ino})
                        or real_merge(plan, path, staging, made))
    cut_on_dask([raster], out, TILE, dask=thread_client)
    assert seen == inodes
    assert not shard_folder(out).exists()
    cut([raster], tmp_path / "local", TILE)
    _same_dataset(out, tmp_path / "local")

    # Shards of another plan (other options, the same unit names) are never mixed in. The
    # interrupted overwrite leaves the finished dataset as it was.
    before = _tree_digest(out)
    monkeypatch.setattr(cut_dask, "_link", failing_link)
    linked.clear()
    with pytest.raises(OSError):
        cut_on_dask([raster], out, TILE, dask=thread_client, overwrite=True)
    assert _tree_digest(out) == before
    assert sorted(s.name for s in shard_folder(out).iterdir()) == sorted(inodes)
    monkeypatch.setattr(cut_dask, "_link", real_link)
    seen.clear()
    lower = CutOptions(**{**TILE.__dict__, "quality": 60})
    cut_on_dask([raster], out, lower, dask=thread_client, overwrite=True)
    assert len(seen) == len(inodes) and not set(seen) & set(inodes)  # every unit cut again
    cut([raster], tmp_path / "lower_local", lower)
    _same_dataset(out, tmp_path / "lower_local")


@pytest.mark.slow
@pytest.mark.shared_data
@pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"{SHARED_DATA} is absent")
def test_local_cluster_with_a_worker_killed_mid_task_gives_the_local_cut(tmp_path, monkeypatch):
    """A LocalCluster of two worker processes; one is killed (SIGKILL) while it writes a shard.
    Its task runs again and the output is the local cut's: same tables, same tile bytes."""
    import geotiles.cut as cut_module

    monkeypatch.setattr(cut_module.plan, "CHUNK_BUFFER_PX", 100)  # 30 chunks of the 1.2 x 0.9 km tile
    raster = SHARED_DATA / "massgis_1m" / "22978945_15.tif"  # nodata=255 areas: the validity path
    options = CutOptions(scales=2, size_m=100, spacing_m=25, tile_px=32)
    out = tmp_path / "dask"
    killed = []

    def kill_a_writer():
        deadline = time.monotonic() + 120
        while not killed and time.monotonic() < deadline:
            for entry in shard_folder(out).glob(".tmp-*"):  # a task in progress: .tmp-PID-...
                pid = int(entry.name.split("-")[1])
                os.kill(pid, signal.SIGKILL)
                killed.append((pid, entry.name))
                return
            time.sleep(0.002)

    killer = threading.Thread(target=kill_a_writer, daemon=True)
    killer.start()
    cut_on_dask([raster], out, options, dask="local:2")
    killer.join()
    assert killed, "no task was caught in progress"
    assert not shard_folder(out).exists()
    cut([raster], tmp_path / "local", options)
    _same_dataset(out, tmp_path / "local")
    assert len(read_index(out).tiles) > 2000


def test_a_failed_merge_waits_for_the_tasks_still_running(tmp_path, monkeypatch, thread_client):
    """The first shard's merge fails while the other tasks still run: the error is raised only
    once they have published their shards, so every shard is complete for a rerun."""
    import geotiles.cut as cut_module
    import geotiles.cut.dask as cut_dask

    monkeypatch.setattr(cut_module.plan, "CHUNK_BUFFER_PX", 100)
    raster = position_raster(tmp_path / "r.tif", "EPSG:32633", 15.0, 47.0, 200, 1.0)
    out = tmp_path / "out"
    real_shard = cut_dask.cut_shard
    units = cut_module.work_units(cut_module.plan_cut([raster], TILE), 2)
    first = units[0].name

    def slow_after_the_first(plan, unit, shards, name, digest):  # pickled: no shared state
        if unit.name != first:
            time.sleep(1.0)  # still running when the first shard's merge fails
        return real_shard(plan, unit, shards, name, digest)

    def failing_link(source, target):
        raise OSError(28, "No space left on device", str(target))

    monkeypatch.setattr(cut_dask, "cut_shard", slow_after_the_first)
    monkeypatch.setattr(cut_dask, "_link", failing_link)
    with pytest.raises(OSError, match="No space left"):
        cut_on_dask([raster], out, TILE, dask=thread_client)
    shards = sorted(shard_folder(out).iterdir())
    assert len(units) > 2 and len(shards) == len(units)
    assert all(not s.name.startswith(".") for s in shards)
