"""Per-image photometric standardisation inside the encoder (TrainConfig.photometric)."""

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from g2cl.model.embed import embed_arrays, normalise
from g2cl.model.encoder import build_encoder, standardise
from tests.test_export_onnx import sample_tiles


def test_standardise_by_hand():
    # One image, two channels of four pixels: channel 0 is (0, 2, 4, 6): mean 3, variance 5.
    image = torch.tensor([[[[0.0, 2.0], [4.0, 6.0]], [[1.0, 1.0], [1.0, 1.0]]]])
    out = standardise(image, "channel")
    expected0 = (torch.tensor([[0.0, 2.0], [4.0, 6.0]]) - 3.0) / np.sqrt(5.0 + 1e-4)
    torch.testing.assert_close(out[0, 0], expected0)
    # A flat channel (an empty tile) stays finite: zero, not 0/0.
    torch.testing.assert_close(out[0, 1], torch.zeros(2, 2))
    assert standardise(image, "none") is image
    with pytest.raises(ValueError, match="unknown photometric 'grey'"):
        standardise(image, "grey")


def _cosines(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    return (a * b).sum(dim=1).numpy()


def test_channel_standardisation_is_blind_to_gains_offsets_and_haze():
    """Real tiles under a colour cast, an exposure change and haze (a per-channel gain and
    offset) embed as they did with "channel"; without it the embeddings move."""
    torch.manual_seed(0)
    tiles = torch.from_numpy(sample_tiles(4, 48)).permute(0, 3, 1, 2).float() / 255.0
    gains = torch.tensor([0.8, 0.95, 1.05])[:, None, None]
    haze, airlight = 0.3, torch.tensor([0.72, 0.76, 0.82])[:, None, None]
    cast = (tiles * gains) * (1 - haze) + airlight * haze  # in [0, 1]: no clipping hides it
    assert cast.max() <= 1.0 and (cast - tiles).abs().mean() > 0.05
    for photometric, blind in (("channel", True), ("none", False)):
        torch.manual_seed(0)
        encoder = build_encoder("mobilenet_v2", "random", photometric=photometric).eval()
        with torch.no_grad():
            plain = encoder(normalise(tiles, encoder.mean, encoder.std))
            moved = encoder(normalise(cast, encoder.mean, encoder.std))
        cosine = _cosines(plain, moved)
        if blind:
            assert cosine.min() > 0.9999, cosine
        else:
            assert cosine.max() < 0.999, cosine


@pytest.mark.slow
def test_channel_checkpoint_round_trip_and_onnx_parity(tmp_path, one_thread):
    """A "channel" checkpoint loads as "channel", its ONNX export standardises inside the graph
    (equal to torch), and a checkpoint saved before the setting existed loads as "none"."""
    from g2cl.cli import main
    from g2cl.deploy.onnx import OnnxEncoder
    from g2cl.model.checkpoint import load_model
    from g2cl.train.checkpoints import (
        capture_rng_state,
        load_checkpoint,
        save_checkpoint,
    )
    from g2cl.train.config import TrainConfig

    torch.manual_seed(0)
    encoder = build_encoder("mobilenet_v2", "random", photometric="channel")
    optimizer = torch.optim.AdamW(encoder.parameters())
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    config = TrainConfig(backbone="mobilenet_v2", weights="random", image_size=32,
                         photometric="channel")
    path = save_checkpoint(tmp_path / "model.pt", model=encoder, optimizer=optimizer,
                           scheduler=scheduler, epoch=1, config=config,
                           rng_state=capture_rng_state(), metrics={})
    loaded, card = load_model(path)
    assert loaded.photometric == "channel" and card.photometric == "channel"

    out = tmp_path / "encoder.onnx"
    result = CliRunner().invoke(main, ["export", str(path), "--out", str(out)])
    assert result.exit_code == 0, result.output
    onnx_encoder = OnnxEncoder(out, threads=1)
    assert onnx_encoder.card.photometric == "channel"
    tiles = sample_tiles(5, 32)
    expected = embed_arrays(loaded, tiles).numpy()
    got = onnx_encoder.embed(tiles)
    cosine = (got * expected).sum(axis=1) / np.linalg.norm(expected, axis=1)
    assert cosine.min() >= 0.9999, cosine
    unstandardised = embed_arrays(build_encoder("mobilenet_v2", "random"), tiles).numpy()
    assert not np.allclose(unstandardised, expected, atol=1e-3)  # the setting changes the result

    content = torch.load(path, weights_only=True)
    # As a checkpoint written before the setting (and before the card).
    del content["config"]["photometric"], content["model_card"]
    older = tmp_path / "older.pt"
    torch.save(content, older)
    assert load_checkpoint(older)["config"].photometric == "none"
    assert load_model(older)[0].photometric == "none"
    assert load_model(older)[1].photometric == "none"
