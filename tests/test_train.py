"""The trainer end to end on a tiny synthetic index: config resolution, outputs, exact resume,
divergence handling, checkpoints that rebuild the encoder, and the `g2cl train` command."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math

import pytest
import torch
import yaml
from click.testing import CliRunner

import g2cl.train.steps as steps
from g2cl.cli import main
from g2cl.model.checkpoint import load_model
from g2cl.model.embed import embed_images
from g2cl.train.checkpoints import load_checkpoint
from g2cl.train.config import TrainConfig, read_config, resolve_config
from g2cl.train.state import NonFiniteLoss
from g2cl.train.trainer import resume_config, train
from geotiles.errors import InputError
from tests.test_data import make_dataset

SPLITS = {0: "test", 1: "test", 2: "buffer", 3: "val", 4: "val"}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "grid", splits=SPLITS)


def tiny_config(dataset, **changes) -> TrainConfig:
    base = TrainConfig(index=str(dataset), backbone="mobilenet_v2", weights="random",
                       image_size=32, batch_size=8, epochs=2, cluster_size=4, device="cpu",
                       warmup_epochs=0.5, lr=1e-3, workers=1)
    return dataclasses.replace(base, **changes)


def read_rows(path):
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


# --- config -------------------------------------------------------------------------------------


def test_defaults_are_the_papers():
    config = TrainConfig()
    assert (config.lr, config.batch_size, config.epochs, config.tau) == (1e-4, 128, 50, 0.1)
    assert config.parts == ("P", "GS", "GU", "GC")


def test_yaml_then_command_line_overrides(tmp_path):
    (tmp_path / "c.yaml").write_text("epochs: 7\nlr: 0.002\nparts: [P, GS]\nscales: 50,100\n")
    config = resolve_config(tmp_path / "c.yaml", {"epochs": 3, "lr": None, "amp": "false"})
    assert (config.epochs, config.lr, config.parts, config.scales, config.amp) == \
        (3, 0.002, ("P", "GS"), (50, 100), False)


@pytest.mark.parametrize("text, problem", [
    ("epoch: 3\n", "unknown setting"),
    ("epochs: three\n", "epochs"),
    ("batch_size: 7\n", "multiple of pairs_per_location"),
    ("parts: [P, XX]\n", "parts"),
    ("- 1\n", "mapping"),
    ("epochs: [1\n", "not valid YAML"),
])
def test_bad_config_files_are_input_errors_naming_the_file(tmp_path, text, problem):
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(InputError, match=problem) as raised:
        resolve_config(tmp_path / "c.yaml")
    assert "c.yaml" in str(raised.value)


def test_resuming_refuses_to_change_what_the_run_computes(tmp_path, dataset):
    train(tiny_config(dataset, epochs=1), tmp_path / "run")
    assert resume_config(tmp_path / "run", {"epochs": 3}).epochs == 3
    with pytest.raises(InputError, match="cannot change lr"):
        resume_config(tmp_path / "run", {"lr": 0.5})


# --- a run --------------------------------------------------------------------------------------


def test_a_run_writes_config_metrics_and_checkpoints(tmp_path, dataset):
    config = tiny_config(dataset)
    result = train(config, tmp_path / "run")
    run = tmp_path / "run"
    assert read_config(run / "config.yaml") == config
    rows = read_rows(run / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2]
    assert rows[0]["loss_total"] == "" and rows[0]["val_recall_1"] != ""
    for row in rows[1:]:
        parts = [float(row[f"loss_{p}"]) for p in config.parts]
        assert math.isclose(float(row["loss_total"]), sum(parts), rel_tol=1e-6)
        for part in ("GS", "GU", "GC"):
            assert 0.0 <= float(row[f"{part}_neighbour_share"]) <= 1.0
        assert 0.0 <= float(row["val_recall_1"]) <= float(row["val_recall_5"]) <= 1.0
    assert float(rows[2]["lr"]) == pytest.approx(0.0, abs=1e-12)  # the cosine ends at 0
    last = load_checkpoint(run / "last.pt")
    assert last["epoch"] == 2 and last["config"] == config
    # best.pt: the trained epoch with the best validation (Recall@1, then SDM@1) on 'val' views.
    scores = {int(r["epoch"]): (float(r["val_recall_1"]), float(r["val_sdm_1"])) for r in rows[1:]}
    best = max(scores, key=lambda epoch: (scores[epoch], -epoch))
    assert result.best_epoch == best == load_checkpoint(run / "best.pt")["epoch"]


def test_without_val_locations_nothing_is_validated_and_no_best_checkpoint(tmp_path):
    # Only 'test' held out: training must not score, pick or stop on the test views.
    data = make_dataset(tmp_path / "grid", splits={0: "test", 1: "test", 2: "buffer"})
    result = train(tiny_config(data), tmp_path / "run")
    rows = read_rows(tmp_path / "run" / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [1, 2]  # no epoch-0 validation either
    assert not any(name.startswith("val_") for name in rows[0])
    assert result.best_epoch is None and not (tmp_path / "run" / "best.pt").exists()
    assert load_checkpoint(tmp_path / "run" / "last.pt")["metrics"]["best_epoch"] is None


def test_a_run_directory_means_its_last_checkpoint_not_the_one_picked_on_test_views(tmp_path, dataset):
    import shutil

    train(tiny_config(dataset, epochs=2), tmp_path / "run")
    train(tiny_config(dataset, epochs=1), tmp_path / "other")
    shutil.copy(tmp_path / "other" / "last.pt", tmp_path / "run" / "best.pt")
    assert load_checkpoint(tmp_path / "run")["epoch"] == 2
    assert load_checkpoint(tmp_path / "run" / "best.pt")["epoch"] == 1


def test_load_model_rebuilds_the_trained_weights_and_their_card(tmp_path, dataset):
    train(tiny_config(dataset, epochs=1), tmp_path / "run")
    encoder, card = load_model(tmp_path / "run" / "last.pt")
    content = load_checkpoint(tmp_path / "run" / "last.pt")
    saved = content["model"]
    config = content["config"]
    assert (card.backbone, card.embed_dim, card.image_size, card.tau, card.north_up) == (
        config.backbone, 1280, config.image_size, config.tau, config.north_up)
    assert card.checkpoint_sha256 == hashlib.sha256(
        (tmp_path / "run" / "last.pt").read_bytes()).hexdigest()
    assert not encoder.training
    for name, tensor in encoder.state_dict().items():
        assert torch.equal(tensor, saved[name]), name
    # The same file embeds identically when loaded twice (nothing random in evaluation).
    paths = sorted(dataset.glob("L00*_uav_80.jpg"))[:3]
    again, _ = load_model(tmp_path / "run")
    assert torch.equal(embed_images(encoder, paths, image_size=card.image_size),
                       embed_images(again, paths, image_size=card.image_size))


def test_two_epochs_equal_one_plus_resume_plus_one(tmp_path, dataset):
    config = tiny_config(dataset)
    train(config, tmp_path / "straight")
    train(config, tmp_path / "resumed", stop_after=1)
    assert load_checkpoint(tmp_path / "resumed" / "last.pt")["epoch"] == 1
    train(resume_config(tmp_path / "resumed"), tmp_path / "resumed", resume=True)
    straight = load_checkpoint(tmp_path / "straight" / "last.pt")
    resumed = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert resumed["epoch"] == 2
    for name, tensor in straight["model"].items():
        assert torch.equal(tensor, resumed["model"][name]), name
    assert straight["optimizer"]["state"][0]["exp_avg"].equal(
        resumed["optimizer"]["state"][0]["exp_avg"])
    straight_rows, resumed_rows = (
        [{k: v for k, v in row.items() if k not in ("pairs_per_s", "seconds")}
         for row in read_rows(tmp_path / run / "metrics.csv")]
        for run in ("straight", "resumed"))
    assert straight_rows == resumed_rows


def test_a_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, dataset,
                                                                    monkeypatch):
    config = tiny_config(dataset, epochs=3)
    train(config, tmp_path / "run", stop_after=1)
    good = (tmp_path / "run" / "last.pt").read_bytes()
    real_loss = steps.g2cl_loss

    def diverging(*args, **kwargs):
        losses = real_loss(*args, **kwargs)
        losses["total"] = losses["total"] * float("nan")
        return losses

    monkeypatch.setattr(steps, "g2cl_loss", diverging)
    with pytest.raises(NonFiniteLoss, match=r"loss is nan at epoch 2, step 1.*keeps epoch 1"):
        train(resume_config(tmp_path / "run"), tmp_path / "run", resume=True)
    assert (tmp_path / "run" / "last.pt").read_bytes() == good
    assert [int(r["epoch"]) for r in read_rows(tmp_path / "run" / "metrics.csv")] == [0, 1]


def test_a_batch_larger_than_the_training_set_is_an_input_error(tmp_path, dataset):
    with pytest.raises(InputError, match="lower batch_size"):
        train(tiny_config(dataset, batch_size=64), tmp_path / "run")
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_an_existing_run_is_not_overwritten_by_accident(tmp_path, dataset):
    train(tiny_config(dataset, epochs=1), tmp_path / "run")
    with pytest.raises(InputError, match="continue it with resume=True"):
        train(tiny_config(dataset, epochs=1), tmp_path / "run")


# --- the command --------------------------------------------------------------------------------


def cli(*args):
    return CliRunner().invoke(main, ["train", *map(str, args)], catch_exceptions=False)


def test_cli_trains_stops_and_resumes(tmp_path, dataset):
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({
        "backbone": "mobilenet_v2", "weights": "random", "cluster_size": 4, "device": "cpu",
        "workers": 1, "warmup_epochs": 0.5}))
    common = ["--config", tmp_path / "c.yaml", "--image-size", 32, "--batch-size", 8,
              "--lr", 1e-3, "--seed", 1, "-q"]
    result = cli("--index", dataset, "--out", tmp_path / "run", "--epochs", 2,
                 "--stop-after", 1, *common)
    assert result.exit_code == 0, result.output
    saved = read_config(tmp_path / "run" / "config.yaml")
    assert (saved.epochs, saved.seed, saved.image_size, saved.lr) == (2, 1, 32, 1e-3)

    refused = cli("--index", dataset, "--out", tmp_path / "run", *common)
    assert refused.exit_code == 1 and "--resume" in refused.output
    changed = cli("--resume", tmp_path / "run", "--lr", 0.5, "-q")
    assert changed.exit_code == 1 and "cannot change lr" in changed.output

    resumed = cli("--resume", tmp_path / "run", "-q")
    assert resumed.exit_code == 0, resumed.output
    assert load_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 2


def test_cli_rejects_a_malformed_set_option(tmp_path, dataset):
    result = CliRunner().invoke(main, ["train", "--index", str(dataset), "--out",
                                       str(tmp_path / "r"), "--set", "parts"])
    assert result.exit_code == 1 and "NAME=VALUE" in result.output  # a bad value: one line, exit 1
