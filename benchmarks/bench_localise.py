"""Per-frame latency of localisation, stage by stage, and search in synthetic galleries of millions.

    python -m benchmarks.bench_localise [--tiles 1000000] [--threads 1] [--out benchmarks/results/localise.md]

Stages, each timed per frame (p50 / p95 over --frames frames, after a warm-up):

- decode: a real DJI photo (4000 x 2250, ../shared/data/brighton_uav; else a JPEG of the
  embedded sample scaled to that size), opened with PIL's draft mode as g2cl.model.images does;
- north-up: the turn by the photo's heading, the crop and the resize to the network's side;
- embed: the default encoder (mobilenet_v2, 128 px, 1280-D, untrained weights: the speed does
  not depend on them) at batch 1, torch against onnxruntime, the same thread count;
- search: a synthetic gallery of --tiles unit vectors at the default encoder's 1280 dimensions,
  stored float16 as `g2cl gallery build --float16` stores it; exact (g2cl.search.retrieval.search)
  against faiss IVF-PQ with exact re-scoring of its 100 candidates (g2cl.search.gallery), with
  Recall@1 against exact on --queries queries;
- whole frame: decode + north-up + onnxruntime embed + faiss search, timed end to end.

Synthetic gallery: each vector is a point of a random 32-dimensional subspace (standing in for
the low intrinsic dimension of real embeddings) plus isotropic noise, normalised; a query is a
gallery vector plus noise of norm 0.5, normalised (cosine about 0.9 with its tile). Recall and
speed of an approximate index depend on this model of the data: real galleries must be measured
on their own (`g2cl gallery build --faiss` prints its Recall@1 when it builds).

    python -m benchmarks.bench_localise --gallery-plan --tiles 10000000 --dim 128 \
        --out benchmarks/results/gallery_plan_10m.md

``--gallery-plan`` measures what docs/gallery-100m.md needs instead: the default encoder's
throughput at batch --batch on --threads threads (torch and onnxruntime: images per second of
one core), and the search with a prior radius in a synthetic gallery of --tiles tiles on a 20 m
grid, the lon/lat cell index (g2cl.search.cells, what `--near/--radius` uses) against a haversine scan of
every tile centre (what it did before), same queries, same run, results checked equal.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from geotiles.outputs import write_text_atomic

from .measure import load_average, peak_rss_mb, ratio, repeat_seconds, rss_bytes, stopwatch
from .regions import REGIONS, REPO, SAMPLE, SHARED_DATA

PHOTOS = SHARED_DATA / REGIONS["brighton"].photos
LATENT_DIM, NOISE_NORM, QUERY_NOISE_NORM = 32, 0.3, 0.5


def percentiles(seconds) -> tuple[float, float]:
    ms = np.asarray(seconds) * 1000
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 95))


def a_photo(folder: Path) -> tuple[Path, float]:
    """A real DJI photo and its gimbal yaw, else the sample at the DJI size with heading 30."""
    from PIL import Image

    from geotiles.photos import read_pose

    if PHOTOS.is_dir():
        path = sorted(PHOTOS.glob("*.JPG"))[0]
        return path, read_pose(path).heading_deg
    import rasterio

    with rasterio.open(SAMPLE) as dataset:
        pixels = np.moveaxis(dataset.read([1, 2, 3]), 0, -1)
    path = folder / "frame.jpg"
    Image.fromarray(pixels).resize((4000, 2250)).save(path, quality=90)
    return path, 30.0


def frame_stages(photo: Path, heading: float, size: int, frames: int) -> dict:
    from PIL import Image

    from g2cl.model.images import RESAMPLE, north_up

    def decode():
        with Image.open(photo) as image:
            image.draft("RGB", (2 * size, 2 * size))
            return image.convert("RGB")

    decoded = decode()
    return {
        "decode": repeat_seconds(decode, frames, warmup=2),
        "north-up": repeat_seconds(
            lambda: np.array(north_up(decoded, heading).resize((size, size), RESAMPLE)), frames,
            warmup=2),
    }


def embed_stages(size: int, frames: int, threads: int, folder: Path):
    """(torch times, onnxruntime times, the onnx encoder, max |cosine - 1| between them)."""
    import torch

    from g2cl.deploy.export import export_onnx
    from g2cl.deploy.onnx import OnnxEncoder
    from g2cl.model.embed import embed_arrays
    from g2cl.model.encoder import build_encoder
    from g2cl.train.checkpoints import capture_rng_state, save_checkpoint
    from g2cl.train.config import TrainConfig

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    encoder = build_encoder("mobilenet_v2", "random").eval()
    optimizer = torch.optim.AdamW(encoder.parameters())
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    save_checkpoint(folder / "model.pt", model=encoder, optimizer=optimizer, scheduler=scheduler,
                    epoch=1, config=TrainConfig(weights="random", image_size=size),
                    rng_state=capture_rng_state(), metrics={})
    export_onnx(folder / "model.pt", folder / "model.onnx")
    onnx_encoder = OnnxEncoder(folder / "model.onnx", threads=threads)
    image = np.random.default_rng(0).integers(0, 256, (1, size, size, 3), dtype=np.uint8)
    torch_times = repeat_seconds(lambda: embed_arrays(encoder, image, batch_size=1), frames, warmup=5)
    onnx_times = repeat_seconds(lambda: onnx_encoder.embed(image), frames, warmup=5)
    a, b = embed_arrays(encoder, image).numpy()[0], onnx_encoder.embed(image)[0]
    return torch_times, onnx_times, onnx_encoder, float(abs(a @ b - 1))


def synthetic_gallery(count: int, dim: int, seed: int = 0, path: Path | None = None) -> np.ndarray:
    """(count, dim) float16 unit vectors, made in chunks (float32 only one chunk at a time);
    with ``path``, in a memory-mapped .npy file there (a gallery larger than memory, as a
    gallery at that size is read: the search and the re-scoring read pages, not the whole)."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.standard_normal((dim, LATENT_DIM)))[0].T.astype(np.float32)
    out = (np.empty((count, dim), np.float16) if path is None
           else np.lib.format.open_memmap(path, "w+", np.float16, (count, dim)))
    for start in range(0, count, 50_000):
        rows = min(50_000, count - start)
        latent = rng.standard_normal((rows, LATENT_DIM), dtype=np.float32)
        latent /= np.linalg.norm(latent, axis=1, keepdims=True)
        noise = rng.standard_normal((rows, dim), dtype=np.float32)
        noise *= NOISE_NORM / np.linalg.norm(noise, axis=1, keepdims=True)
        chunk = latent @ basis + noise
        out[start:start + rows] = chunk / np.linalg.norm(chunk, axis=1, keepdims=True)
    return out


def noisy_queries(gallery: np.ndarray, count: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(gallery), count, replace=False)
    noise = rng.standard_normal((count, gallery.shape[1]), dtype=np.float32)
    noise *= QUERY_NOISE_NORM / np.linalg.norm(noise, axis=1, keepdims=True)
    queries = gallery[rows].astype(np.float32) + noise
    return queries / np.linalg.norm(queries, axis=1, keepdims=True)


def search_stages(tiles: int, dim: int, queries: int, exact_queries: int, folder: Path,
                  memmap: Path | None = None) -> dict:
    import faiss

    from g2cl.search.approximate import FAISS_CANDIDATES, build_faiss, faiss_candidates, rescore
    from g2cl.search.retrieval import search

    before = rss_bytes()
    with stopwatch() as making:
        gallery = synthetic_gallery(tiles, dim, path=None if memmap is None else memmap / "gallery.npy")
    loaded = rss_bytes() - before
    probe = noisy_queries(gallery, queries)

    with stopwatch() as truth:
        exact = search(probe, gallery, 1).indices[:, 0]  # all queries at once: the truth for recall
    exact_times = []
    for row in range(exact_queries):  # one query at a time, as a flight searches
        with stopwatch() as timing:
            search(probe[row:row + 1], gallery, 10)
        exact_times.append(timing.wall_s)

    with stopwatch() as building:
        index = build_faiss(gallery, "ivfpq")
    faiss.write_index(index, os.fspath(folder / "faiss.index"))
    faiss_times, found = [], []
    for row in range(queries):
        with stopwatch() as timing:
            result = rescore(probe[row:row + 1], gallery,
                             faiss_candidates(index, probe[row:row + 1], FAISS_CANDIDATES), 10)
        faiss_times.append(timing.wall_s)
        found.append(result.indices[0, 0])
    return {
        "tiles": tiles, "dim": dim, "made_s": making.wall_s, "truth_s": truth.wall_s,
        "build_s": building.wall_s,
        "exact": exact_times, "faiss": faiss_times,
        "recall": float(np.mean(np.array(found) == exact)), "queries": queries,
        "embeddings_bytes": gallery.nbytes + 128,  # the .npy header of a 2-D array is 128 bytes
        "faiss_bytes": (folder / "faiss.index").stat().st_size, "loaded_bytes": loaded,
        "lists": index.nlist, "nprobe": index.nprobe, "code_bytes": index.code_size,
        "gallery": gallery, "index": index,
    }


def embed_throughput(size: int, batch: int, threads: int, folder: Path, rounds: int = 5):
    """((images per wall s, per CPU s) of torch, the same of onnxruntime, embedding size)."""
    import torch

    from g2cl.model.embed import embed_arrays
    from g2cl.model.encoder import build_encoder

    _, _, onnx_encoder, _ = embed_stages(size, 1, threads, folder)
    torch.manual_seed(0)
    encoder = build_encoder("mobilenet_v2", "random").eval()
    images = np.random.default_rng(0).integers(0, 256, (batch, size, size, 3), dtype=np.uint8)
    rates = []
    for embed in (lambda: embed_arrays(encoder, images, batch_size=batch),
                  lambda: onnx_encoder.embed(images)):
        embed()
        with stopwatch() as timing:
            for _ in range(rounds):
                embed()
        # Per CPU second of this process: what one core does, whatever other jobs took.
        rates.append((batch * rounds / timing.wall_s, batch * rounds / timing.cpu_s))
    return rates[0], rates[1], onnx_encoder.metadata["embed_dim"]


def radius_stages(tiles: int, dim: int, queries: int, radius_m: float, folder: Path) -> dict:
    """Latency of a prior-radius search: cells against a scan of every tile centre."""
    import pandas as pd

    from g2cl.model.card import ModelCard
    from g2cl.search.map import SearchMap
    from g2cl.search.retrieval import search
    from geotiles.geodesy import haversine_m

    side = int(np.ceil(np.sqrt(tiles)))
    row, col = np.divmod(np.arange(tiles), side)
    spacing = 20 / 111_320
    lon, lat = 10 + col * spacing / np.cos(np.radians(45)), 45 - row * spacing
    card = ModelCard(backbone="mobilenet_v2", embed_dim=dim, image_size=128, tau=0.1)
    gallery = SearchMap(pd.DataFrame({"lon": lon, "lat": lat}), synthetic_gallery(tiles, dim), card)
    with stopwatch() as building:
        gallery.cells()
    probe = noisy_queries(gallery.embeddings, queries)
    centres = np.random.default_rng(2).choice(tiles, queries, replace=False)
    near = np.column_stack([lon[centres], lat[centres]])

    def full_scan(q):  # the previous within_radius, then the same exact search
        rows = np.flatnonzero(haversine_m(lon, lat, near[q, 0], near[q, 1]) <= radius_m)
        found = search(probe[q:q + 1], gallery.embeddings[rows], 10)
        return rows[found.indices], len(rows)

    scan_times, cell_times, inside = [], [], []
    for q in range(queries):
        with stopwatch() as scanning:
            expected, count = full_scan(q)
        with stopwatch() as looking_up:
            found = gallery.search(probe[q:q + 1], 10, near=tuple(near[q]), radius_m=radius_m)
        scan_times.append(scanning.wall_s)
        cell_times.append(looking_up.wall_s)
        if not np.array_equal(found.indices, expected):
            raise SystemExit(f"query {q}: the cell search differs from the full scan")
        inside.append(count)
    return {"scan": scan_times, "cells": cell_times, "build_s": building.wall_s,
            "inside": float(np.median(inside)),
            "cell_count": len(np.unique(gallery.cells().sorted_keys))}


def gallery_plan(args) -> int:
    with tempfile.TemporaryDirectory(prefix="bench-gallery-plan-") as temporary:
        folder = Path(temporary)
        torch_rate, onnx_rate, embed_dim = embed_throughput(args.size, args.batch, args.threads,
                                                            folder)
        radius = radius_stages(args.tiles, args.dim, args.radius_queries, args.radius, folder)
    scan, cells = percentiles(radius["scan"]), percentiles(radius["cells"])
    lines = [
        "# Gallery plan: embedding throughput and the prior-radius search",
        "",
        f"`python -m benchmarks.bench_localise {' '.join(sys.argv[1:])}`; {os.cpu_count()} cores "
        f"**shared with other jobs** (load average {load_average():.1f} at the end): timings "
        "are noisy, ratios were measured in the same run.",
        "",
        f"- Embedding, default encoder (mobilenet_v2, {args.size} px, {embed_dim}-D), batch "
        f"{args.batch}, {args.threads} thread(s), 5 batches: torch **{torch_rate[1]:.0f} images "
        f"per CPU second** ({torch_rate[0]:.0f} per wall second), onnxruntime "
        f"**{onnx_rate[1]:.0f} per CPU second** ({onnx_rate[0]:.0f} per wall second).",
        f"- Prior radius {args.radius:g} m in {args.tiles:,} tiles x {args.dim}-D float16 on a 20 m "
        f"grid (median {radius['inside']:.0f} tiles inside), top-10 exact, {args.radius_queries} "
        f"queries: cells p50 **{cells[0]:.2f} ms** (p95 {cells[1]:.2f}) against a haversine scan of "
        f"every centre p50 {scan[0]:.1f} ms (p95 {scan[1]:.1f}): **{ratio(scan[0], cells[0]):.0f}x**; "
        f"the same results for every query (checked). The cell index ({radius['cell_count']:,} "
        f"cells of 0.01 degrees) took {radius['build_s']:.1f} s to build, once per loaded gallery.",
        "",
    ]
    return _write_results(args.out, lines)


def _write_results(out: Path, lines: list[str]) -> int:
    """The results file (written whole) and the same lines on stdout, with the peak memory."""
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, "\n".join(lines))
    print("\n".join(lines))
    print(f"peak RSS {peak_rss_mb() / 1024:.2f} GiB")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiles", type=int, default=1_000_000)
    parser.add_argument("--dim", type=int, default=1280, help="the default encoder's dimension")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--queries", type=int, default=500, help="faiss queries (recall, latency)")
    parser.add_argument("--exact-queries", type=int, default=5, help="exact single-query timings")
    parser.add_argument("--size", type=int, default=128, help="network input side")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "localise.md")
    parser.add_argument("--gallery-plan", action="store_true",
                        help="embedding throughput and the prior-radius search only")
    parser.add_argument("--batch", type=int, default=64, help="--gallery-plan embedding batch")
    parser.add_argument("--radius", type=float, default=500.0,
                        help="--gallery-plan prior radius (m)")
    parser.add_argument("--radius-queries", type=int, default=50)
    parser.add_argument("--memmap", type=Path, default=None, metavar="DIR",
                        help="keep the synthetic gallery in a memory-mapped file in DIR (deleted "
                             "after): for galleries larger than memory, e.g. 10M x 1280-D")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    if args.gallery_plan:
        return gallery_plan(args)
    import faiss

    faiss.omp_set_num_threads(args.threads)

    from g2cl.model.images import load_resized
    from g2cl.search.approximate import FAISS_CANDIDATES, faiss_candidates, rescore

    with tempfile.TemporaryDirectory(prefix="bench-localise-") as temporary:
        folder = Path(temporary)
        photo, heading = a_photo(folder)
        stages = frame_stages(photo, heading, args.size, args.frames)
        torch_times, onnx_times, onnx_encoder, parity = embed_stages(args.size, args.frames,
                                                                     args.threads, folder)
        mapped = None
        if args.memmap is not None:
            args.memmap.mkdir(parents=True, exist_ok=True)
            mapped = Path(tempfile.mkdtemp(prefix="bench-localise-", dir=args.memmap))
        try:
            search_result = search_stages(args.tiles, args.dim, args.queries, args.exact_queries,
                                          folder, mapped)
            # The whole frame: a real photo to a fix, every stage in one call (no
            # registration); only when the synthetic gallery has the encoder's dimension.
            gallery, index = search_result.pop("gallery"), search_result.pop("index")

            def frame():
                vector = onnx_encoder.embed(load_resized(photo, args.size, heading)[None])
                return rescore(vector, gallery, faiss_candidates(index, vector, FAISS_CANDIDATES),
                               10)

            whole = (repeat_seconds(frame, args.frames, warmup=2)
                     if args.dim == onnx_encoder.metadata["embed_dim"] else [])
        finally:
            if mapped is not None:
                shutil.rmtree(mapped, ignore_errors=True)

    rows = [("decode (DJI 4000x2250 JPEG, draft)", stages["decode"]),
            ("north-up turn + resize", stages["north-up"]),
            (f"embed, torch, batch 1, {args.size} px", torch_times),
            (f"embed, onnxruntime, batch 1, {args.size} px", onnx_times),
            (f"search exact, {args.tiles:,} x {args.dim} float16", search_result["exact"]),
            (f"search faiss IVF-PQ + exact re-score, {args.tiles:,}", search_result["faiss"]),
            ("whole frame (decode, north-up, onnx embed, faiss search)", whole)]
    speedup = ratio(torch_times, onnx_times)
    exact_vs_faiss = ratio(search_result["exact"], search_result["faiss"])
    lines = [
        "# Localisation latency per frame",
        "",
        f"`python -m benchmarks.bench_localise {' '.join(argv if argv is not None else sys.argv[1:])}`"
        f"; {os.cpu_count()} cores **shared with "
        "other jobs** while it ran (timings are noisy; the ratios were measured in the same run). "
        f"Photo: {photo.name}.",
        "",
        "| stage | p50 ms | p95 ms | n |",
        "|---|---:|---:|---:|",
        *[f"| {name} | {percentiles(t)[0]:.2f} | {percentiles(t)[1]:.2f} | {len(t)} |"
          for name, t in rows if len(t)],
        "",
        f"- onnxruntime vs torch at batch 1 ({args.threads} thread(s) each): **{speedup:.2f}x** "
        f"(p50 ratio); cosine of their embeddings differs from 1 by {parity:.1e}.",
        f"- faiss IVF-PQ ({search_result['lists']} lists, nprobe {search_result['nprobe']}, "
        f"{search_result['code_bytes']}-byte codes, {FAISS_CANDIDATES} candidates re-scored "
        "exactly) vs exact search: "
        f"**{exact_vs_faiss:.0f}x** faster at p50; Recall@1 vs exact "
        f"**{search_result['recall']:.4f}** on {search_result['queries']} queries.",
        f"- Gallery: embeddings {search_result['embeddings_bytes'] / 1e9:.2f} GB on disk "
        f"(float16), faiss index {search_result['faiss_bytes'] / 1e6:.0f} MB; resident memory "
        f"of the loaded embeddings {search_result['loaded_bytes'] / 1e9:.2f} GB.",
        f"- Made the synthetic gallery in {search_result['made_s']:.0f} s, exact top-1 of all "
        f"{search_result['queries']} queries in {search_result['truth_s']:.0f} s (batched), "
        f"built the faiss index in {search_result['build_s']:.0f} s.",
        "",
    ]
    return _write_results(args.out, lines)


if __name__ == "__main__":
    sys.exit(main())
