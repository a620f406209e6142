"""The heading-doubt turn made from the ground around each view (g2cl.train.ground): a turned
view is the camera's own frame cut at the turned heading, and a doubt training uses it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from PIL import Image

import g2cl.train.ground as ground_module
import g2cl.train.steps as steps
from g2cl.model.images import ground_square, load_resized
from g2cl.train.augment import augment
from g2cl.train.ground import GroundViews, turn_and_cut
from g2cl.train.trainer import train
from geotiles.index import read_index, update_index
from tests.test_data import make_dataset
from tests.test_train import tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


def ground_photo(path, width: int = 360, height: int = 270):
    """A real PNG of smooth, asymmetric texture (no symmetry a turn could hide behind)."""
    coarse = np.random.default_rng(3).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    image = Image.fromarray(coarse).resize((width, height), Image.Resampling.BICUBIC)
    image.save(path)
    return path


def mean_grey_levels(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(float) - b.astype(float)).mean())


def test_a_turn_from_the_ground_is_the_frame_cut_at_the_turned_heading(tmp_path):
    """Truth: the north-up square of the same file at heading h - turn (one PIL rotation of the
    whole frame). The turn from the ground agrees with it to a few grey levels at every turn, the
    opposite turn and the old reflected-border turn do not."""
    path = ground_photo(tmp_path / "view.png")
    size, heading = 48, 30.0
    square = ground_square(path, math.ceil(math.sqrt(2) * size), heading)
    draws = torch.tensor([0.5, 1.0, 0.0, 0.75])  # turns 0, +45, -45, +22.5 deg
    turned = turn_and_cut(np.stack([square] * 4), draws, 45.0, size)
    for image, turn in zip(turned, (0.0, 45.0, -45.0, 22.5)):
        assert mean_grey_levels(image, load_resized(path, size, heading - turn)) < 3.0
        if turn:
            assert mean_grey_levels(image, load_resized(path, size, heading + turn)) > 10.0
    north_up = torch.from_numpy(load_resized(path, size, heading)).permute(2, 0, 1)[None]
    reflected = augment(north_up, torch.ones(1, 3), torch.ones(1, 8), probability=0.0, jitter=0.0,
                        doubt=(torch.tensor([1.0]), 45.0))
    reflected = (reflected[0].permute(1, 2, 0).numpy() * 255).round()
    truth = load_resized(path, size, heading - 45.0)
    assert mean_grey_levels(reflected, truth) > 2 * mean_grey_levels(turned[1], truth)


def test_views_without_a_ground_square_keep_their_pixels_and_their_draw():
    squares = np.random.default_rng(0).integers(0, 256, (2, 17, 17, 3), dtype=np.uint8)
    ground = GroundViews(squares, np.array([-1, 1, 0, -1]))
    pixels = np.zeros((3, 12, 12, 3), np.uint8)
    draws = torch.tensor([0.9, 0.2, 0.1])
    out, left = ground.turned(np.array([0, 1, 3]), pixels, draws, 45.0)
    assert np.array_equal(out[[0, 2]], pixels[[0, 2]])
    assert np.array_equal(out[1], turn_and_cut(squares[[1]], draws[[1]], 45.0, 12)[0])
    assert left.tolist() == pytest.approx([0.9, 0.5, 0.1])


@pytest.fixture(scope="module")
def headed(tmp_path_factory):
    """The tiny grid with every UAV view given a compass heading."""
    directory = make_dataset(tmp_path_factory.mktemp("data") / "grid")
    tiles = read_index(directory).tiles.copy()
    uav = tiles["platform"] == "uav"
    tiles.loc[uav, "heading_deg"] = np.linspace(0.0, 300.0, int(uav.sum()))
    update_index(directory, tiles=tiles)
    return directory


@pytest.mark.parametrize("from_ground", [True, False])
def test_a_doubt_training_turns_its_views_from_the_ground(headed, tmp_path, monkeypatch, from_ground):
    """With heading_doubt_ground every training view comes turned from its ground square (its
    ground cache is built, the squares are turned, and augment's turn is left at none);
    without, augment turns them."""
    seen, cut = [], []

    def spying(*args, doubt=None, **kwargs):
        if doubt is not None:
            seen.append(doubt[0].clone())
        return augment(*args, doubt=doubt, **kwargs)

    def counting(squares, *args):
        cut.append(len(squares))
        return turn_and_cut(squares, *args)

    monkeypatch.setattr(steps, "augment", spying)
    monkeypatch.setattr(ground_module, "turn_and_cut", counting)
    config = dataclasses.replace(tiny_config(headed, epochs=1), heading_doubt_deg=45.0,
                                 heading_doubt_ground=from_ground, cache_dir=str(tmp_path / "cache"))
    train(config, tmp_path / "run")
    grounds = list((tmp_path / "cache").glob(f"ground-{math.ceil(math.sqrt(2) * 32)}px-*.npy"))
    if from_ground:  # augment's turn is left at draw 1/2: none
        assert len(grounds) == 1 and sum(cut) > 0 and bool((torch.cat(seen) == 0.5).all())
    else:
        draws = torch.cat(seen)
        assert grounds == [] and cut == [] and float((draws - 0.5).abs().max()) > 0.1
