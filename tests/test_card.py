"""The model card: built from a training config, round-tripped through JSON, refused when
damaged, and the same card whichever file carries the model (checkpoint, run folder, pipeline
run folder, ONNX export, gallery)."""

from __future__ import annotations

import json

import pytest

from g2cl.model.card import ModelCard, Selection
from g2cl.train.config import TrainConfig
from geotiles.errors import InputError
from tests.test_evaluate import checkpoint, write_dataset  # noqa: F401 (a fixture)


def test_a_card_from_settings_round_trips_through_json():
    config = TrainConfig(image_size=96, tau=0.07, north_up=False, batch_norm="per-view",
                         photometric="channel", setting=5, scales=(0, 2), altitudes=(80.0,))
    card = ModelCard.from_settings(config, embed_dim=1280, image_size=96)
    assert card.temperature == 0.07 and card.per_view and not card.north_up
    assert card.selection == Selection(5, (0, 2), (80.0,)) == Selection.of(config)
    again = ModelCard.from_dict(json.loads(json.dumps(card.to_dict())))
    assert again == card and again.checkpoint_sha256 is None
    assert card.replace(checkpoint_sha256="a" * 64).checkpoint_sha256 == "a" * 64


@pytest.mark.parametrize("change, problem", [
    ({"tau": 0}, "tau must be a positive number"),
    ({"image_size": -3}, "image_size must be a positive whole number"),
    ({"batch_norm": "per-domain"}, "batch_norm must be one of shared, per-view"),
    ({"north_up": "yes"}, "north_up must be true or false"),
    ({"checkpoint_sha256": "abc"}, "checkpoint_sha256 must be 64 hex digits"),
    ({"selection": {"setting": 9}}, "selection setting must be 1 to 6"),
    ({"selection": {"scales": ["x"]}}, "selection scales must be a list of numbers"),
])
def test_a_damaged_card_is_one_error_naming_its_file(change, problem):
    values = {**ModelCard("mobilenet_v2", 1280, 128, 0.1).to_dict(), **change}
    with pytest.raises(InputError, match=f"card.json: model card: {problem}"):
        ModelCard.from_dict(values, "card.json")
    with pytest.raises(InputError, match="card.json: model card lacks tau"):
        ModelCard.from_dict({"backbone": "b", "embed_dim": 1, "image_size": 1}, "card.json")


@pytest.mark.slow
def test_every_file_of_a_model_carries_one_card(tmp_path, checkpoint, one_thread):  # noqa: F811
    from click.testing import CliRunner

    from g2cl.cli import main
    from g2cl.deploy.engines import load_engine
    from g2cl.model.checkpoint import file_sha256, load_model, model_file
    from g2cl.search.gallery import build_gallery, read_gallery
    from geotiles.index import read_index

    run = tmp_path / "runs" / "sample"  # a pipeline run keeps its training in train/
    (run / "train").mkdir(parents=True)
    (run / "train" / "last.pt").write_bytes(checkpoint.read_bytes())
    assert model_file(run) == model_file(run / "train") == run / "train" / "last.pt"
    _, card = load_model(run)
    assert card.checkpoint_sha256 == file_sha256(checkpoint) and card.image_size == 32
    exported = CliRunner().invoke(main, ["export", str(run), "--out", str(tmp_path / "m.onnx")])
    assert exported.exit_code == 0, exported.output
    onnx = load_engine(tmp_path / "m.onnx")  # the file says onnxruntime
    assert onnx.kind == "onnx" and onnx.card == card == load_engine(run).card
    dataset = write_dataset(tmp_path / "data")
    build_gallery(onnx, read_index(dataset), tmp_path / "gallery")
    saved = read_gallery(tmp_path / "gallery")
    assert saved.card == card and saved.model == (tmp_path / "m.onnx").resolve()
    with pytest.raises(InputError, match="holds no model: no last.pt"):
        model_file(tmp_path / "data")

