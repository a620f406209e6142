"""Training throughput of the real trainer against a bare forward+backward loop of its encoder.

The bare loop feeds the same encoder, at the same batch size and image size, with tensors already
in memory and normalised, through AdamW with a trivial loss: what the network alone costs. The
trainer adds everything else: drawing clustered batches, reading the decoded-image cache,
augmenting, the G2CL losses, clipping and the schedule. Their ratio is the share of the
network's speed the trainer keeps (target >= 0.85).

The machine may be shared, so the two alternate in one process: a bare block, one trainer epoch
(continued with ``resume`` each time), a bare block, ... and each side is averaged. The trainer's
pairs/s counts its training steps only (validation is off, the cache is built before the first
epoch); each resumed epoch pays its first step's allocations, which the bare blocks do not, so
the ratio errs low.

    python -m benchmarks.bench_train --index DIR [--batch-size 32 --image-size 128 --epochs 3]

DIR is any geotiles index with neighbours (e.g. a region made with `geotiles cut`, `simulate`
and `neighbours`).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile

import torch

from g2cl.model.embed import normalise
from g2cl.model.encoder import build_encoder
from g2cl.train.config import TrainConfig
from g2cl.train.trainer import train

from .measure import machine, ratio, stopwatch


def bare_pairs_per_second(config: TrainConfig, image_size: int, steps: int) -> float:
    torch.manual_seed(config.seed)
    encoder = build_encoder(config.backbone, config.weights, config.embed_dim).train()
    optimizer = torch.optim.AdamW(encoder.parameters(), lr=config.lr,
                                  weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(0)
    # Laid out as the trainer lays out a batch read from its cache: NHWC permuted to NCHW.
    pixels = torch.randint(0, 256, (2 * config.batch_size, image_size, image_size, 3),
                           dtype=torch.uint8, generator=generator).permute(0, 3, 1, 2)
    images = normalise(pixels, encoder.mean, encoder.std)

    def step():
        embeddings = encoder(images)
        loss = (embeddings[: config.batch_size] * embeddings[config.batch_size:]).sum()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step()  # first-call allocations are not part of steady-state speed
    with stopwatch() as timing:
        for _ in range(steps):
            step()
    return steps * config.batch_size / timing.wall_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", required=True)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--backbone", default="mobilenet_v2")
    parser.add_argument("--weights", default="random")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--bare-steps", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    config = TrainConfig(index=args.index, backbone=args.backbone, weights=args.weights,
                         image_size=args.image_size, batch_size=args.batch_size,
                         epochs=args.epochs, device="cpu", val_every=0)
    bare_pairs_per_second(config, args.image_size, 2)  # loads libraries, warms the allocator
    bare, trainer = [], []
    with tempfile.TemporaryDirectory() as out:
        for epoch in range(1, args.epochs + 1):
            bare.append(bare_pairs_per_second(config, args.image_size, args.bare_steps))
            result = train(config, out, resume=epoch > 1, stop_after=epoch)
            trainer.append(float(result.history[-1]["pairs_per_s"]))
    bare.append(bare_pairs_per_second(config, args.image_size, args.bare_steps))

    print(machine().header())
    print(f"backbone {args.backbone}, batch {args.batch_size} pairs, {args.image_size} px, "
          f"{torch.get_num_threads()} threads")
    print("bare forward+backward blocks: " + ", ".join(f"{v:.2f}" for v in bare) + " pairs/s")
    print("trainer epochs: " + ", ".join(f"{v:.2f}" for v in trainer) + " pairs/s")
    # Means over the alternating blocks: each side meets the machine's moods alike.
    print(f"ratio trainer / bare: {ratio(statistics.fmean(trainer), statistics.fmean(bare)):.3f}")


if __name__ == "__main__":
    main()
