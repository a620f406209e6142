"""The sensor-gap effects of geotiles.sensor_gap, each on a tiny image whose statistics can be
worked out by hand, and their use in training (g2cl.train.augment.randomise_appearance)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geotiles.image_effects import (
    AIRLIGHT_RGB,
    add_haze,
    add_noise,
    cast_shadow,
    channel_gamma,
    colour_transfer,
    crosstalk_matrix,
    hue_rotation,
    jpeg_round_trip,
    masked_blur,
    resample,
    scale_contrast,
    scale_saturation,
    white_balance,
)
from geotiles.sensor_gap import (
    SensorGap,
    SensorGapRanges,
    apply_sensor_gap,
    draw_sensor_gap,
    mix_mask,
)


def constant(value, px: int = 16) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, np.float32), (px, px, 3)).copy()


def checkerboard(px: int = 16) -> np.ndarray:
    board = (np.add.outer(np.arange(px), np.arange(px)) % 2).astype(np.float32)
    return np.repeat(board[..., None], 3, axis=2)


def test_channel_gamma_and_white_balance_act_per_channel():
    assert np.allclose(channel_gamma(constant(0.25), (1.0, 2.0, 0.5))[0, 0], [0.25, 0.0625, 0.5])
    balanced = white_balance(constant([0.4, 0.6, 0.4]), (2.0, 2.0, 0.5))
    assert np.allclose(balanced[0, 0], [0.8, 1.2, 0.2])
    assert np.allclose(channel_gamma(balanced, (1.0, 1.0, 1.0))[0, 0], [0.8, 1.0, 0.2])  # clipped


def test_blur_keeps_the_mean_and_smooths_a_checkerboard():
    board = checkerboard()
    blurred = masked_blur(board, 1.0)
    assert blurred.mean() == pytest.approx(0.5, abs=1e-3)
    assert blurred.std() < 0.1 * board.std()
    assert masked_blur(board, 0.0) is board


def test_resampling_to_half_averages_each_two_by_two_cell():
    # Each 2 x 2 cell of a one-pixel checkerboard averages to 0.5: the coarse product has no
    # trace of it; a constant stays as it is.
    coarse = resample(checkerboard(), 0.5)
    assert np.allclose(coarse, 128 / 255, atol=1 / 255)
    assert np.allclose(resample(constant(0.4), 0.5), 0.4, atol=1 / 255)
    assert np.array_equal(resample(checkerboard(), 1.0), checkerboard())


def test_jpeg_loses_more_at_low_quality():
    noisy = np.random.default_rng(0).random((32, 32, 3)).astype(np.float32)
    errors = [np.abs(jpeg_round_trip(noisy, q) - noisy).mean() for q in (95, 30)]
    assert errors[0] < errors[1]
    assert np.allclose(jpeg_round_trip(constant(0.5), 30), 0.5, atol=2 / 255)


def test_haze_blends_towards_the_airlight():
    assert np.allclose(add_haze(constant(0.0), 0.2)[0, 0], 0.2 * AIRLIGHT_RGB)
    assert np.allclose(add_haze(constant(0.5), 1.0)[0, 0], AIRLIGHT_RGB)


def test_noise_has_the_asked_standard_deviation():
    image = constant(0.5, px=64)
    noisy = add_noise(image, 0.02, np.random.default_rng(1))
    assert (noisy - image).std() == pytest.approx(0.02, rel=0.05)
    assert abs((noisy - image).mean()) < 0.002


def test_contrast_keeps_the_mean_and_scales_the_spread():
    image = 0.25 + 0.5 * checkerboard()  # 0.25 / 0.75, mean 0.5, std 0.25
    flatter = scale_contrast(image, 0.6)
    assert flatter.mean() == pytest.approx(0.5, abs=1e-6)
    assert flatter.std() == pytest.approx(0.15, abs=1e-6)


def test_shadow_darkens_the_far_side_of_its_edge():
    # Edge through the centre, normal pointing to +x (angle 0): the right side darkened by
    # half, the left side untouched, far from the soft edge.
    shaded = cast_shadow(constant(0.8, px=40), 0.5, 0.0, 0.0)
    assert np.allclose(shaded[:, :10], 0.8, atol=1e-3)
    assert np.allclose(shaded[:, -10:], 0.4, atol=1e-3)


def test_colour_transfer_takes_the_reference_statistics():
    rng = np.random.default_rng(2)
    image = (0.2 + 0.3 * rng.random((24, 24, 3))).astype(np.float32)
    reference = (0.5 + 0.1 * rng.random((24, 24, 3))).astype(np.float32)
    moved = colour_transfer(image, reference)
    assert np.allclose(moved.mean(axis=(0, 1)), reference.mean(axis=(0, 1)), atol=1e-5)
    assert np.allclose(moved.std(axis=(0, 1)), reference.std(axis=(0, 1)), atol=1e-5)


def test_the_hue_turn_keeps_greys_and_turns_red_to_green_at_120_degrees():
    turn = hue_rotation(20.0)
    assert np.allclose(turn @ np.full(3, 0.4), 0.4, atol=1e-6)  # a grey stays grey
    assert np.allclose(turn @ turn.T, np.eye(3), atol=1e-6)  # a rotation: lengths kept
    # A third of a turn about the grey axis takes each primary to the next one.
    assert np.allclose(hue_rotation(120.0) @ np.array([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-6)
    assert np.allclose(hue_rotation(120.0) @ np.array([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-6)


def test_cross_talk_leaks_bands_into_each_other_and_keeps_greys():
    matrix = crosstalk_matrix((0.1, 0.0, 0.0, 0.05, 0.0, 0.2))  # R<-G, G<-B, B<-G
    assert np.allclose(matrix.sum(axis=1), 1.0)
    assert np.allclose(matrix @ np.full(3, 0.3), 0.3)
    # Pure green leaks 10 % into red and 20 % into blue; pure red stays red.
    assert np.allclose(matrix @ np.array([0.0, 1.0, 0.0]), [0.1, 0.95, 0.2])
    assert np.allclose(matrix @ np.array([1.0, 0.0, 0.0]), [0.9, 0.0, 0.0])


def test_the_colour_draws_come_only_when_asked_and_leave_the_rest_as_drawn_before():
    plain = [draw_sensor_gap(np.random.default_rng(s), SensorGapRanges().scaled(1.5))
             for s in range(40)]
    assert all(g.hue_deg == 0.0 and g.saturation == 1.0 and not any(g.crosstalk) for g in plain)
    asked = [draw_sensor_gap(np.random.default_rng(s),
                             SensorGapRanges(colour_chance=0.5).scaled(1.5)) for s in range(40)]
    coloured = [g for g in asked if g.hue_deg != 0.0]
    assert 8 <= len(coloured) <= 32  # about half of 40
    # At strength 1.5: hue within 18 degrees, saturation 0.55..1.45, leaks up to 9 %.
    assert all(abs(g.hue_deg) <= 18.0 and 0.55 <= g.saturation <= 1.45
               and max(g.crosstalk) <= 0.09 for g in coloured)
    # The colour draws come after everything else: the other effects are the plain draws.
    neutral = dict(crosstalk=(0.0,) * 6, hue_deg=0.0, saturation=1.0)
    assert all(dataclasses.replace(a, **neutral) == p for a, p in zip(asked, plain))


def test_a_colour_gap_turns_hues_and_saturation_but_keeps_greys_grey():
    gap = SensorGap(crosstalk=(0.05,) * 6, hue_deg=15.0, saturation=1.3)
    grey = constant(0.45)
    assert np.allclose(apply_sensor_gap(grey, gap, np.random.default_rng(0)), grey, atol=1e-5)
    red = constant((0.7, 0.2, 0.2))
    expected = np.clip(scale_saturation(
        np.clip(red @ (hue_rotation(15.0) @ crosstalk_matrix((0.05,) * 6)).T, 0, 1), 1.3), 0, 1)
    assert np.allclose(apply_sensor_gap(red, gap, np.random.default_rng(0)), expected, atol=1e-6)
    assert not np.allclose(expected, red, atol=0.02)


def test_a_neutral_gap_and_strength_zero_change_nothing():
    image = np.random.default_rng(3).random((16, 16, 3)).astype(np.float32)
    assert np.allclose(apply_sensor_gap(image, SensorGap(), np.random.default_rng(0)), image,
                       atol=1e-6)
    drawn = draw_sensor_gap(np.random.default_rng(4), SensorGapRanges().scaled(0.0))
    expected = dataclasses.replace(SensorGap(), shadow_angle_deg=drawn.shadow_angle_deg,
                                   shadow_offset=drawn.shadow_offset)
    assert drawn == expected


def test_training_randomisation_is_seeded_per_image_and_honours_its_probability():
    from g2cl.train.augment import randomise_appearance

    pixels = np.random.default_rng(5).integers(0, 256, (6, 24, 24, 3), dtype=np.uint8)
    seeds = np.arange(6) * 1000 + 7
    assert np.array_equal(randomise_appearance(pixels, seeds, probability=0.0, strength=1.0),
                          pixels)
    changed = randomise_appearance(pixels, seeds, probability=1.0, strength=1.0, group=2)
    assert all(not np.array_equal(changed[i], pixels[i]) for i in range(6))
    # Groups of 2 images never straddle a DDP rank's share: the second rank's 4 images come out
    # as they do in the whole batch.
    share = randomise_appearance(pixels[2:], seeds[2:], probability=1.0, strength=1.0, group=2)
    assert np.array_equal(share, changed[2:])
    assert np.array_equal(
        randomise_appearance(pixels, seeds + 1, probability=1.0, strength=1.0, group=2)[0:1],
        randomise_appearance(pixels[:2], seeds[:2] + 1, probability=1.0, strength=1.0,
                             group=2)[0:1])


# --- a second gap over part of the image (appearance_mix) ----------------------------------------


def test_the_mix_draws_come_only_when_asked_and_leave_the_rest_as_drawn_before():
    coloured = SensorGapRanges(colour_chance=0.5).scaled(1.5)
    before = [draw_sensor_gap(np.random.default_rng(s), coloured) for s in range(60)]
    assert all(g.second is None for g in before)
    asked = [draw_sensor_gap(np.random.default_rng(s), dataclasses.replace(coloured, mix_chance=0.5))
             for s in range(60)]
    mixed = [g for g in asked if g.second is not None]
    assert 15 <= len(mixed) <= 45  # about half of 60
    # The mix draws come after everything else, the colour draws included.
    neutral = dict(second=None, mix_cell=0.0, mix_hue_deg=0.0, mix_cover=0.5)
    assert all(dataclasses.replace(a, **neutral) == b for a, b in zip(asked, before))
    # Patches of 0.15..0.6 of the side, or (about a third) keyed to ground colour; covering
    # 0.2..0.8; the second gap has no second of its own.
    keyed = [g for g in mixed if g.mix_cell == 0.0]
    assert 2 <= len(keyed) <= len(mixed) - 2
    assert all(0.15 <= g.mix_cell <= 0.6 for g in mixed if g not in keyed)
    assert all(0.2 <= g.mix_cover <= 0.8 and g.second.second is None for g in mixed)
    assert SensorGapRanges(mix_chance=0.5).scaled(0.0).mix_chance == 0.0


def test_patches_of_a_second_gap_cover_their_share_in_smooth_blobs_and_change_only_there():
    image = np.random.default_rng(8).uniform(0.2, 0.8, (96, 96, 3)).astype(np.float32)
    darker = SensorGap(gains=(0.5, 0.5, 0.5))
    gap = SensorGap(second=darker, mix_cell=0.3, mix_cover=0.4)
    mask = mix_mask(image, gap, np.random.default_rng(7))[..., 0]
    assert abs(mask.mean() - 0.4) < 0.05
    # Smooth: neighbouring pixels differ little; patches, not speckle: mostly 0 or 1.
    assert np.abs(np.diff(mask, axis=0)).max() < 0.35 and np.abs(np.diff(mask, axis=1)).max() < 0.35
    assert ((mask < 0.01) | (mask > 0.99)).mean() > 0.4
    out = apply_sensor_gap(image, gap, np.random.default_rng(7))  # the same draws: the same mask
    untouched, covered = mask == 0.0, mask == 1.0
    assert np.allclose(out[untouched], image[untouched], atol=1e-6)
    assert np.allclose(out[covered], 0.5 * image[covered], atol=1e-6)


def test_a_colour_keyed_second_gap_follows_the_ground_colour():
    # Vegetation on the left half, red roofs on the right.
    image = constant((0.2, 0.5, 0.2), px=32)
    image[:, 16:] = (0.6, 0.3, 0.25)
    darker = SensorGap(gains=(0.5, 0.5, 0.5))
    towards_red = apply_sensor_gap(image, SensorGap(second=darker, mix_hue_deg=0.0, mix_cover=0.5),
                                   np.random.default_rng(0))
    # The key is red - green: the roofs take the second gap, the vegetation keeps the first
    # (away from the seam, which the key's light smoothing softens).
    assert np.allclose(towards_red[:, :13], image[:, :13], atol=1e-6)
    assert np.allclose(towards_red[:, 19:], 0.5 * image[:, 19:], atol=1e-6)
    # Turned half a circle, the key picks the vegetation instead.
    towards_green = apply_sensor_gap(image, SensorGap(second=darker, mix_hue_deg=180.0, mix_cover=0.5),
                                     np.random.default_rng(0))
    assert np.allclose(towards_green[:, :13], 0.5 * image[:, :13], atol=1e-6)
    assert np.allclose(towards_green[:, 19:], image[:, 19:], atol=1e-6)


def test_a_mixed_gap_keeps_one_noise_and_one_jpeg_for_the_whole_product():
    image = constant(0.5, px=32)
    second = SensorGap(noise_sigma=0.2, jpeg_quality=10)  # its noise and JPEG are not applied
    gap = SensorGap(second=second, mix_cell=0.3, mix_cover=0.5)
    assert np.allclose(apply_sensor_gap(image, gap, np.random.default_rng(1)), image, atol=1e-6)


def test_training_randomisation_with_a_mix_is_seeded_and_checked_in_the_config():
    from g2cl.train.augment import randomise_appearance
    from g2cl.train.config import TrainConfig
    from geotiles.errors import InputError

    pixels = np.random.default_rng(5).integers(0, 256, (8, 24, 24, 3), dtype=np.uint8)
    seeds = np.arange(8) * 1000 + 7
    first = randomise_appearance(pixels, seeds, probability=1.0, strength=1.5, mix=1.0)
    assert np.array_equal(first, randomise_appearance(pixels, seeds, probability=1.0, strength=1.5, mix=1.0))
    plain = randomise_appearance(pixels, seeds, probability=1.0, strength=1.5)
    assert not np.array_equal(first, plain)
    with pytest.raises(InputError, match="appearance_mix"):
        TrainConfig(index="x", appearance_mix=1.5)
