"""Training throughput of the encoder's backbones on this machine (images per second).

One step is what the trainer does per batch: embed B satellite + B UAV images in one pass, a
contrastive loss, backward, optimiser step. Candidates are timed in interleaved rounds, so that a
neighbour's load on a shared machine slows them all alike; the median over rounds is reported,
per second of wall time and per second of this process's CPU time (the latter barely moves when
other people's jobs take cores away, so it is the number to compare on a shared machine).

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.bench_backbones --sizes 128 160
"""

from __future__ import annotations

import argparse
import itertools
from contextlib import nullcontext

import torch
import torch.nn.functional as F

from g2cl.model.backbones import BACKBONES, cpu_supports_bf16
from g2cl.model.encoder import build_encoder

from .measure import machine, median, stopwatch


def train_step(encoder, optimiser, satellite, uav, bf16: bool) -> None:
    context = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else nullcontext()
    with context:
        f_satellite, f_uav = encoder.forward_pair(satellite, uav)
        logits = f_satellite @ f_uav.T / 0.1
        loss = F.cross_entropy(logits, torch.arange(len(logits)))
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    optimiser.step()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backbones", nargs="+", default=list(BACKBONES), choices=list(BACKBONES))
    parser.add_argument("--sizes", nargs="+", type=int, default=[128])
    parser.add_argument("--batch", type=int, default=16, help="pairs per step (2x images)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=2, help="timed steps per candidate and round")
    parser.add_argument("--bf16", choices=["off", "on", "both"], default="both")
    parser.add_argument("--channels-last", choices=["off", "on", "both"], default="both")
    args = parser.parse_args()

    modes = {"off": [False], "on": [True], "both": [False, True]}
    if True in modes[args.bf16] and not cpu_supports_bf16():
        print("this CPU has no native bf16: bf16 runs are emulated and not representative")
    candidates = list(
        itertools.product(args.backbones, args.sizes, modes[args.bf16], modes[args.channels_last])
    )
    encoders = {}
    for backbone, channels_last in itertools.product(args.backbones, modes[args.channels_last]):
        encoder = build_encoder(backbone, "random").train()
        if channels_last:
            encoder = encoder.to(memory_format=torch.channels_last)
        encoders[backbone, channels_last] = (encoder, torch.optim.AdamW(encoder.parameters(), lr=1e-4))

    def batch(size, channels_last):
        images = torch.randn(args.batch, 3, size, size)
        return images.to(memory_format=torch.channels_last) if channels_last else images

    timings = {candidate: [] for candidate in candidates}
    for backbone, size, bf16, channels_last in candidates:  # warm-up: allocator, oneDNN kernel choice
        images = batch(size, channels_last)
        train_step(*encoders[backbone, channels_last], images, images, bf16)
    for _ in range(args.rounds):
        for candidate in candidates:
            backbone, size, bf16, channels_last = candidate
            satellite, uav = batch(size, channels_last), batch(size, channels_last)
            with stopwatch() as timing:
                for _ in range(args.steps):
                    train_step(*encoders[backbone, channels_last], satellite, uav, bf16)
            images = 2 * args.batch * args.steps
            timings[candidate].append((images / timing.wall_s, images / timing.cpu_s))

    print(machine().header())
    print(f"threads={torch.get_num_threads()} pairs/step={args.batch} rounds={args.rounds}")
    print(
        f"{'backbone':<20}{'size':>6}{'bf16':>6}{'NHWC':>6}"
        f"{'img/s wall':>12}{'img/CPU-s':>11}{'(min-max)':>14}"
    )
    for (backbone, size, bf16, channels_last), rates in timings.items():
        wall = median([rate for rate, _ in rates])
        cpu = [rate for _, rate in rates]
        print(
            f"{backbone:<20}{size:>6}{'yes' if bf16 else 'no':>6}{'yes' if channels_last else 'no':>6}"
            f"{wall:>12.1f}{median(cpu):>11.1f}{f'({min(cpu):.1f}-{max(cpu):.1f})':>14}"
        )


if __name__ == "__main__":
    main()
