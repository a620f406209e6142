"""Fine-tuning with the stem and first stages kept (g2cl.train.freezing, ``frozen_stages``):
exactly those parameters stay as they started, the rest train, and a count the network does
not have is one clear error."""

from __future__ import annotations

import pytest
import torch

from g2cl.model.checkpoint import load_model
from g2cl.model.encoder import build_encoder
from g2cl.train.freezing import freeze_stages
from g2cl.train.trainer import train
from geotiles.errors import InputError
from tests.test_train import dataset, tiny_config  # noqa: F401 (a fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_stem_and_the_first_stages_are_frozen_and_nothing_else():
    backbone = build_encoder("mobilenet_v2", weights="random").backbone
    kept = [backbone.conv_stem, backbone.bn1, backbone.blocks[0], backbone.blocks[1]]
    kept_ids = {id(p) for module in kept for p in module.parameters()}
    frozen = freeze_stages(backbone, 2)
    assert frozen == sum(p.numel() for module in kept for p in module.parameters()) > 0
    for name, parameter in backbone.named_parameters():
        assert parameter.requires_grad == (id(parameter) not in kept_ids), name
    assert freeze_stages(build_encoder("mobilenet_v2", weights="random").backbone, 0) == 0
    with pytest.raises(ValueError, match="has 7 stages"):
        freeze_stages(build_encoder("mobilenet_v2", weights="random").backbone, 8)


def test_a_fine_tuning_with_frozen_stages_keeps_them_bit_for_bit(tmp_path, dataset):  # noqa: F811
    start = tmp_path / "start"
    train(tiny_config(dataset, epochs=1), start)
    train(tiny_config(dataset, epochs=1, weights=str(start / "last.pt"), frozen_stages=2),
          tmp_path / "tuned")
    before, _ = load_model(start / "last.pt")
    after, _ = load_model(tmp_path / "tuned" / "last.pt")
    old, new = before.backbone.state_dict(), after.backbone.state_dict()
    weights = [name for name in new if name.endswith("weight") and "bn" not in name]
    kept = [n for n in weights if n.startswith(("conv_stem", "blocks.0.", "blocks.1."))]
    trained = [n for n in weights if n not in kept]
    assert kept and trained
    assert all(torch.equal(old[name], new[name]) for name in kept)
    assert sum(not torch.equal(old[name], new[name]) for name in trained) == len(trained)


def test_more_frozen_stages_than_the_network_has_is_one_clear_error(tmp_path, dataset):  # noqa: F811
    with pytest.raises(InputError, match="frozen_stages 9: the backbone has 7 stages"):
        train(tiny_config(dataset, epochs=1, frozen_stages=9), tmp_path / "run")
    assert not (tmp_path / "run" / "last.pt").exists()
