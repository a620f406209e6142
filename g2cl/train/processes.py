"""One process or several under torchrun: ranks, devices, seeds and the gathering of features."""

from __future__ import annotations

import os
import random
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from ..model.devices import resolve_device


@dataclass
class Ranks:
    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world_size > 1:
            dist.barrier()


def start_processes(device_name: str) -> Ranks:
    """This process's rank and device; joins the process group when started by torchrun."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(resolve_device(device_name))
    if device.type == "cuda":
        if world_size > 1:
            device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Ranks(dist.get_rank() if world_size > 1 else 0, world_size, device)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def gathered(features: torch.Tensor, ranks: Ranks) -> torch.Tensor:
    """Every rank's features in rank order, differentiable (the backward sums the gradients)."""
    if ranks.world_size == 1:
        return features
    from torch.distributed.nn.functional import all_gather

    # The group named at the call: all_gather's default is the world group of the moment its
    # module was first imported, which a later process group (a second run) has replaced.
    return torch.cat(all_gather(features, group=dist.group.WORLD))
