"""The on-board path runs without torch: given an exported .onnx model, `g2cl localise` (with
registration too) and `g2cl track` over a saved gallery give the same answers as the torch
model, in a process where importing torch, torchvision or timm fails."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from g2cl.cli import main
from tests.test_evaluate import checkpoint, write_dataset  # noqa: F401 (a fixture)
from tests.test_house import run_without_torch

QUERIES = ["uav_L0_100.jpg", "uav_L0_80.jpg", "uav_L1_80.jpg"]


def invoke(args):
    result = CliRunner().invoke(main, [*args, "-q"])
    assert result.exit_code == 0, result.output
    return result


@pytest.mark.slow
def test_localise_and_track_with_an_onnx_model_import_no_torch(tmp_path, checkpoint):  # noqa: F811
    dataset = write_dataset(tmp_path / "data")
    model = tmp_path / "encoder.onnx"
    invoke(["export", str(checkpoint), "--out", str(model)])
    gallery = tmp_path / "gallery"
    invoke(["gallery", "build", "--checkpoint", str(model), "--index", str(dataset),
            "--out", str(gallery)])
    images = [str(dataset / name) for name in QUERIES]

    started = time.perf_counter()
    # The gallery names its model: no --checkpoint.
    blocked = run_without_torch("localise", *images, "--gallery", str(gallery), "--unrotated",
                                "--out", str(tmp_path / "onnx.csv"), "-q")
    seconds = time.perf_counter() - started
    assert blocked.returncode == 0, blocked.stderr
    assert "torch imported: False" in blocked.stderr
    invoke(["localise", *images, "--checkpoint", str(checkpoint), "--index", str(dataset),
            "--unrotated", "--out", str(tmp_path / "torch.csv")])
    onnx, torch_table = pd.read_csv(tmp_path / "onnx.csv"), pd.read_csv(tmp_path / "torch.csv")
    assert onnx["top1_tile_id"].tolist() == torch_table["top1_tile_id"].tolist()
    np.testing.assert_allclose(onnx["score_1"], torch_table["score_1"], atol=1e-4)
    assert seconds < 60  # generous: the point is that it runs, the benchmark times it

    registered = run_without_torch("localise", *images, "--gallery", str(gallery), "--index",
                                   str(dataset), "--unrotated", "--register", "--out",
                                   str(tmp_path / "registered.csv"), "-q")
    assert registered.returncode == 0, registered.stderr
    assert "torch imported: False" in registered.stderr
    assert "registered" in pd.read_csv(tmp_path / "registered.csv").columns

    frames = tmp_path / "data" / "frames.csv"
    frames.write_text("path,time_s,heading_deg\n"
                      + "".join(f"{name},{2 * k},0\n" for k, name in enumerate(QUERIES)))
    tracked = run_without_torch("track", "--gallery", str(gallery), "--frames", str(frames),
                                "--out", str(tmp_path / "track"), "-q")
    assert tracked.returncode == 0, tracked.stderr
    assert "torch imported: False" in tracked.stderr
    assert len(pd.read_csv(tmp_path / "track" / "track.csv")) == 3


def test_a_torch_model_cannot_run_where_torch_is_blocked(tmp_path, checkpoint):  # noqa: F811
    """The block is real: the same command with the checkpoint itself fails on importing torch."""
    dataset = write_dataset(tmp_path / "data")
    result = run_without_torch("localise", str(dataset / QUERIES[0]), "--checkpoint",
                               str(checkpoint), "--index", str(dataset), "--unrotated",
                               "--out", str(tmp_path / "x.csv"))
    assert result.returncode != 0 and "torch is blocked" in result.stderr
