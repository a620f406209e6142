"""`g2cl export`: the ONNX encoder against torch on tiles of the embedded real sample."""

import hashlib
from pathlib import Path

import numpy as np
import pytest
import rasterio
from click.testing import CliRunner
from PIL import Image
from rasterio.windows import Window

from g2cl.cli import main
from g2cl.model.embed import embed_arrays
from g2cl.model.images import resized_array
from tests.test_evaluate import (
    checkpoint,  # noqa: F401 (a fixture: random mobilenet_v2, 32 px)
)

SAMPLE = Path(__file__).resolve().parents[1] / "sample" / "banepa_sample.tif"


def sample_tiles(count: int, size: int) -> np.ndarray:
    """uint8 (count, size, size, 3): 200 px crops of the real Banepa sample, squeezed to
    ``size`` as training resizes them."""
    tiles = []
    with rasterio.open(SAMPLE) as dataset:
        for number in range(count):
            window = Window(100 + 230 * number, 150 + 170 * number, 200, 200)
            pixels = np.moveaxis(dataset.read([1, 2, 3], window=window), 0, -1)
            tiles.append(resized_array(Image.fromarray(pixels), size))
    return np.stack(tiles)


@pytest.mark.slow
def test_export_matches_torch_on_real_tiles(tmp_path, checkpoint, one_thread):  # noqa: F811
    from g2cl.deploy.onnx import OnnxEncoder
    from g2cl.model.checkpoint import load_model

    out = tmp_path / "encoder.onnx"
    result = CliRunner().invoke(main, ["export", str(checkpoint), "--out", str(out)])
    assert result.exit_code == 0, result.output
    onnx_encoder = OnnxEncoder(out, threads=1)
    meta, card = onnx_encoder.metadata, onnx_encoder.card
    assert card.checkpoint_sha256 == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert (card.backbone, card.image_size, card.embed_dim) == ("mobilenet_v2", 32, 1280)
    assert meta["mean"] == [0.485, 0.456, 0.406] and meta["std"] == [0.229, 0.224, 0.225]
    assert card == load_model(checkpoint)[1]  # the export's card is the checkpoint's

    tiles = sample_tiles(5, 32)
    assert tiles.std() > 10  # real texture, not a flat crop
    encoder, _ = load_model(checkpoint)
    expected = embed_arrays(encoder, tiles).numpy()
    got = onnx_encoder.embed(tiles)  # a batch of 5 through a graph traced at batch 1
    assert got.shape == (5, 1280) and got.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)
    cosine = (got * expected).sum(axis=1) / np.linalg.norm(expected, axis=1)
    assert cosine.min() >= 0.9999, cosine
    np.testing.assert_allclose(onnx_encoder.embed(tiles[2:3])[0], got[2], atol=1e-5)

    again = CliRunner().invoke(main, ["export", str(checkpoint), "--out", str(out)])
    assert again.exit_code == 1 and "pass --overwrite" in again.output


def test_onnx_metadata_of_a_foreign_file_is_refused(tmp_path):
    from g2cl.deploy.onnx import read_onnx_metadata
    from geotiles.errors import InputError

    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x08\x07garbage" * 50)
    with pytest.raises(InputError, match="junk.onnx"):
        read_onnx_metadata(junk)
