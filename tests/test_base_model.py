"""The shipped base model: its card names the file's digest, it is the default model of the
commands that embed a map, a slimmed (float16) file embeds as its checkpoint did, a run can
start from it (or any g2cl model) but only with its network, and a damaged file or one of
another format is one line and exit 1. The new-region pipeline runs on the sample with it."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import geopandas as gpd
import pytest
import torch
from click.testing import CliRunner

from g2cl.cli import main as g2cl_main
from g2cl.model.base import BASE_MODEL, card_sha256, slim_checkpoint
from g2cl.model.checkpoint import BASE_KEY, file_sha256, load_model
from g2cl.model.embed import embed_images
from g2cl.train.checkpoints import encoder_from_config
from g2cl.train.trainer import train
from geotiles.cli import main as geotiles_main
from geotiles.errors import InputError
from tests.test_train import dataset, tiny_config  # noqa: F401 (a fixture)

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample" / "banepa_sample.tif"
FLIGHT = ROOT / "sample" / "flight"

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_model_card_names_the_shipped_files_digest():
    assert BASE_MODEL.is_file()
    assert card_sha256() == file_sha256(BASE_MODEL)


def test_the_shipped_model_loads_with_its_card_and_says_what_it_learnt_from():
    encoder, card = load_model(BASE_MODEL)
    assert (card.backbone, card.north_up, card.batch_norm) == ("mobilenet_v2", True, "shared")
    content = torch.load(BASE_MODEL, weights_only=True)
    facts = content[BASE_KEY]
    assert len(facts["regions"]) >= 4 and not any("holdout" in r for r in facts["regions"])
    assert content["optimizer"] == {} and all(
        t.dtype == torch.float16 for t in content["model"].values() if t.is_floating_point())
    assert all(p.dtype == torch.float32 for p in encoder.parameters())


@pytest.fixture(scope="module")
def trained(tmp_path_factory, dataset):  # noqa: F811
    out = tmp_path_factory.mktemp("run") / "run"
    train(tiny_config(dataset, epochs=1), out)
    return out / "last.pt"


def test_a_slimmed_checkpoint_embeds_as_the_checkpoint(tmp_path, trained, dataset):  # noqa: F811
    digest = slim_checkpoint(trained, tmp_path / "base.pt", {"regions": ["test"]})
    assert digest == file_sha256(tmp_path / "base.pt")
    assert (tmp_path / "base.pt").stat().st_size < 0.6 * trained.stat().st_size
    paths = sorted(dataset.glob("L00*_uav_80.jpg"))[:4]
    full, card = load_model(trained)
    slim, _ = load_model(tmp_path / "base.pt")
    a, b = (embed_images(model, paths, image_size=card.image_size) for model in (full, slim))
    assert torch.nn.functional.cosine_similarity(a, b).min() > 0.999


def test_a_run_starts_from_a_model_only_with_its_network(trained, dataset):  # noqa: F811
    config = tiny_config(dataset, weights=str(trained))
    started = encoder_from_config(config)
    saved, _ = load_model(trained)
    for name, tensor in saved.state_dict().items():
        assert torch.equal(started.state_dict()[name], tensor), name
    with pytest.raises(InputError, match="a run that starts from a model keeps its batch_norm"):
        encoder_from_config(dataclasses.replace(config, batch_norm="per-view"))


def test_another_backbone_from_the_base_model_is_one_line(tmp_path, dataset):  # noqa: F811
    result = CliRunner().invoke(g2cl_main, [
        "train", "--index", str(dataset), "--out", str(tmp_path / "run"), "--weights", "base",
        "--backbone", "efficientnet_lite0", "--epochs", "1", "--batch-size", "8"])
    assert result.exit_code == 1, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("Error")]
    assert len(errors) == 1 and "is a model of backbone mobilenet_v2" in errors[0]
    assert not (tmp_path / "run").exists()


def test_a_damaged_base_model_or_one_of_another_format_is_one_line(tmp_path, dataset):  # noqa: F811
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(BASE_MODEL.read_bytes()[: 100_000])
    other = tmp_path / "other.pt"
    content = torch.load(BASE_MODEL, weights_only=True)
    torch.save({**content, BASE_KEY: {**content[BASE_KEY], "format": 99}}, other)
    for path, problem in ((damaged, "damaged.pt"), (other, "base model of format 99")):
        result = CliRunner().invoke(g2cl_main, ["gallery", "build", "--checkpoint", str(path),
                                                "--index", str(dataset), "--out",
                                                str(tmp_path / "g")])
        assert result.exit_code == 1, result.output
        assert problem in result.output and len(result.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_gallery_and_localise_with_no_checkpoint_use_the_base_model(tmp_path):
    data, gallery, fixes = tmp_path / "data", tmp_path / "gallery", tmp_path / "fixes.csv"
    cut = CliRunner().invoke(geotiles_main, ["cut", str(SAMPLE), "--scales", "1", "--size", "62",
                                             "--tile-px", "96", "--out", str(data)])
    assert cut.exit_code == 0, cut.output
    built = CliRunner().invoke(g2cl_main, ["gallery", "build", "--index", str(data), "--out",
                                           str(gallery), "-q"])
    assert built.exit_code == 0, built.output
    meta = json.loads((gallery / "gallery.json").read_text())
    assert meta["model_sha256"] == file_sha256(BASE_MODEL)
    found = CliRunner().invoke(g2cl_main, ["localise", str(FLIGHT), "--gallery", str(gallery),
                                           "--out", str(fixes), "-q"])
    assert found.exit_code == 0, found.output
    photos = sorted(FLIGHT.glob("*.JPG"))
    table = __import__("pandas").read_csv(fixes)
    assert len(table) == len(photos) and table["error_m"].notna().all()
    # The same model straight from the index (no gallery), with no --checkpoint either.
    again = CliRunner().invoke(g2cl_main, ["localise", str(FLIGHT), "--index", str(data),
                                           "--out", str(tmp_path / "again.csv"), "-q"])
    assert again.exit_code == 0, again.output
    assert list(__import__("pandas").read_csv(tmp_path / "again.csv")["top1_tile_id"]) == \
        list(table["top1_tile_id"])


@pytest.mark.slow
def test_the_new_region_pipeline_on_the_sample(tmp_path):
    args = [SAMPLE, "--photos", FLIGHT, "--track", "--out", tmp_path / "run", "--scales", "1",
            "--tile-px", "96", "--device", "cpu"]

    def run():
        return subprocess.run([sys.executable, str(ROOT / "pipelines" / "localise_region.py"),
                               *map(str, args)], capture_output=True, text=True, cwd=ROOT)

    first = run()
    assert first.returncode == 0, first.stderr
    out = tmp_path / "run"
    fixes = gpd.read_file(out / "fixes.gpkg")
    assert len(fixes) == len(list(FLIGHT.glob("*.JPG")))
    for name in ("report.md", "gallery/gallery.json", "track/track.gpkg", "errors_map.png"):
        assert (out / name).is_file(), name
    assert "## Photos" in (out / "report.md").read_text()
    again = run()
    assert again.returncode == 0 and "cutting" not in again.stderr and "embedding" not in again.stderr
    args[args.index("96")] = "128"
    other = run()
    assert other.returncode == 1 and "--overwrite" in other.stderr


def test_from_base_fine_tunes_the_base_models_network_for_a_third_of_the_epochs(dataset):  # noqa: F811
    from g2cl.pipeline.region import from_base

    config = from_base(tiny_config(dataset, epochs=7, batch_norm="per-view", warmup_epochs=2.0))
    assert (config.weights, config.epochs, config.warmup_epochs) == ("base", 3, 0.5)
    assert (config.backbone, config.batch_norm, config.frozen_stages) == ("mobilenet_v2", "shared", 2)
    started = encoder_from_config(config)
    shipped, _ = load_model(BASE_MODEL)
    for name, tensor in shipped.state_dict().items():
        assert torch.equal(started.state_dict()[name], tensor), name


def test_the_new_region_report_gives_the_fixes_errors_beside_the_top1_errors():
    import pandas as pd

    from g2cl.pipeline.new_region import _photo_errors, _track_errors

    fixes = pd.DataFrame({"image": ["a/1.JPG", "a/2.JPG", "a/3.JPG"], "error_m": [4.0, 30.0, 12.0],
                          "fix_error_m": [0.5, float("nan"), 6.0], "stage": ["registered", "none", "registered"]})
    lines = _photo_errors(fixes)
    # top-1: median of 4, 30, 12 is 12; 2 of 3 strictly below 20 m. Fixes: 0.5 and 6, median 3.25.
    assert lines[0] == ("Top-1 tile centre against the EXIF GPS: median 12.0 m, within 20 m 67%. "
                        "The 2 fixes: median 3.25 m, within 5 m 50%.")
    assert "| 2.JPG | 30.0 |  | none |" in lines and "| 3.JPG | 12.0 | 6.00 | registered |" in lines
    track = {"sequences": {"flight": {"filtered": {"median_m": 1.234}, "smoothed": {"median_m": 0.5}}}}
    assert _track_errors(track) == " Against the EXIF GPS (flight): filtered median 1.23 m, smoothed median 0.50 m."
    assert _track_errors({"sequences": {}}) == ""
