"""`geotiles cut --dask`: the same cut, its work units run as the tasks of a Dask cluster.

The plan's work units (:func:`geotiles.cut.plan.work_units`, the one partition that ``--workers``
uses too: the spatial chunks, the last ones split into bands of rows) become tasks. Each task
cuts its tiles from windowed reads of the inputs into its own shard, a folder beside the output,
``.OUT.shards/<plan digest>-<unit>/``: the tiles under their final relative paths and the unit's
part of the index, its kept rows, in ``kept.npy``. A shard is built under a temporary name and
renamed whole, so it is complete or absent. A task whose worker dies is run again elsewhere
(Dask reschedules it), and one that fails is retried (``retries=``).

Each complete shard is merged into a staged folder as soon as its task ends, while the others
run (its tiles hard-linked; the shard itself stays as it is until the end). When every shard is
in, the index is written from their rows by the very function of a local cut, and the staged
folder replaces the output in one rename (:func:`geotiles.outputs.staged_folder`); the shards
are then removed. So the output holds the same tables, the same tile bytes and the same ids as
a local cut, and a run stopped at any point leaves complete shards for a rerun to reuse.

A rerun after an interruption reuses the complete shards whose name carries the digest of its
own plan (options, grid, inputs with their sizes and times, version); any other shard, of
another plan or left half-made by a killed task, is removed first: shards of two plans never mix.
All of it happens under the output's lock.

Dask is imported only here, so a cut without ``--dask`` does not pay for it.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from distributed import Client  # imported for real only in a Dask cut
import hashlib
import json
import os
import shutil
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import __version__
from ..errors import InputError
from ..limits import check_workers
from ..outputs import check_destination, locked, staged_folder
from ..timing import StageTimes
from .index_rows import TileRow, tile_path
from .plan import CutOptions, Plan, WorkUnit, check_plan, plan_cut, work_units
from .read import keep_datasets_open_for
from .run import GDAL_CACHE_BYTES, _run_unit, finish_cut, import_index_meanwhile

KEPT_FILE = "kept.npy"
# A shard's kept rows: the fields of TileRow, in its order.
KEPT_DTYPE = np.dtype(list(zip(TileRow._fields, ("<i8", "<i4", "<i4", "<f8"))))
# A task that fails (not one whose worker died: Dask reruns those by itself) is tried this often more.
# How long a failed cut waits for cancelled tasks' last writes before it gives up on them.
SETTLE_S = 30.0
RETRIES = 2
CONNECT_TIMEOUT_S = 10
# The cluster of `local:N`, as close to local processes in CPU time as it goes: no stack
# sampling every 10 ms; no MALLOC_TRIM_THRESHOLD_ in the workers' environment (it also pins
# glibc's mmap threshold at 128 kB, so that every tile-sized buffer is mapped and faulted in
# afresh: 5x the page faults, measured); event-loop and system checks every second or five,
# not every 20 and 500 ms (idle, 0.07 -> 0.03 CPU seconds per second over the cluster,
# measured). Worth setting on the workers of a cluster of your own too.
LOCAL_WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.nanny.pre-spawn-environ": {
        "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.admin.system-monitor.gil.enabled": False,
}


def shard_folder(out: str | os.PathLike) -> Path:
    out = Path(os.path.abspath(out))
    return out.parent / f".{out.name}.shards"


def plan_digest(plan: Plan) -> str:
    """Names a plan: the same options, grid and inputs (down to their size and time) give the
    same digest, so a rerun knows which shards it may reuse."""
    inputs = []
    for source_plan in plan.sources:
        source = source_plan.source
        try:
            stat = os.stat(source.path)
            stamp = [stat.st_size, stat.st_mtime_ns]
        except OSError:  # a GDAL virtual path (/vsis3/...): named by the path alone
            stamp = None
        inputs.append([str(source.path), stamp, source.epoch, list(source.bands), source.nodata,
                       [source.scaling.low, source.scaling.high], source_plan.ground_res_m])
    grid = plan.grid
    facts = [__version__, asdict(plan.options), grid.crs_wkt,
             [grid.origin_x, grid.origin_y, grid.spacing, grid.rows, grid.cols], inputs]
    return hashlib.sha256(json.dumps(facts, sort_keys=True).encode()).hexdigest()[:16]


def parse_dask(dask: str, *, force: bool = False) -> int | str:
    """``local`` (a worker per core), ``local:N``, or a scheduler address (kept as given). A
    local cluster of more workers than cores is refused unless ``force``."""
    if dask == "local":
        return os.cpu_count() or 1
    if dask.startswith("local:"):
        count = dask.removeprefix("local:")
        if not count.isdigit() or int(count) < 1:
            raise InputError(dask, "a local cluster is local:N, N a whole number of workers >= 1")
        check_workers(int(count), force=force, what="a local cluster", path=dask)
        return int(count)
    return dask


@contextmanager
def dask_client(dask: str | Client, *, force: bool = False) -> Iterator[Client]:
    """A distributed Client for ``dask``: a Client (used as it is), ``local[:N]`` (a LocalCluster
    of N one-thread worker processes, closed at the end; more than the cores only with
    ``force``) or a scheduler's address."""
    from dask import config as dask_config
    from distributed import Client, LocalCluster

    if isinstance(dask, Client):
        yield dask
        return
    target = parse_dask(dask, force=force)
    if isinstance(target, int):
        with dask_config.set(LOCAL_WORKER_CONFIG), LocalCluster(
                n_workers=target, threads_per_worker=1, processes=True,
                dashboard_address=None) as cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(target, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        raise InputError(dask, f"cannot reach this Dask scheduler ({' '.join(str(exc).split())})") from None
    with client:
        yield client


def cut_shard(plan: Plan, unit: WorkUnit, shards: str, name: str, digest: str) -> tuple[int, dict[str, float]]:
    """One task: cut ``unit`` into the shard ``shards/name``, published by one rename.
    Returns (locations done, seconds per stage)."""
    final = Path(shards) / name
    if final.is_dir():  # published by an earlier run of this task
        return unit.stop - unit.start, {}
    keep_datasets_open_for(digest)
    # The writer's process id in the name: whoever looks can tell whose half-made shard it is.
    temporary = Path(shards) / f".tmp-{os.getpid()}-{name}-{uuid.uuid4().hex[:8]}"
    temporary.mkdir()
    try:
        done, kept, seconds = _run_unit(plan, unit, temporary)
        np.save(temporary / KEPT_FILE, np.array(kept, dtype=KEPT_DTYPE))
        try:
            os.rename(temporary, final)
        except OSError:
            if not final.is_dir():
                raise
            # another run of this task published the same shard first: the same bytes
    finally:
        if temporary.exists():
            shutil.rmtree(temporary, ignore_errors=True)
    return done, seconds


def _link(source: str, target: str) -> None:
    """The shard's file into the staged output: a hard link, or a copy where links are refused."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def merge_shard(plan: Plan, shard: Path, staging: Path, made: set) -> list[TileRow]:
    """One complete shard's tiles into ``staging`` (``made``: the folders made there so far);
    returns its index rows. Paths as strings: pathlib's joins doubled the time of 26,543 links."""
    options = plan.options
    rows = [TileRow(*row) for row in np.load(shard / KEPT_FILE).tolist()]
    ids = plan.grid.location_ids(np.array([row.location for row in rows], np.int64)) if rows else []
    source, target = f"{shard}{os.sep}", f"{staging}{os.sep}"
    for row, location_id in zip(rows, ids):
        relative = tile_path(plan.sources[row.source].source.epoch, row.scale, location_id,
                             options.image_format)
        folder = os.path.dirname(relative)
        if folder not in made:
            os.makedirs(target + folder, exist_ok=True)
            made.add(folder)
        _link(source + relative, target + relative)
    return rows


def cut_on_dask(rasters: Iterable[str | os.PathLike], out: str | os.PathLike, options: CutOptions, *,
                dask: str | Client, overwrite: bool = False,
                force: bool = False, progress: bool = False, times: StageTimes | None = None) -> Path:
    """:func:`geotiles.cut.run.cut` with its work units run on a Dask cluster (see the module)."""
    import rasterio

    times = times or StageTimes()
    rasters = list(rasters)
    if isinstance(dask, str):
        parse_dask(dask, force=force)  # a malformed or oversized local cluster fails at once
    out = check_destination(out, rasters, overwrite=overwrite, command="geotiles cut")
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_BYTES):
        with times.stage("plan"):
            plan = plan_cut(rasters, options)
        check_plan(plan, out, force=force)
        digest = plan_digest(plan)
        shards = shard_folder(out)
        with locked(out), _removed_on_bad_input(shards):
            with dask_client(dask, force=force) as client:
                workers = max(1, sum(client.nthreads().values()))
                units = work_units(plan, workers)
                names = [f"{digest}-{unit.name}" for unit in units]
                _clear_other_shards(shards, set(names))
                import_index_meanwhile()
                with staged_folder(out, "geotiles cut", rasters, overwrite=overwrite) as staging:
                    kept, made = [], set()

                    def merge(shard: Path) -> None:  # while the other tasks run
                        with times.stage("merge"):
                            kept.extend(merge_shard(plan, shard, staging, made))

                    _run_tasks(client, plan, units, shards, names, digest, progress, times, merge)
                    kept.sort()
                    finish_cut(plan, kept, staging, out, times)
                # The shards go while the cluster closes (0.3-0.4 s each at 26,543 tiles).
                cleanup = threading.Thread(target=shutil.rmtree, args=(shards,), kwargs={"ignore_errors": True})
                cleanup.start()
            cleanup.join()
    from ..index import INDEX_FILE

    return out / INDEX_FILE


@contextmanager
def _removed_on_bad_input(shards: Path) -> Iterator[None]:
    """On bad input, which a rerun of this plan would meet again, remove the shards once the
    cluster is closed, and again until they stay gone: a task that was running when its
    future was cancelled goes on in its worker thread and may still write a tile or two."""
    try:
        yield
    except InputError:
        gone = 0
        deadline = time.monotonic() + SETTLE_S
        while gone < 3 and time.monotonic() < deadline:
            shutil.rmtree(shards, ignore_errors=True)
            time.sleep(0.2)
            gone = gone + 1 if not shards.exists() else 0
        raise


def _clear_other_shards(shards: Path, names: set[str]) -> None:
    """Leave only complete shards of this plan's units (the caller holds the output's lock)."""
    shards.mkdir(parents=True, exist_ok=True)
    for entry in shards.iterdir():
        if entry.name in names:
            continue
        if entry.is_dir():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def _run_tasks(client, plan, units, shards: Path, names, digest, progress, times, merge) -> None:
    """Run the units not yet in a complete shard; ``merge`` each complete shard, the ones found
    first, then each as its task ends. If a task or a merge fails, the tasks not started are
    cancelled and those still running waited for (their shards stay complete for a rerun)
    before its error is raised: nothing writes into the shards once the caller has it."""
    from distributed import as_completed

    run = uuid.uuid4().hex[:8]  # task keys of their own: a long-lived cluster keeps old results
    todo = [(unit, name) for unit, name in zip(units, names) if not (shards / name).is_dir()]
    futures = {
        client.submit(cut_shard, plan, unit, str(shards), name, digest, key=f"geotiles-cut-{name}-{run}",
                      retries=RETRIES, pure=False): name
        for unit, name in todo
    }
    bar = tqdm(total=plan.grid.size, unit="loc", desc="cut (dask)", disable=not progress)
    failure = None
    with bar:
        waiting = {name for _, name in todo}
        for unit, name in zip(units, names):
            if name not in waiting:
                bar.update(unit.stop - unit.start)
                merge(shards / name)
        for future in as_completed(futures):
            if future.cancelled():
                continue
            try:
                done, seconds = future.result()
            except Exception as exc:  # noqa: BLE001 - raised below, once no task writes
                if failure is None:
                    failure = exc
                    client.cancel([f for f in futures if not f.done()])
                continue
            times.add(seconds)
            bar.update(done)
            if failure is None:
                try:
                    merge(shards / futures[future])
                except Exception as exc:  # noqa: BLE001 - raised below, once no task writes
                    failure = exc
    if failure is not None:
        raise failure
