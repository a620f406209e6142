"""Images into tensors: decoding, one resize shared by training and evaluation, a decoded-image
cache, tensor augmentation, and the pair tables a training run draws its batches from.

On a small CPU the JPEG decode of a tile costs more than the encoder's step on it, so training
decodes each image once into a uint8 memmap (``images-<S>px-<key>.npy``) and every epoch after
the first build reads batches from it by fancy indexing; the page cache shares it between DDP
ranks. Augmentation then runs on whole batches of tensors, on the training device.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from geotiles.appearance import SensorGapRanges, apply_sensor_gap, draw_sensor_gap, to_uint8
from geotiles.errors import InputError
from geotiles.index import Index, index_path
from geotiles.outputs import free_disk_bytes, process_alive
from geotiles.split import TRAIN, VAL

from .backbones import autocast_dtype
from .config import TrainConfig
from .model import Encoder
from .queries import Selection, select_tiles

RESAMPLE = Image.Resampling.BILINEAR


# --- one resize for training and evaluation ------------------------------------------------------


def resized_array(image: Image.Image, size: int, heading_deg: float | None = None) -> np.ndarray:
    """(size, size, 3) uint8 RGB: the image squeezed to a square, as paper 3.1's uniform size.

    With a ``heading_deg`` (the compass bearing of the image's top edge, which a UAV knows from
    its magnetometer even when GPS is jammed) the view is first turned north-up and cut to the
    central square that every heading keeps (side = short side / sqrt 2), so that it has the
    orientation of the north-up satellite tiles; see :func:`north_up`.

    A JPEG that is not decoded yet is decoded at the smallest 1/2^n scale still at least
    ``size`` wide (PIL's draft mode), several times faster than a full decode for large photos;
    training and evaluation both come through here, so they see identical pixels.
    """
    if image.format in ("JPEG", "MPO"):  # DJI cameras write MPO: a JPEG plus a preview
        image.draft("RGB", (size, size) if heading_deg is None else (2 * size, 2 * size))
    image = image.convert("RGB")
    if heading_deg is not None and np.isfinite(heading_deg):
        image = north_up(image, heading_deg)
    return np.array(image.resize((size, size), RESAMPLE), dtype=np.uint8)


def north_up(image: Image.Image, heading_deg: float) -> Image.Image:
    """The view turned so that north is up, cropped to a square no heading leaves corners in.

    The image's top edge faces ``heading_deg`` (clockwise from north), so north lies
    ``heading_deg`` counter-clockwise from it: turning the picture clockwise by that much puts
    north up. The largest square inside a W x H frame turned by any angle has side
    min(W, H) / sqrt(2); a fixed side keeps the ground size of the crop the same for all headings.
    """
    side = min(image.size) / np.sqrt(2.0)
    turned = image.rotate(-heading_deg, resample=RESAMPLE, expand=False)
    cx, cy = image.size[0] / 2, image.size[1] / 2
    return turned.crop((round(cx - side / 2), round(cy - side / 2), round(cx + side / 2), round(cy + side / 2)))


def load_resized(path: str | os.PathLike, size: int, heading_deg: float | None = None) -> np.ndarray:
    try:
        with Image.open(path) as image:
            return resized_array(image, size, heading_deg)
    except Image.DecompressionBombError as exc:
        raise InputError(path, f"its header claims a huge image ({exc})".split(", could be")[0]
                         ) from None
    except (OSError, ValueError, SyntaxError) as exc:  # UnidentifiedImageError is an OSError
        raise InputError(path, f"cannot be read as an image ({exc})") from None


def normalise(images: Tensor, mean: Sequence[float], std: Sequence[float]) -> Tensor:
    """uint8 (N, 3, S, S) or float in [0, 1] -> float normalised with the backbone's statistics."""
    if images.dtype == torch.uint8:
        images = images.float() / 255.0
    mean_t = torch.tensor(mean, dtype=images.dtype, device=images.device)[:, None, None]
    std_t = torch.tensor(std, dtype=images.dtype, device=images.device)[:, None, None]
    return (images - mean_t) / std_t


def eval_transform(encoder: Encoder, image_size: int | None) -> Callable[[Image.Image], Tensor]:
    """PIL image -> normalised (3, S, S) float tensor, exactly as training fed the encoder."""
    size = image_size or encoder.input_size

    def transform(image: Image.Image) -> Tensor:
        pixels = torch.from_numpy(resized_array(image, size)).permute(2, 0, 1)
        return normalise(pixels[None], encoder.mean, encoder.std)[0]

    return transform


def _device_autocast(device: torch.device, encoder: Encoder):
    dtype = autocast_dtype(device, encoder.backbone_name)
    return torch.autocast(device.type, dtype=dtype, enabled=dtype is not None)


@torch.no_grad()
def embed_arrays(encoder: Encoder, images: np.ndarray, *, batch_size: int = 64,
                 device: str | torch.device = "cpu", indices: np.ndarray | None = None,
                 progress: bool = False, view: str | None = None) -> Tensor:
    """Embeddings (N, D) float32 on the CPU of uint8 (M, S, S, 3) images (``indices`` of them),
    all of one ``view`` (g2cl.model.VIEWS; needed by an encoder with per-view batch norm)."""
    from tqdm import tqdm

    device = torch.device(device)
    was_training = encoder.training
    encoder.eval()
    order = np.arange(len(images)) if indices is None else np.asarray(indices)
    chunks = []
    try:
        for start in tqdm(range(0, len(order), batch_size), disable=not progress, desc="embed",
                          leave=False):
            batch = torch.from_numpy(np.ascontiguousarray(images[order[start:start + batch_size]]))
            batch = normalise(batch.to(device).permute(0, 3, 1, 2), encoder.mean, encoder.std)
            with _device_autocast(device, encoder):
                chunks.append(encoder(batch, view=view).float().cpu())
    finally:
        encoder.train(was_training)
    if not chunks:
        return torch.empty((0, encoder.embed_dim))
    return torch.cat(chunks)


@torch.no_grad()
def embed_images(encoder: Encoder, paths: Sequence[str | os.PathLike], *, image_size: int | None,
                 headings: Sequence[float] | None = None, batch_size: int = 64,
                 device: str | torch.device = "cpu", progress: bool = False,
                 view: str | None = None) -> Tensor:
    """Embeddings (N, D) float32 on the CPU of image files, in eval mode; decoding the next
    batch (in a thread) overlaps the encoder's work on this one. ``headings``: per image, the
    bearing to turn it north-up by (NaN: as it is). ``view``: as :func:`embed_arrays`."""
    from tqdm import tqdm

    size = image_size or encoder.input_size
    paths = list(paths)
    headings = _headings(headings, len(paths))
    batches = [range(start, min(start + batch_size, len(paths))) for start in range(0, len(paths), batch_size)]
    if not batches:
        return torch.empty((0, encoder.embed_dim))

    def decode(rows):
        return np.stack([load_resized(paths[row], size, headings[row]) for row in rows])

    chunks = []
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(decode, batches[0])
        for number in tqdm(range(len(batches)), disable=not progress, desc="embed", leave=False):
            arrays = pending.result()
            if number + 1 < len(batches):
                pending = pool.submit(decode, batches[number + 1])
            chunks.append(embed_arrays(encoder, arrays, batch_size=batch_size, device=device,
                                       view=view))
    return torch.cat(chunks)


# --- the decoded-image cache --------------------------------------------------------------------


def _headings(headings, count: int) -> np.ndarray:
    if headings is None:
        return np.full(count, np.nan)
    headings = np.asarray(headings, dtype=np.float64)
    if headings.shape != (count,):
        raise ValueError(f"{len(headings)} headings for {count} images")
    return headings


def cache_file(cache_dir: str | os.PathLike, paths: Sequence[Path], size: int,
               headings: Sequence[float] | None = None) -> Path:
    """Where the cache of these images at this size lives; the name changes with any file's
    path, size, modification time or north-up turn, so a stale cache is never read."""
    digest = hashlib.sha256(str(size).encode())
    for path, heading in zip(paths, _headings(headings, len(paths))):
        try:
            stat = os.stat(path)
        except OSError as exc:
            raise InputError(path, f"image listed in the index is missing ({exc.strerror})") from None
        digest.update(f"{path}\0{stat.st_size}\0{stat.st_mtime_ns}\0{heading!r}\n".encode())
    return Path(cache_dir) / f"images-{size}px-{digest.hexdigest()[:16]}.npy"


def _remove_orphans(target: Path) -> None:
    """Remove the partial caches of builds whose process is gone (killed with SIGKILL)."""
    for partial in target.parent.glob(f".{target.name}.*.partial"):
        pid = partial.name[len(target.name) + 2:-len(".partial")]
        if pid.isdigit() and not process_alive(int(pid)):
            partial.unlink(missing_ok=True)


def build_image_cache(paths: Sequence[Path], size: int, cache_dir: str | os.PathLike, *,
                      headings: Sequence[float] | None = None, workers: int = 2,
                      progress: bool = False) -> np.ndarray:
    """uint8 (N, size, size, 3) memmap of the resized images, decoded once and then reused.

    Written under a temporary name and renamed when complete, so an interrupted build leaves
    nothing that a later run could take for a cache.
    """
    from tqdm import tqdm

    headings = _headings(headings, len(paths))
    target = cache_file(cache_dir, paths, size, headings)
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
            decoded = pool.map(lambda row: load_resized(paths[row], size, headings[row]), range(len(paths)))
            for row, pixels in enumerate(tqdm(decoded, total=len(paths), disable=not progress,
                                              desc="decode", leave=False)):
                array[row] = pixels
        array.flush()
        del array
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
    return np.load(target, mmap_mode="r")


# --- augmentation on tensors --------------------------------------------------------------------


PAIR_DRAWS = 3  # per pair: turn the pair?, mirror it?, how many quarter turns
AUGMENT_DRAWS = 8  # per image: augment?, three colour factors, shift x, shift y, turn, scale


def augment(images: Tensor, pair_draws: Tensor, draws: Tensor, *, probability: float,
            jitter: float, shift: float = 0.0, turn_deg: float = 0.0,
            scale: float = 0.0) -> Tensor:
    """Geometric and colour augmentation of one side of a batch: uint8 (B, 3, S, S) -> float in
    [0, 1].

    Views are matched north-up, so a view must never be taught to match the mirror image or a
    quarter turn of its tile. The big geometric changes therefore come from ``pair_draws``
    (B, PAIR_DRAWS), which the caller passes identically for the satellite and the UAV side of a
    batch: with chance ``probability`` a pair is mirrored left-right (chance 1/2) and then turned
    by 0-3 quarter turns, both sides alike, so the pair stays a north-up match of a (mirrored,
    turned) world.

    ``draws`` (B, AUGMENT_DRAWS) are each side's own: with chance ``probability`` an image gets
    brightness, contrast and saturation factors in [1 - jitter, 1 + jitter] and a small
    similarity about its centre (shift up to ``shift`` of its side per axis, turn up to
    ``turn_deg``, scale in [1 - scale, 1 + scale]): the heading, position and altitude error
    that a real UAV's view has against its tile. All draws are uniform [0, 1) numbers drawn by
    the caller, so a run augments identically on any device, after a resume, and split over
    DDP ranks.
    """
    pair_draws = pair_draws.to(device=images.device, dtype=torch.float32)
    draws = draws.to(device=images.device, dtype=torch.float32)
    x = images.float() / 255.0
    x = _pair_geometry(x, pair_draws, probability)
    chosen = draws[:, 0] < probability
    if shift > 0 or turn_deg > 0 or scale > 0:
        x = _small_similarity(x, draws[:, 4:8], chosen, shift=shift, turn_deg=turn_deg,
                              scale=scale)
    factors = torch.where(chosen[:, None], 1.0 + jitter * (2.0 * draws[:, 1:4] - 1.0), 1.0)
    return _colour_jitter(x, factors[:, :, None, None, None])


def _pair_geometry(x: Tensor, pair_draws: Tensor, probability: float) -> Tensor:
    """The mirror and quarter turns of each pair (see :func:`augment`)."""
    chosen = pair_draws[:, 0] < probability
    mirror = (chosen & (pair_draws[:, 1] < 0.5))[:, None, None, None]
    turns = torch.where(chosen, (pair_draws[:, 2] * 4).floor().clamp(0, 3), 0.0)
    x = torch.where(mirror, x.flip(-1), x)
    turned = x
    for quarter in (1, 2, 3):
        turned = torch.where((turns == quarter)[:, None, None, None],
                             x.rot90(quarter, dims=(-2, -1)), turned)
    return turned


def _small_similarity(x: Tensor, draws: Tensor, chosen: Tensor, *, shift: float,
                      turn_deg: float, scale: float) -> Tensor:
    """Each chosen image resampled (bilinear, borders reflected) under its own small shift,
    turn and scale about the centre; the others are left untouched."""
    signed = 2.0 * draws - 1.0  # (B, 4) in [-1, 1)
    angle = torch.deg2rad(turn_deg * signed[:, 2])
    factor = 1.0 + scale * signed[:, 3]
    cos, sin = torch.cos(angle) / factor, torch.sin(angle) / factor
    # affine_grid maps output to input coordinates in [-1, 1]: a shift of s sides is 2 s there.
    theta = torch.stack([torch.stack([cos, -sin, 2 * shift * signed[:, 0]], dim=1),
                         torch.stack([sin, cos, 2 * shift * signed[:, 1]], dim=1)], dim=1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    moved = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection",
                          align_corners=False)
    return torch.where(chosen[:, None, None, None], moved, x)


def _colour_jitter(x: Tensor, factors: Tensor) -> Tensor:
    """Brightness, contrast and saturation, as torchvision's colour jitter (fixed order)."""
    brightness, contrast, saturation = factors[:, 0], factors[:, 1], factors[:, 2]
    x = (x * brightness).clamp(0.0, 1.0)
    grey = _luma(x)
    x = ((x - grey.mean(dim=(2, 3), keepdim=True)) * contrast
         + grey.mean(dim=(2, 3), keepdim=True)).clamp(0.0, 1.0)
    grey = _luma(x)
    return ((x - grey) * saturation + grey).clamp(0.0, 1.0)


def randomise_appearance(pixels: np.ndarray, seeds: np.ndarray, *, probability: float,
                         strength: float, group: int = 1, colour: float = 0.0,
                         mix: float = 0.0) -> np.ndarray:
    """A copy of uint8 (N, S, S, 3) images, each given with chance ``probability`` its own
    sensor gap (geotiles.appearance, ranges at ``strength``; with chance ``colour`` within it,
    another sensor's bands and colour processing; with chance ``mix``, a second gap over part of
    the image).

    Rows come in consecutive groups of ``group`` images of one location (a batch's V pairs);
    colour transfer takes its reference from the image's group, i.e. another epoch's tile of
    the same ground when the pairs were drawn epoch first. ``seeds`` (N,): one per image, drawn
    by the caller, from which everything about that image is drawn; a group never straddles two
    DDP ranks, so a run is the same on any device and split over ranks (numpy on the CPU,
    before the images go to the device)."""
    ranges = SensorGapRanges(colour_chance=colour, mix_chance=mix).scaled(strength)
    out = np.array(pixels, dtype=np.uint8, copy=True)
    for row, seed in enumerate(seeds):
        rng = np.random.default_rng(int(seed))
        if rng.random() >= probability:
            continue
        gap = draw_sensor_gap(rng, ranges)
        first = row - row % group
        reference = pixels[first + int(rng.integers(group))].astype(np.float32) / 255.0
        image = pixels[row].astype(np.float32) / 255.0
        out[row] = to_uint8(apply_sensor_gap(image, gap, rng, reference))
    return out


def _luma(x: Tensor) -> Tensor:
    """ITU-R 601 luma (B, 1, H, W), the grey torchvision's colour jitter blends towards."""
    return (0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])


# --- what a run trains and validates on ---------------------------------------------------------


@dataclass
class PairTables:
    """The images of a run and, per location row of the index, which of them it has.

    ``images``: absolute paths, the row order of the cache. ``satellite_of[row]`` and
    ``uav_of[row]``: positions in ``images`` of that location's tiles (empty arrays when it has
    none). ``train_rows``: locations with both kinds, split 'train' (or all, when unsplit).
    Validation: UAV views of the 'val' locations against every satellite tile of every location.
    An index with no 'val' has no validation queries: its test views are never read in training,
    so nothing a run picks (best.pt) is picked on them.
    """

    images: list[Path]
    headings: np.ndarray  # per image, the bearing that turns it north-up; NaN: none
    image_epoch: np.ndarray  # per image, a code of its epoch (acquisition date); 0 when unknown
    satellite_of: list[np.ndarray]
    uav_of: list[np.ndarray]
    train_rows: np.ndarray
    query_images: np.ndarray
    query_rows: np.ndarray
    gallery_images: np.ndarray
    gallery_rows: np.ndarray
    lonlat: np.ndarray  # (L, 2) location centres

    @property
    def has_validation(self) -> bool:
        return len(self.query_images) > 0


def pair_tables(index: Index, config: TrainConfig) -> PairTables:
    """Which images each location has, for training and validation; InputError when the index
    leaves nothing to train on."""
    source = index_path(index.root)
    tiles = select_tiles(index, Selection.of(config))
    locations = index.locations
    row_of = {location_id: row for row, location_id in enumerate(locations["location_id"])}
    rows = tiles["location_id"].map(row_of)
    if rows.isna().any():
        orphan = tiles.loc[rows.isna(), "tile_id"].iloc[0]
        raise InputError(source, f"tile {orphan!r} names a location the index does not have")
    split = locations["split"].to_numpy()
    unsplit = not (split != "").any()
    is_train = np.ones(len(locations), bool) if unsplit else split == TRAIN
    is_query = split == VAL

    tile_rows = rows.to_numpy(dtype=np.int64)
    platform = tiles["platform"].to_numpy()
    satellite = platform == "satellite"
    # The cache holds every satellite tile (the gallery) and the UAV views that are trained on
    # or validated on; the views of buffer and test locations are never read.
    wanted = satellite | (platform == "uav") & (is_train | is_query)[tile_rows]
    images = [index.image_path(p) for p in tiles["location"].to_numpy()[wanted]]
    headings = np.where(satellite, np.nan, tiles["heading_deg"].to_numpy(np.float64))[wanted]
    if not config.north_up:
        headings[:] = np.nan
    epoch_names = tiles["epoch"].fillna("").astype(str).to_numpy()[wanted]
    image_epoch = np.unique(epoch_names, return_inverse=True)[1].ravel().astype(np.int64)
    image_rows = tile_rows[wanted]
    image_is_satellite = satellite[wanted]
    satellite_of = _group(np.flatnonzero(image_is_satellite), image_rows, len(locations))
    uav_of = _group(np.flatnonzero(~image_is_satellite), image_rows, len(locations))

    has_both = np.array([len(s) > 0 and len(u) > 0 for s, u in zip(satellite_of, uav_of)])
    train_rows = np.flatnonzero(is_train & has_both)
    if len(train_rows) == 0:
        raise InputError(source, "no training location has both a satellite tile and a UAV view "
                                 "(after the setting, scale and altitude filters)")
    query_images = np.flatnonzero(~image_is_satellite & is_query[image_rows])
    gallery_images = np.flatnonzero(image_is_satellite)
    return PairTables(
        images=images,
        headings=headings,
        image_epoch=image_epoch,
        satellite_of=satellite_of,
        uav_of=uav_of,
        train_rows=train_rows,
        query_images=query_images,
        query_rows=image_rows[query_images],
        gallery_images=gallery_images,
        gallery_rows=image_rows[gallery_images],
        lonlat=locations[["lon", "lat"]].to_numpy(dtype=np.float64),
    )


def _group(members: np.ndarray, member_rows: np.ndarray, count: int) -> list[np.ndarray]:
    """For each of ``count`` location rows, the members (ascending) that belong to it."""
    order = np.argsort(member_rows[members], kind="stable")
    sorted_members = members[order]
    bounds = np.searchsorted(member_rows[sorted_members], np.arange(count + 1))
    return [sorted_members[bounds[row]:bounds[row + 1]] for row in range(count)]
