"""The decoded-image cache: every image of a run decoded once into a uint8 memmap."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from stat import S_ISREG

import numpy as np

from geotiles.errors import InputError
from geotiles.outputs import free_disk_bytes, process_alive, record

from ..model.images import _headings, check_image_files, ground_square, load_resized


def cache_file(cache_dir: str | os.PathLike, paths: Sequence[Path], size: int,
               headings: Sequence[float] | None = None, ground: bool = False) -> Path:
    """Where the cache of these images at this size lives; the name changes with any file's
    path, size, modification time or north-up turn, so a stale cache is never read. A device,
    FIFO or socket among them is refused here, before a decoding thread would block on it."""
    digest = hashlib.sha256(str(size).encode())
    for path, heading in zip(paths, _headings(headings, len(paths))):
        try:
            stat = os.stat(path)
        except OSError as exc:
            raise InputError(path, f"image listed in the index is missing ({exc.strerror})") from None
        if not S_ISREG(stat.st_mode):
            check_image_files([path])  # one stat more, for what is not a regular file only
        digest.update(f"{path}\0{stat.st_size}\0{stat.st_mtime_ns}\0{heading!r}\n".encode())
    kind = "ground" if ground else "images"
    return Path(cache_dir) / f"{kind}-{size}px-{digest.hexdigest()[:16]}.npy"


def _remove_orphans(target: Path) -> None:
    """Remove the partial caches of builds whose process is gone (killed with SIGKILL)."""
    for partial in target.parent.glob(f".{target.name}.*.partial"):
        pid = partial.name[len(target.name) + 2:-len(".partial")]
        if pid.isdigit() and not process_alive(int(pid)):
            partial.unlink(missing_ok=True)


def build_image_cache(paths: Sequence[Path], size: int, cache_dir: str | os.PathLike, *,
                      headings: Sequence[float] | None = None, workers: int = 2,
                      progress: bool = False, ground: bool = False) -> np.ndarray:
    """uint8 (N, size, size, 3) memmap of the resized images, decoded once and then reused;
    ``ground``: each view's :func:`g2cl.model.images.ground_square` at its (finite) heading.

    Written under a temporary name and renamed when complete, so an interrupted build leaves
    nothing that a later run could take for a cache.
    """
    from tqdm import tqdm

    headings = _headings(headings, len(paths))
    target = cache_file(cache_dir, paths, size, headings, ground)
    load = ground_square if ground else load_resized
    if target.is_file():
        return np.load(target, mmap_mode="r")
    needed = len(paths) * size * size * 3
    free = free_disk_bytes(target.parent)
    if needed > free:
        raise InputError(target.parent, f"the decoded-image cache of {len(paths):,} images at "
                                        f"{size} px needs {needed / 1e9:.1f} GB, {free / 1e9:.1f} GB "
                                        "are free there; lower image_size or free space")
    target.parent.mkdir(parents=True, exist_ok=True)
    _remove_orphans(target)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.partial")
    try:
        array = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8,
                                          shape=(len(paths), size, size, 3))
        with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
            decoded = pool.map(lambda row: load(paths[row], size, headings[row], checked=True),
                               range(len(paths)))
            for row, pixels in enumerate(tqdm(decoded, total=len(paths), disable=not progress,
                                              desc="decode", leave=False)):
                array[row] = pixels
        array.flush()
        del array
        os.replace(tmp, target)
        record([target])  # a run folder's list names its cache (geotiles.ownership)
    finally:
        if tmp.exists():
            tmp.unlink()
    return np.load(target, mmap_mode="r")
