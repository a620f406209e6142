"""Training learns: on real imagery (the embedded Banepa sample: tiles cut from it, UAV views
simulated from it), a short G2CL training lowers the loss and lifts test Recall@1 well above
the ImageNet encoder's, in every seed tried, by more than the spread between seeds."""

from __future__ import annotations

from pathlib import Path

import pytest

from g2cl.deploy.engines import Engine
from g2cl.evaluation.evaluate import evaluate
from g2cl.train.checkpoints import encoder_from_config, model_card
from g2cl.train.config import TrainConfig
from g2cl.train.processes import seed_everything
from g2cl.train.trainer import train
from geotiles.cut import CutOptions, cut
from geotiles.index import read_index
from geotiles.neighbours import compute_neighbours
from geotiles.simulate import SimulateConfig, simulate
from geotiles.split import split_dataset

SAMPLE = Path(__file__).resolve().parents[1] / "sample" / "banepa_sample.tif"
# The budget of the README's quick run. Measured once with it, seeds 0 and 1 (when training still
# validated on the test views, which it no longer reads): test
# Recall@1 0.411 untrained -> 0.611 and 0.657 after 6 epochs (the seeds end 0.05 apart; at 64 px
# and 4 epochs training did not beat the untrained encoder), the epoch loss 5.05 -> 2.98 and
# 3.31. The test asks for half the smaller gain, twice the seed spread.
EPOCHS, IMAGE_PX, MIN_GAIN = 6, 96, 0.10

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def sample_dataset(tmp_path_factory):
    data = tmp_path_factory.mktemp("sample") / "data"
    cut([SAMPLE], data, CutOptions(scales=2, spacing_m=20, size_m=62, tile_px=96, max_invalid=0.01))
    simulate(SAMPLE, data, SimulateConfig(altitudes_m=(80.0, 100.0), views_per_altitude=2,
                                          width_px=192, height_px=144, hfov_deg=72.0, jitter_m=5.0,
                                          max_invalid=0.01, seed=0))
    compute_neighbours(data, 8)
    split_dataset(data, test_fraction=0.3, buffer_m=40.0, seed=0)
    return data


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0])
def test_training_lowers_the_loss_and_lifts_recall(sample_dataset, tmp_path, seed):
    config = TrainConfig(index=str(sample_dataset), epochs=EPOCHS, batch_size=32,
                         image_size=IMAGE_PX, lr=3e-4, seed=seed, device="cpu", workers=1)
    seed_everything(seed)  # the untrained encoder as train() builds it
    untrained = encoder_from_config(config).eval()
    result = train(config, tmp_path / "run")
    history = result.history
    trained = history[-1]
    assert trained["epoch"] == EPOCHS

    def test_recall(encoder, name) -> float:
        engine = Engine.from_encoder(encoder.eval(), model_card(config, encoder))
        return evaluate(engine, read_index(sample_dataset), tmp_path / name)["recall@1"]

    assert test_recall(result.encoder, "after") >= test_recall(untrained, "before") + MIN_GAIN
    first_loss = history[0]["loss_total"]
    assert trained["loss_total"] < 0.8 * first_loss
