"""Embedding with the batch norms folded into their convolutions (``g2cl.model.folding``), against
the encoder as trained, in one run.

    python -m benchmarks.bench_fold [--images 256] [--sizes 96 128] [--threads 2]

For each backbone with batch norms (MobileNetV2, EfficientNet-Lite0; their ImageNet weights,
installed with the project) and each input size, the same real images (the sample's satellite
tiles, ``sample/banepa_sample.tif`` cut in 256 px windows) are embedded in batches of 64 and one
at a time, as a flight's frames are: by the encoder called directly (the baseline) and by
``embed_arrays``, which embeds with the folded copy. Per row: milliseconds per image (the
median of 5 rounds, each round timing both alike), the ratio, and the largest difference
between the two embeddings (unit vectors). Written to ``benchmarks/results/fold.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .measure import machine, publish, ratio, stopwatch

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample" / "banepa_sample.tif"
OUT = ROOT / "benchmarks" / "results" / "fold.md"
BACKBONES = ("mobilenet_v2", "efficientnet_lite0")
ROUNDS = 5


def sample_images(count: int, size: int) -> np.ndarray:
    """(count, size, size, 3) uint8: 256 px windows of the sample raster, resized."""
    import rasterio
    from PIL import Image

    with rasterio.open(SAMPLE) as raster:
        rows, cols = raster.height // 256, raster.width // 256
        windows = [(r, c) for r in range(rows) for c in range(cols)]
        out = []
        for number in range(count):
            r, c = windows[number % len(windows)]
            block = raster.read((1, 2, 3), window=((r * 256, r * 256 + 256), (c * 256, c * 256 + 256)))
            turned = np.rot90(block.transpose(1, 2, 0), number // len(windows))  # more than windows
            out.append(np.asarray(Image.fromarray(np.ascontiguousarray(turned)).resize((size, size))))
    return np.stack(out)


def measure(backbone: str, images: np.ndarray) -> dict:
    """ms per image of the plain and folded encoder, in batches of 64 and 1, and the largest
    difference of their embeddings."""
    import torch

    from g2cl.model.embed import embed_arrays, normalise
    from g2cl.model.encoder import build_encoder

    encoder = build_encoder(backbone, "imagenet").eval()

    @torch.no_grad()
    def plain(size):  # embed_arrays' steps, with the encoder itself
        return torch.cat([encoder(normalise(torch.from_numpy(images[s:s + size]).permute(0, 3, 1, 2),
                                            encoder.mean, encoder.std))
                          for s in range(0, len(images), size)])

    def folded(size):
        return embed_arrays(encoder, images, batch_size=size)

    difference = float((plain(64) - folded(64)).abs().max())  # also the warm-up
    times = {(name, size): [] for name in ("plain", "folded") for size in (64, 1)}
    for _ in range(ROUNDS):
        for (name, size), found in times.items():
            with stopwatch() as run:
                (plain if name == "plain" else folded)(size)
            found.append(1000 * run.wall_s / len(images))
    return {"ms": {key: float(np.median(t)) for key, t in times.items()}, "difference": difference}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=256)
    parser.add_argument("--sizes", type=int, nargs="+", default=[96, 128])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    lines = ["# Batch norms folded for inference", "",
             f"Command: `python -m benchmarks.bench_fold --images {args.images} --sizes "
             f"{' '.join(map(str, args.sizes))} --threads {args.threads}`; {machine().header()}.", "",
             f"{args.images} windows of the sample raster, ImageNet weights, {args.threads} torch "
             f"threads, median of {ROUNDS} rounds. Baseline: the encoder as trained, called "
             "directly; folded: `embed_arrays` (its copy with the batch norms in the convolutions).",
             "", "| backbone | px | batch | as trained ms/image | folded ms/image | speed-up | "
             "largest embedding difference |", "|---|---|---|---|---|---|---|"]
    for backbone in BACKBONES:
        for size in args.sizes:
            found = measure(backbone, sample_images(args.images, size))
            for batch in (64, 1):
                plain, folded = found["ms"][("plain", batch)], found["ms"][("folded", batch)]
                lines.append(f"| {backbone} | {size} | {batch} | {plain:.2f} | {folded:.2f} | "
                             f"{ratio(plain, folded):.2f}x | {found['difference']:.1e} |")
    publish(OUT, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
