"""Multi-process training on the CPU (gloo): the gathered loss gives the single-process gradient,
the ranks stay in step, and only rank 0 writes. Two real processes each time."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F

import g2cl.train.processes as processes
import g2cl.train.trainer as trainer
from g2cl.train.checkpoints import load_checkpoint
from g2cl.train.losses import g2cl_loss
from tests.test_data import make_dataset
from tests.test_train import SPLITS, read_rows, tiny_config

WORLD_SIZE = 2
# One xdist worker runs both tests (pytest --dist loadgroup): each picks a free port by probing,
# and two probes at once in two workers can pick the same one.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ddp")]


def free_ports(count: int = 1) -> list[int]:
    """Distinct free ports: the probes are held open together, so none is handed out twice."""
    probes = [socket.socket() for _ in range(count)]
    try:
        for probe in probes:
            probe.bind(("127.0.0.1", 0))
        return [probe.getsockname()[1] for probe in probes]
    finally:
        for probe in probes:
            probe.close()


def linear_batch():
    """8 pairs of 4 locations, a linear encoder and neighbour tables, the same in every process."""
    generator = torch.Generator().manual_seed(0)
    encoder = torch.nn.Linear(6, 5)
    with torch.no_grad():
        encoder.weight.copy_(torch.randn(5, 6, generator=generator))
        encoder.bias.copy_(torch.randn(5, generator=generator))
    satellite = torch.randn(8, 6, generator=generator)
    uav = torch.randn(8, 6, generator=generator)
    location = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    neighbour_index = torch.tensor([[1, 2], [0, 3], [3, 0], [2, 1]])
    neighbour_distance = torch.tensor([[20.0, 30.0], [20.0, 25.0], [18.0, 30.0], [18.0, 25.0]])
    return encoder, satellite, uav, location, neighbour_index, neighbour_distance


def batch_loss(encoder, satellite, uav, location, neighbour_index, neighbour_distance, gather):
    features_s = gather(F.normalize(encoder(satellite), dim=1))
    features_u = gather(F.normalize(encoder(uav), dim=1))
    return g2cl_loss(features_s, features_u, location, neighbour_index, neighbour_distance,
                     alpha=3.0)["total"]


def _worker(rank: int, ports: list[int], dataset: str, out: str, results: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD_SIZE),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(ports[0]))
    torch.set_num_threads(1)

    # 1. The gradient through the gathered features, averaged over ranks as DDP averages it,
    #    equals the gradient of the same loss on the whole batch in one process.
    ranks = processes.start_processes("cpu")
    encoder, satellite, uav, location, neighbour_index, neighbour_distance = linear_batch()
    share = slice(rank * 4, (rank + 1) * 4)
    loss = batch_loss(encoder, satellite[share], uav[share], location, neighbour_index,
                      neighbour_distance, lambda f: processes.gathered(f, ranks))
    loss.backward()
    for parameter in encoder.parameters():
        dist.all_reduce(parameter.grad)
        parameter.grad /= WORLD_SIZE
    single, *inputs = linear_batch()
    batch_loss(single, *inputs, gather=lambda f: f).backward()
    gradient_error = max(float((a.grad - b.grad).abs().max())
                         for a, b in zip(encoder.parameters(), single.parameters()))
    dist.destroy_process_group()

    # 2. The real trainer on two processes, counting who writes. A process group of its own on
    #    another port: a rank that re-joined the first port could reach rank 0's old store while
    #    it closes ("Connection reset by peer").
    os.environ["MASTER_PORT"] = str(ports[1])
    writes = {"checkpoints": 0, "metrics": 0}
    real_save, real_write = trainer.save_checkpoint, trainer.write_metrics

    def counted_save(*args, **kwargs):
        writes["checkpoints"] += 1
        return real_save(*args, **kwargs)

    def counted_write(*args, **kwargs):
        writes["metrics"] += 1
        return real_write(*args, **kwargs)

    trainer.save_checkpoint, trainer.write_metrics = counted_save, counted_write
    result = trainer.train(tiny_config(Path(dataset), epochs=2), out)
    torch.save({name: p.detach() for name, p in result.encoder.named_parameters()},
               Path(results) / f"rank{rank}.pt")
    (Path(results) / f"rank{rank}.json").write_text(json.dumps(
        {"gradient_error": gradient_error, "loss": float(loss), "writes": writes,
         "history_rows": len(result.history)}))


def test_two_processes_train_in_step_and_only_rank_0_writes(tmp_path):
    dataset = make_dataset(tmp_path / "data", splits=SPLITS)
    results = tmp_path / "results"
    results.mkdir()
    mp.spawn(_worker, args=(free_ports(2), str(dataset), str(tmp_path / "run"), str(results)),
             nprocs=WORLD_SIZE, join=True)
    reports = [json.loads((results / f"rank{r}.json").read_text()) for r in range(WORLD_SIZE)]

    assert all(report["gradient_error"] < 1e-6 for report in reports)
    assert reports[0]["loss"] == reports[1]["loss"]  # every rank sees the whole batch

    assert reports[0]["writes"]["checkpoints"] >= 2 and reports[0]["writes"]["metrics"] >= 3
    assert reports[1]["writes"] == {"checkpoints": 0, "metrics": 0}
    assert reports[0]["history_rows"] == 3 and reports[1]["history_rows"] == 0

    weights = [torch.load(results / f"rank{r}.pt") for r in range(WORLD_SIZE)]
    saved = load_checkpoint(tmp_path / "run" / "last.pt")
    assert saved["epoch"] == 2
    for name, tensor in weights[0].items():
        assert torch.equal(tensor, weights[1][name]), name
        assert torch.equal(tensor, saved["model"][name]), name


def test_torchrun_runs_the_command_on_two_processes(tmp_path):
    dataset = make_dataset(tmp_path / "data", splits=SPLITS)
    torchrun = Path(sys.executable).with_name("torchrun")
    g2cl = Path(sys.executable).with_name("g2cl")
    if not torchrun.exists() or not g2cl.exists():
        pytest.skip("torchrun or the g2cl script is not installed next to this Python")
    command = [str(torchrun), "--nproc_per_node", "2", "--master_port", str(free_ports()[0]),
               str(g2cl), "train", "--index", str(dataset), "--out", str(tmp_path / "run"),
               "--epochs", "1", "--batch-size", "8", "--image-size", "32", "--device", "cpu",
               "--weights", "random", "--workers", "1", "--set", "cluster_size=4", "-q"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=300,
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert completed.returncode == 0, completed.stderr[-3000:]
    assert [int(r["epoch"]) for r in read_rows(tmp_path / "run" / "metrics.csv")] == [0, 1]
    assert load_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 1
