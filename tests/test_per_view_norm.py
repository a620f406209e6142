"""Per-view batch norm (TrainConfig.batch_norm = "per-view"): every weight shared, each view
normalised by its own statistics in training and after it."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from g2cl.model.checkpoint import load_model
from g2cl.model.embed import embed_arrays, embed_images
from g2cl.model.encoder import build_encoder, keep_statistics_per_view
from g2cl.train.config import TrainConfig
from geotiles.errors import InputError
from tests.test_data import make_dataset
from tests.test_export_onnx import sample_tiles

pytestmark = pytest.mark.usefixtures("one_thread")


def _norm_pair():
    """A batch norm with non-trivial weights and statistics, and a plain copy of it."""
    torch.manual_seed(0)
    norm = nn.BatchNorm2d(3)
    with torch.no_grad():
        norm.weight.copy_(torch.tensor([0.5, 1.5, -1.0]))
        norm.bias.copy_(torch.tensor([0.1, -0.2, 0.3]))
        norm.running_mean.copy_(torch.tensor([1.0, -1.0, 0.5]))
        norm.running_var.copy_(torch.tensor([2.0, 0.5, 1.0]))
    return norm, _copy(norm)


def _copy(norm: nn.BatchNorm2d) -> nn.BatchNorm2d:
    plain = nn.BatchNorm2d(norm.num_features)
    plain.load_state_dict({k: v for k, v in norm.state_dict().items() if not k.endswith("_uav")})
    return plain


def test_training_normalises_each_half_as_two_separate_batch_norms_would():
    norm, plain = _norm_pair()
    satellite_copy, uav_copy = plain, _copy(plain)
    holder = nn.Sequential(norm)
    keep_statistics_per_view(holder)
    assert sorted(k for k in norm.state_dict() if k.endswith("_uav")) == [
        "num_batches_tracked_uav", "running_mean_uav", "running_var_uav"]
    # The two views' batches differ in mean and spread, as a map product and photos do.
    satellite = torch.randn(5, 3, 4, 4) * 2.0 + 3.0
    uav = torch.randn(7, 3, 4, 4) * 0.5 - 1.0
    norm.train(), satellite_copy.train(), uav_copy.train()
    norm.split = 5
    out = norm(torch.cat([satellite, uav]))
    torch.testing.assert_close(out[:5], satellite_copy(satellite))
    torch.testing.assert_close(out[5:], uav_copy(uav))
    # Each view's running statistics moved as its own batch norm's did, and only by its half.
    torch.testing.assert_close(norm.running_mean, satellite_copy.running_mean)
    torch.testing.assert_close(norm.running_var, satellite_copy.running_var)
    torch.testing.assert_close(norm.running_mean_uav, uav_copy.running_mean)
    torch.testing.assert_close(norm.running_var_uav, uav_copy.running_var)
    assert int(norm.num_batches_tracked) == int(norm.num_batches_tracked_uav) == 1
    assert not torch.allclose(norm.running_mean, norm.running_mean_uav)

    # After training: each view by its own running statistics, the same weights.
    norm.eval(), satellite_copy.eval(), uav_copy.eval()
    probe = torch.randn(4, 3, 4, 4)
    norm.view = "satellite"
    torch.testing.assert_close(norm(probe), satellite_copy(probe))
    norm.view = "uav"
    torch.testing.assert_close(norm(probe), uav_copy(probe))
    norm.view = None
    with pytest.raises(ValueError, match="view='satellite' or view='uav'"):
        norm(probe)
    norm.train()
    norm.split = None
    with pytest.raises(ValueError, match="pass split"):
        norm(probe)


def _train_one_pass(encoder, satellite, uav):
    """One training-mode forward pass over a pair batch: the running statistics move."""
    encoder.train()
    with torch.no_grad():
        encoder.forward_pair(satellite, uav)
    return encoder.eval()


def _views():
    tiles = torch.from_numpy(sample_tiles(8, 32)).permute(0, 3, 1, 2).float() / 255.0
    satellite = tiles * 0.6 + 0.3  # a hazy, flat product
    return satellite, tiles


def test_an_encoder_with_per_view_batch_norm_embeds_each_view_by_its_own_statistics():
    torch.manual_seed(0)
    encoder = build_encoder("mobilenet_v2", "random", batch_norm="per-view")
    torch.manual_seed(0)
    shared = build_encoder("mobilenet_v2", "random")
    # The same weights and buffer names as a shared encoder, plus the UAV view's statistics.
    extra = set(encoder.state_dict()) - set(shared.state_dict())
    assert extra and all(k.endswith("_uav") for k in extra)
    assert set(shared.state_dict()) <= set(encoder.state_dict())
    for name, tensor in shared.state_dict().items():
        assert torch.equal(encoder.state_dict()[name], tensor), name

    satellite, uav = _views()
    _train_one_pass(encoder, satellite, uav)
    tiles = sample_tiles(4, 32)
    as_satellite = embed_arrays(encoder, tiles, view="satellite")
    as_uav = embed_arrays(encoder, tiles, view="uav")
    assert not torch.allclose(as_satellite, as_uav, atol=1e-3)
    with pytest.raises(ValueError, match="view='satellite' or view='uav'"):
        embed_arrays(encoder, tiles)
    with pytest.raises(ValueError, match="unknown view 'map'"):
        embed_arrays(encoder, tiles, view="map")

    # A shared encoder embeds both views alike: the view is only a name to it.
    _train_one_pass(shared, satellite, uav)
    torch.testing.assert_close(embed_arrays(shared, tiles, view="satellite"),
                               embed_arrays(shared, tiles, view="uav"))
    torch.testing.assert_close(embed_arrays(shared, tiles), embed_arrays(shared, tiles, view="uav"))


def test_the_setting_is_checked():
    with pytest.raises(InputError, match="batch_norm must be one of shared, per-view"):
        TrainConfig(batch_norm="per-domain")
    with pytest.raises(ValueError, match="unknown batch_norm"):
        build_encoder("mobilenet_v2", "random", batch_norm="per-domain")


@pytest.mark.slow
def test_training_saves_and_reloads_both_views_statistics_and_exports_each_view(tmp_path):
    """A per-view run trains (its step splits the batch) and its checkpoint reloads with both
    views' statistics apart. ONNX: one graph per view, each equal to torch on its view; an export
    without a view, or a graph asked for the other view, is refused with the reason."""
    import numpy as np
    from click.testing import CliRunner

    from g2cl.cli import main
    from g2cl.deploy.engines import load_engine
    from g2cl.deploy.export import export_onnx
    from g2cl.deploy.onnx import OnnxEncoder
    from g2cl.train.trainer import train

    data = make_dataset(tmp_path / "grid", splits={0: "test", 1: "test", 2: "buffer", 3: "val"})
    config = TrainConfig(index=str(data), backbone="mobilenet_v2", weights="random",
                         image_size=32, batch_size=8, epochs=1, cluster_size=4, device="cpu",
                         warmup_epochs=0.5, lr=1e-3, workers=1, batch_norm="per-view")
    train(config, tmp_path / "run")
    encoder, card = load_model(tmp_path / "run")
    assert card.batch_norm == "per-view" and card.per_view and encoder.batch_norm == "per-view"
    norms = [m for m in encoder.modules() if hasattr(m, "running_mean_uav")]
    assert norms and any(not torch.allclose(m.running_mean, m.running_mean_uav) for m in norms)
    paths = sorted(data.glob("L00*_uav_80.jpg"))[:3]
    as_uav = embed_images(encoder, paths, image_size=32, view="uav")
    as_satellite = embed_images(encoder, paths, image_size=32, view="satellite")
    assert not torch.allclose(as_uav, as_satellite, atol=1e-4)

    with pytest.raises(InputError, match="export one view at a time"):
        export_onnx(tmp_path / "run", tmp_path / "encoder.onnx")
    assert not (tmp_path / "encoder.onnx").exists()
    result = CliRunner().invoke(main, ["export", str(tmp_path / "run"), "--view", "uav",
                                       "--out", str(tmp_path / "uav.onnx")])
    assert result.exit_code == 0 and "uav view" in result.output, result.output
    tiles = sample_tiles(4, 32)

    def agree(got, expected):
        expected = expected.numpy()
        cosine = (got * expected).sum(axis=1) / np.linalg.norm(expected, axis=1)
        assert cosine.min() >= 0.9999, cosine

    uav_graph = OnnxEncoder(tmp_path / "uav.onnx", threads=1)
    assert uav_graph.metadata["view"] == "uav"
    agree(uav_graph.embed(tiles, view="uav"), embed_arrays(encoder, tiles, view="uav"))
    with pytest.raises(InputError, match="embeds uav images only"):
        uav_graph.embed(tiles, view="satellite")
    # A checkpoint run under onnxruntime: both graphs behind one engine.
    engine = load_engine(tmp_path / "run", "onnx", threads=1)
    for view in ("uav", "satellite"):
        agree(engine.embed_files(paths, view=view),
              embed_images(encoder, paths, image_size=32, view=view))
    with pytest.raises(InputError, match="normalises tiles and photos apart"):
        engine.embed_files(paths)

    # The deployable path: a saved gallery holds the tiles as the satellite view embeds them,
    # and photos localised in it match photos localised against the index directly.
    from g2cl.position.localise import localise
    from g2cl.search.gallery import build_gallery, read_gallery
    from g2cl.search.map import SearchMap
    from g2cl.search.queries import gallery_tiles
    from geotiles.index import read_index

    index = read_index(data)
    torch_engine = load_engine(tmp_path / "run")
    build_gallery(torch_engine, index, tmp_path / "gallery")
    gallery = read_gallery(tmp_path / "gallery")
    assert gallery.card == torch_engine.card
    tiles = gallery_tiles(index, torch_engine.card.selection)
    assert list(tiles["tile_id"]) == list(gallery.tiles["tile_id"])
    tile_paths = [index.image_path(p) for p in tiles["location"]]
    np.testing.assert_allclose(gallery.embeddings, embed_images(
        encoder, tile_paths, image_size=32, view="satellite").numpy(), atol=1e-5)
    assert not np.allclose(gallery.embeddings, embed_images(
        encoder, tile_paths, image_size=32, view="uav").numpy(), atol=1e-4)
    saved, _ = localise(torch_engine, SearchMap.from_gallery(gallery, torch_engine), paths,
                        use_faiss=False, unrotated=True)
    direct, _ = localise(torch_engine, SearchMap.from_index(torch_engine, index), paths,
                         unrotated=True)
    np.testing.assert_allclose(saved[["lon", "lat"]].to_numpy(float),
                               direct[["lon", "lat"]].to_numpy(float), atol=1e-9)

    # The setting's default is unchanged by it: no statistics per view, one graph for both.
    shared = dataclasses.replace(config, batch_norm="shared")
    train(shared, tmp_path / "shared")
    assert not any(k.endswith("_uav") for k in load_model(tmp_path / "shared")[0].state_dict())
    assert export_onnx(tmp_path / "shared", tmp_path / "shared.onnx", view="uav")["view"] is None
