"""Issue 13: today's recipe against the robust recipe, on gaps neither was tuned on.

    python benchmarks/robust.py --baseline-code DIR                  # every study, seeds 0 1 2
    python benchmarks/robust.py --baseline-code DIR --studies naip --seeds 0
    python benchmarks/robust.py --studies gap --regions banepa-ss --seeds 0   # one region of a study
    python benchmarks/robust.py --table-only

DIR is a checkout of commit 3b46ea3 (the last commit before issue 13: per-side flips, uniform
tile draws, no sensor-gap randomisation): ``git worktree add DIR 3b46ea3``; its runs are made by
that code (its own benchmarks/ablation.py ``run_one``, in a subprocess), so "today" is exactly
what was pushed, not an imitation. Its shared data must be at DIR/../shared/data, as in a
workplace checkout (a symlink does).

Studies (each region prepared once with the region pipeline's own steps, as ablation.py does):

- ``naip``: naip-xt (views from NAIP 2020, tiles from 2009/2012/2015/2018) at the region
  pipeline's default budget (12 epochs, batch 64, 128 px, lr 3e-4), L_P + L_G.
- ``gap``: banepa-ux, drone views from the 13 cm Banepa orthophoto against a satellite version
  made by :func:`unseen_look` (0.7 m, channel cross-talk, warm cast, S-curve, sharpening, noise
  on luminance, JPEG 40): operations neither recipe's augmentation has, and other settings than
  regions.satellite_version's; and banepa-ss, the same region with views and tiles from the
  same orthophoto, the same-source reference. Default pipeline budget.
- ``gap2``: banepa-hx, a harsher unseen look (:func:`harsh_look`), against the same banepa-ss
  reference. Its settings were fixed, and written here, before any run of it, and are not to be
  changed after seeing a result: the orthophoto area-averaged to 1.0 m in UTM (``geotiles
  degrade`` with every effect off) and shifted by (+2.0 m east, -1.5 m north), about two pixels;
  then on the whole image, in this order: seasonal desaturation (saturation 0.55, towards luma);
  channel cross-talk by the matrix HARSH_MIX (stronger than unseen_look's); a cool-green cast
  (gains 0.84, 1.04, 1.20); haze 0.35 towards a blue-grey airlight (0.72, 0.76, 0.82); an
  optics blur of sigma 1.2 px (valid pixels only); noise of sigma 6/255 drawn per channel
  (colour noise); JPEG quality 20 (4:2:0); random seed 14. Beyond what the robust recipe draws
  (SensorGapRanges: haze <= 0.25, gains 0.85..1.15, JPEG >= 30, no cross-talk, no desaturation)
  and beyond today's banepa-xp look (0.5 m, saturation, JPEG 50). Default pipeline budget.
- ``gap3``: banepa-mx, a third unseen look (:func:`mosaic_look`), fixed on 2026-12-20 before
  any run of it, after the standardised recipe was conceived (on what banepa-hx's failure
  suggested: its cast, haze and gains are per-channel affine changes) and before any setting
  of it was chosen: the orthophoto area-averaged to 1.2 m and shifted by (-2.5 m east, +1.0 m
  north); vertical strips 400 m wide, each with its own per-channel gains uniform in 0.85..1.15
  (a mosaic of acquisitions); gamma 1.6; a warm-magenta cast (gains 1.15, 0.90, 0.95); channel
  cross-talk by MOSAIC_MIX (another pattern than the other looks'); contrast 0.7 about the
  mean; an optics blur of sigma 0.8 px, then an unsharp mask (radius 2, 120 %); noise of
  4/255 on luminance and 3/255 per channel; JPEG 25; random seed 15. Its gamma and JPEG go
  past the robust recipe's ranges (gamma <= 1.35, JPEG >= 30) and it has operations neither
  recipe draws (strips, cross-talk, sharpening). Default pipeline budget.
- ``gap4``: banepa-px, a fourth unseen look (:func:`pansharp_look`), fixed on 2026-12-21 and
  committed before any run of it, together with the wide64 recipe that it tests: the
  orthophoto area-averaged to 1.0 m and shifted by (+1.0 m east, +2.5 m north); an
  illumination gradient across the scene (gain 0.85 to 1.15 towards a bearing of 30 degrees);
  another sensor's bands, as a hue turned 20 degrees about the grey axis; saturation 1.4;
  gamma 0.8; pan-sharpening (the colour, the difference from luma, area-averaged over 4 x 4
  pixels, i.e. 4 m, and spread back bilinearly; the luminance sharp); noise of 2/255 on
  luminance; JPEG 30; random seed 16. Neither recipe draws a hue turn, a colour resolution of
  its own, a saturation above 1 or a gradient across the scene. Run with long64 (the pipeline's
  pick: a 1.0 m map), wide64 and today's recipe, paired by seed. Added on the evening of
  2026-12-21, seed 0 only (the time left): wide64's two changes one at a time,
  ``wide64-ranges`` (strength 1.5 on half the tiles) and ``wide64-often`` (strength 1 on 80 %),
  against long64; no setting is chosen on them.
- Recipes: ``today`` (the baseline code), ``robust`` (this code, images fed as they are) and
  ``standardised`` (robust, and each image standardised per channel inside the encoder:
  TrainConfig.photometric = "channel", g2cl.model.encoder.standardise). The standardised recipe has no
  setting to tune; it was tried first on banepa-hx (seed 0), so banepa-hx is not unseen for it:
  banepa-mx is its unseen gap. ``long64``: the robust recipe on 64 px images for 96 epochs, the
  region pipeline's budget for a coarse map since 2026-12-20. It was chosen on banepa-hx, seed 0 (so
  banepa-hx is not unseen for it either; banepa-mx is), by these runs, in this order (R@1 %):
  robust 128 px 12 epochs 22.1 (the published run); standardised 128/12 20.7; robust 64/12 15.9;
  standardised 64/12 16.3; robust 64/48 46.7 (its training loss was still falling at 12 epochs,
  and at 48); banepa-ss robust 64/48 93.6 (as 128/12); robust 64/96 52.2. 96 epochs were kept
  over 48 by a rule set before the 96-epoch run: only if at least 5 points better. The
  standardisation gave nothing there and is not in it. It was first made the pipeline's default
  for every region; naip-xt then fell from 69.9 to 64.2 (seed 0) and banepa-ss from 93.6 to
  91.3 ± 0.2, so the preset's 128 px / 12 epochs stayed and the pipeline takes long64 only where
  the map reaches the encoder at least 1.5 times coarser than the views (g2cl.pipeline.fitting;
  PIPELINE_PICKS below). That threshold was set after the runs on banepa-hx, banepa-ss,
  naip-xt and banepa-mx, between the gaps where 64 px did not help (1.00) and where it did
  (2.06, 2.48); banepa-ux (1.45) falls under it. banepa-mx's long64 result was known when the
  rule was written, though no setting was chosen on it.
  ``wide64`` (2026-12-21): long64 with the sensor-gap randomisation at 1.5 times its reach
  (appearance_strength 1.5: gamma 0.63..1.53, gains 0.78..1.23, JPEG 15..97, haze <= 0.38,
  blur <= 2.25 px, resampling down to 0.1) on 80 % of the satellite images instead of 50 %.
  Set before any run of it from what the failing coarse looks go past (banepa-hx and banepa-mx:
  gamma 1.6, JPEG 20-25, haze 0.35) and from the parts study (without the randomisation,
  banepa-mx loses 15 points): so banepa-hx and banepa-mx are not unseen for it; banepa-px is.
  The rule for adopting it, written after banepa-px seed 0 (long64 75.6, wide64 81.7) and
  before seeds 1 and 2: the pipeline's coarse-map budget becomes wide64 if, over seeds 0-2 on
  banepa-px, its paired gain over long64 is at least 2 points on the mean and no seed is worse.
- ``gap5``: banepa-sx, a fifth unseen look (:func:`seasonal_look`), fixed on 2026-12-21 and
  committed before any run of it, together with the colour64 recipe that it tests: the
  orthophoto area-averaged to 0.9 m and shifted by (-1.0 m east, -2.0 m north); another season,
  its vegetation dry (each pixel in proportion to its green excess over 0.06, up to 80 %,
  towards the straw colour of its own luma, 0.62 : 0.55 : 0.38); a low sun (gamma 1.2, contrast 1.15); scattered cloud
  (shadows darkening by up to 40 % and thin cloud veiling other ground by up to 35 % towards
  white, each a smooth random field of 90 m cells); an optics blur of 0.7 px; colour noise of
  3/255; JPEG 35; random seed 17. No recipe draws a change that depends on what the ground is
  (vegetation), or one in patches across the tile as cloud makes. Its resolution gap (0.9 m
  against the views' 0.48 m at the encoder: 1.86) gives it wide64 in the region pipeline. Run
  with wide64, colour64 and today's recipe, paired by seed.
  ``colour64``: wide64 with another sensor's bands and colour processing on half of the
  randomised tiles (appearance_colour 0.5: each band leaking up to 6 % into each other one, a
  hue turn within 12 degrees, saturation 0.7..1.3, all at strength 1.5 as wide64 has it). The
  rule for adopting it, written with it before any run: the pipeline's coarse-map budget takes
  appearance_colour 0.5 if, over seeds 0-2 on banepa-sx, colour64's paired gain over wide64 is
  at least 2 points of Recall@1 on the mean and no seed is worse. Issue 13's goal is then
  judged on banepa-sx with the recipe that rule gives. Measured: +1.5 ± 3.3 points (seeds
  +1.5, +4.7, -1.8), not adopted; the pick stays wide64 (60.6 ± 1.0, 33.0 ± 0.7 below
  banepa-ss; today's recipe 37.7 ± 2.0).
- ``gap6``: banepa-wx, a sixth unseen look (:func:`wet_look`), fixed on 2026-12-21 and
  committed before any run of it, together with the mix64 recipe that it tests: the orthophoto
  area-averaged to 1.1 m and shifted by (+1.5 m east, -1.0 m north); the wet season, its
  vegetation lush (each pixel in proportion to its green excess over 0.06, up to 60 %, towards
  itself darkened to 0.75 and saturated 1.4); valley haze towards a blue-grey airlight (0.70,
  0.76, 0.86), from 0.08 to 0.40 across the scene as a smooth random field of 250 m cells;
  another sensor's balance (gains 0.93, 1.00, 1.10) and gamma 0.9; a pushbroom's smear (blur
  sigma 1.3 px along x, 0.4 px along y); noise of 3/255 on luminance; JPEG 30; random seed 18.
  No recipe draws a blur longer one way than the other; wide64 draws neither a change that
  depends on the ground nor one that varies across the tile (beyond a straight shadow edge);
  mix64 draws both kinds, but not this look's. Run with wide64 (the pipeline's pick: a 1.1 m
  map), mix64 and today's recipe, paired by seed.
  ``mix64``: wide64 with a second sensor gap over part of half the randomised tiles
  (appearance_mix 0.5: in smooth patches of 0.15..0.6 of the side, or, a third of the time,
  where the ground has a colour along a random opponent-colour direction; covering 0.2..0.8 of
  the tile). Set from what banepa-sx (cloud, dry vegetation), banepa-mx (strips) and banepa-px
  (a gradient) vary across a tile, which no recipe drew, so those looks are not unseen for it.
  The rule for adopting it, written with it before any run: the pipeline's coarse-map budget
  takes appearance_mix 0.5 if, over seeds 0-2 on banepa-wx, mix64's paired gain over wide64 is
  at least 2 points of Recall@1 on the mean and no seed is worse. Issue 13's goal is then
  judged on banepa-wx with the recipe that rule gives. mix64 on banepa-sx (gap5), where wide64's
  runs exist, is a check on a look it was set from, not a test. Measured (3 seeds): mix64 over
  wide64 -1.8, +6.6, +14.9 (mean +6.6 ± 8.4): the mean passes, but seed 0 is worse, so the rule
  is not met and the pipeline keeps wide64 (74.0 ± 5.3, 19.6 ± 5.3 below banepa-ss; today's
  recipe 31.1 ± 3.5, 59.0 ± 6.0 below).
- ``perview64`` (2026-12-22): wide64 with per-view batch norm (TrainConfig.batch_norm =
  "per-view", g2cl.model.encoder.keep_statistics_per_view): every weight still shared by the two views,
  the scale and shift of each batch norm too, but each view normalised by its own statistics,
  in training (its half of the batch) and after it (its own running statistics: the map's for
  tiles, the photos' for views). A look's overall colour, contrast, haze and sharpness move the
  channel statistics of every layer; this takes them out at every layer, where the standardised
  recipe took them out of the input only. It has no setting, and it was set from no look: it
  came from reading how the encoder meets two products in one batch, after the gap6 runs and
  before any run of it. So banepa-wx and banepa-sx are both unseen for it. The rule for adopting
  it, written with it before any run: the pipeline's coarse-map budget takes batch_norm
  "per-view" if, over seeds 0-2 on each of banepa-wx (gap6) and banepa-sx (gap5), its paired
  gain over wide64 is at least 2 points of Recall@1 on the mean, and at most one of the six
  seeds is worse. Issue 13's goal is then judged on banepa-wx with the recipe that rule gives.
  Measured (3 seeds, 2026-12-22): over wide64 +5.8, +2.6, +12.8 on banepa-wx (81.0 ± 1.7
  against 74.0 ± 5.3) and +7.7, +4.4, +5.1 on banepa-sx (66.3 ± 2.4 against 60.6 ± 1.0): every
  seed better, so the rule is met and the pipeline's coarse-map budget keeps the statistics per
  view (g2cl.pipeline.fitting.COARSE_BATCH_NORM). ONNX export makes one graph per view.
- ``gap7``: banepa-ax, a seventh unseen look (:func:`archive_look`), fixed on 2026-12-22 and
  committed before any run of it, after perview64's banepa-wx runs and before its banepa-sx
  runs had ended: the orthophoto area-averaged to 0.8 m and shifted by (-2.0 m east, -0.5 m
  north); an archive mosaic of square film frames 300 m wide, each vignetted (gain 1 at its
  centre to 0.75 at its corners) and with its own exposure (0.9..1.1) and colour temperature
  (red and blue gains 1 + t and 1 - t, |t| <= 0.05); faded film (saturation 0.7, a sepia tint
  of 15 %), a hard print (contrast 1.25), an optics blur of 0.6 px, film grain (luminance noise
  clumped by a 1 px blur, 5/255), JPEG 35; random seed 19. Its resolution gap (0.8 m: 1.65)
  gives it the coarse-map budget. No recipe draws vignetting, a sepia tint or clumped grain.
  It is unseen for every recipe. The recipes it tests, and the rule, fixed with it: the
  pipeline's pick P is perview64 if perview64's rule (above) is met, wide64 otherwise; against
  P runs P with mix64's second gap (mixpv64 over perview64, or mix64 over wide64), and today's
  recipe. The coarse-map budget takes appearance_mix 0.5 if, over seeds 0-2 on banepa-ax, its
  paired gain over P is at least 2 points of Recall@1 on the mean and no seed is worse. Issue
  13's goal is then judged on banepa-ax with the recipe these rules give. Measured (3 seeds,
  2026-12-22): P is perview64 (its rule was met), 83.3 ± 1.5; mixpv64 88.4 ± 0.6, over it +4.8,
  +4.5, +6.3: the rule is met and the coarse-map budget takes appearance_mix 0.5
  (g2cl.pipeline.fitting.COARSE_APPEARANCE_MIX). mixpv64 is 5.1 ± 0.6 points below
  same-source banepa-ss (paired by seed), today's recipe 61.0 ± 2.3, 29.1 ± 0.7 below.
- ``gap8``: banepa-ox, an eighth unseen look (:func:`ortho_look`), fixed on 2026-12-22 and
  committed with its rule before any run of it, after every recipe here was set: the
  orthophoto area-averaged to 0.9 m and shifted by (+0.5 m east, +2.0 m north); orthorectified
  on a coarse terrain model (the ground displaced by a smooth random field of 200 m cells, a
  standard deviation of 1.5 m on each axis, resampled bilinearly); pre-monsoon dust (gains
  1.12, 1.08, 0.80, then haze 0.20 towards a dust airlight 0.80 : 0.72 : 0.60); over-exposed
  (gain 1.3, clipped, so bright roofs burn out); lifted blacks (0.06); posterised to 32 levels
  per channel; JPEG 40; random seed 20. No recipe draws a displacement that varies across a
  tile, clipping on purpose, lifted blacks or posterisation. Its resolution gap (0.9 m: 1.86)
  gives it the coarse-map budget, which is mixpv64 now. It is unseen for every recipe, and no
  setting is chosen on it. It is run with mixpv64 and today's recipe, 3 seeds. The rule, fixed
  with it: issue 13's goal (within 10 points of same-source) is met on an unseen look if
  mixpv64's mean Recall@1 over seeds 0-2 on banepa-ox is within 10 points of banepa-ss's
  (robust, the pipeline's pick there), paired by seed. mixpv64 is also run on banepa-px, -wx and
  -sx (gap4, gap6, gap5): looks that earlier recipes were set or adopted on, so checks of where
  the pipeline now stands, not tests; nothing is chosen on them.
  Measured (3 seeds, 2026-12-22): mixpv64 86.9 ± 1.0 (85.7, 87.5, 87.5), 6.7 ± 1.4 points below
  banepa-ss paired by seed (8.2, 5.7, 6.1): the rule is met. Today's recipe 65.6 ± 2.0, 24.5 ±
  2.5 below; mixpv64 over it +21.3 ± 1.1. R@5 96.9 against 88.5, median error 3.7 against 4.5 m.
  The checks (3 seeds each, below banepa-ss paired by seed): banepa-px 86.3 ± 1.4, 7.3 ± 1.4
  below (wide64 11.9); banepa-wx 82.4 ± 2.4, 11.2 ± 2.2 below (perview64 12.5); banepa-sx
  73.2 ± 3.7, 20.3 ± 3.8 below (perview64 27.3). Nothing was chosen on them.
- ``floor`` (2026-12-21, after gap6's first seed): banepa-rx, the orthophoto area-averaged to
  banepa-wx's 1.1 m and shifted as it is, with no other change: how much of a coarse map's
  distance from same-source is its resolution alone, which no appearance randomisation can give
  back. Run with wide64, the pipeline's pick there (the same 2.27 gap); nothing is chosen on it.
  Measured (3 seeds): 92.1 ± 0.9, 1.5 ± 0.8 below banepa-ss, against banepa-wx's 19.6 ± 5.3.
- ``ablation``: naip-xt's ablation rows 1 (L_P) and 8 (L_P + L_G) with the robust recipe, at
  the ablation's budget (benchmarks/results/ablation_naip-xt.md has today's).
- ``parts`` (2026-12-21): which parts of the robust recipe earn their place. The robust recipe
  against itself with one part changed: ``no-appearance`` (no sensor-gap randomisation:
  appearance = off), ``no-pose`` (no per-side shift, turn and scale: the pair-consistent
  mirrors and quarter turns stay) and ``both-sides`` (the randomisation on the views as well as
  the tiles). On banepa-ux at the pipeline's budget (a cross-platform gap) and naip-xt at the
  ablation's budget (cross-time), robust rerun beside them the same day, paired by seed. No
  setting is chosen here: the variants and regions were fixed before the first run. The
  epoch-first tile draws have no switch and are not taken out. Added after those runs, in the
  time left: banepa-mx (the coarse unseen map) at the budget the pipeline gives it (64 px, 96
  epochs: long64), seed 0 only.
- ``select``: which checkpoint to evaluate: naip-xt with 'val' blocks (geotiles split
  --val-fraction 0.1), robust recipe at the ablation's budget validated every epoch; best.pt
  (by val) and last.pt are both evaluated on the test views.

What each recipe was tuned on: today's on zanzibar-xp (benchmarks/ablation.py PUSH_BUDGET's
note); the robust recipe's ranges (geotiles.appearance.SensorGapRanges, TrainConfig's
augment_*) were set from what separates products and UAV poses, before any run here, and
were not changed after. Neither saw banepa-ux's look, and naip-xt's test locations are seen
only here. Results: benchmarks/results/robust.md and .csv, rewritten after every run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from datetime import UTC
from pathlib import Path

import numpy as np

from geotiles.errors import InputError
from geotiles.image_effects import decode_jpeg, encode_jpeg, hue_rotation
from geotiles.outputs import atomic_file, write_text_atomic

if __package__:  # imported as benchmarks.robust
    from .ablation import ABLATION_BUDGET, Row, _record, _settings, claim, prepare_region, release, run_one
    from .regions import REGIONS, SHARED_DATA, Region
else:  # run as a script: its folder is the first on the path
    from ablation import ABLATION_BUDGET, Row, _record, _settings, claim, prepare_region, release, run_one
    from regions import REGIONS, SHARED_DATA, Region

HERE = Path(__file__).resolve().parent

RESULTS = HERE / "results"
# The first work folder (benchmarks/_work/robust) is gone; its runs live on as the published
# rows of results/robust.csv, which write_table keeps.
DEFAULT_WORK = HERE / "_work" / "robust2"
BASELINE_COMMIT = "3b46ea3"
# The region pipeline's default training budget (pipelines/train_region.py Preset).
PIPELINE_BUDGET = dict(epochs=12, batch_size=64, image_size=128, lr=3e-4, warmup_epochs=1.0,
                       val_every=0)
ALL_PARTS = ("P", "GS", "GU", "GC")


def unseen_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int) -> np.ndarray:
    """A satellite product look that no augmentation here draws (uint8 RGB -> uint8 RGB):
    channel cross-talk (a colour matrix, not per-channel gains), a warm cast, an S-shaped tone
    curve, an unsharp mask (sharpening halos), noise on luminance only, then JPEG."""
    from PIL import Image, ImageFilter

    x = rgb.astype(np.float32) / 255.0
    mix = np.array([[0.82, 0.15, 0.03], [0.08, 0.80, 0.12], [0.02, 0.22, 0.76]], np.float32)
    x = np.clip(x @ mix.T * np.array([1.10, 1.0, 0.86], np.float32), 0, 1)
    x = x + 0.6 * (x * x * (3 - 2 * x) - x)  # towards smoothstep: an S-curve
    sharpened = Image.fromarray((np.clip(x, 0, 1) * 255).astype(np.uint8)).filter(
        ImageFilter.UnsharpMask(radius=2, percent=90, threshold=2))
    x = np.asarray(sharpened, np.float32)
    x = x + rng.normal(0, 5.0, x.shape[:2]).astype(np.float32)[..., None]
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap2's look, fixed before any run of it (see the module docstring); never tuned on a result.
HARSH_MIX = np.array([[0.70, 0.20, 0.10], [0.15, 0.70, 0.15], [0.05, 0.25, 0.70]], np.float32)
HARSH_SATURATION, HARSH_GAINS, HARSH_HAZE = 0.55, (0.84, 1.04, 1.20), 0.35
HARSH_AIRLIGHT = np.array([0.72, 0.76, 0.82], np.float32)
HARSH_BLUR_PX, HARSH_NOISE = 1.2, 6.0


def harsh_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
               valid: np.ndarray | None = None) -> np.ndarray:
    """gap2's satellite look (uint8 RGB -> uint8 RGB): seasonal desaturation, strong channel
    cross-talk, a cool-green cast, heavy haze, an optics blur (over ``valid`` pixels only, so
    that empty areas do not bleed in), colour noise per channel, then JPEG."""
    from geotiles.image_effects import masked_blur, scale_saturation, white_balance

    x = scale_saturation(rgb.astype(np.float32) / 255.0, HARSH_SATURATION)
    x = white_balance(np.clip(x, 0, 1) @ HARSH_MIX.T, HARSH_GAINS)
    x = np.clip(x, 0, 1) * np.float32(1 - HARSH_HAZE) + HARSH_AIRLIGHT * np.float32(HARSH_HAZE)
    x = masked_blur(x, HARSH_BLUR_PX, valid) * 255.0
    x = x + rng.normal(0, HARSH_NOISE, x.shape).astype(np.float32)
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap3's look, fixed on 2026-12-20 before any run of it (see the module docstring): a mosaic of
# acquisitions, each strip with its own colour, then a flat, over-sharpened product.
MOSAIC_STRIP_M, MOSAIC_GAIN = 400.0, (0.85, 1.15)
MOSAIC_GAMMA, MOSAIC_GAINS = 1.6, (1.15, 0.90, 0.95)
MOSAIC_MIX = np.array([[0.75, 0.10, 0.15], [0.10, 0.78, 0.12], [0.12, 0.10, 0.78]], np.float32)
MOSAIC_CONTRAST, MOSAIC_BLUR_PX = 0.7, 0.8
MOSAIC_NOISE_LUMA, MOSAIC_NOISE_COLOUR = 4.0, 3.0


def mosaic_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
                valid: np.ndarray | None = None, gsd_m: float = 1.2) -> np.ndarray:
    """gap3's satellite look (uint8 RGB -> uint8 RGB): vertical strips MOSAIC_STRIP_M wide, each
    with its own per-channel gains (uniform in MOSAIC_GAIN), as a mosaic of acquisitions; a
    gamma of 1.6; a warm-magenta cast; channel cross-talk (another pattern than the other
    looks'); contrast 0.7 about the mean; an optics blur, then an over-sharpening unsharp mask;
    noise on luminance and per channel; then JPEG."""
    from PIL import Image, ImageFilter

    from geotiles.image_effects import masked_blur, scale_contrast, tone_curve, white_balance

    x = rgb.astype(np.float32) / 255.0
    width = max(1, int(round(MOSAIC_STRIP_M / gsd_m)))
    for start in range(0, x.shape[1], width):
        x[:, start:start + width] *= rng.uniform(*MOSAIC_GAIN, size=3).astype(np.float32)
    x = white_balance(tone_curve(x, MOSAIC_GAMMA), MOSAIC_GAINS)
    x = scale_contrast(np.clip(x, 0, 1) @ MOSAIC_MIX.T, MOSAIC_CONTRAST)
    x = masked_blur(np.clip(x, 0, 1), MOSAIC_BLUR_PX, valid)
    sharpened = Image.fromarray((np.clip(x, 0, 1) * 255).astype(np.uint8)).filter(
        ImageFilter.UnsharpMask(radius=2, percent=120, threshold=1))
    x = np.asarray(sharpened, np.float32)
    x = x + rng.normal(0, MOSAIC_NOISE_LUMA, x.shape[:2]).astype(np.float32)[..., None]
    x = x + rng.normal(0, MOSAIC_NOISE_COLOUR, x.shape).astype(np.float32)
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap4's look, fixed on 2026-12-21 before any run of it (see the module docstring): the
# pan-sharpened product of another sensor, its colour four times coarser than its luminance.
PANSHARP_GRADIENT, PANSHARP_GRADIENT_BEARING_DEG = (0.85, 1.15), 30.0
PANSHARP_HUE_DEG, PANSHARP_SATURATION, PANSHARP_GAMMA = 20.0, 1.4, 0.8
PANSHARP_CHROMA_FACTOR, PANSHARP_NOISE_LUMA = 4, 2.0


def pansharp_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
                  valid: np.ndarray | None = None) -> np.ndarray:
    """gap4's satellite look (uint8 RGB -> uint8 RGB): an illumination gradient across the
    scene (gain 0.85 to 1.15 towards a bearing of 30 degrees); another sensor's bands, as a hue
    turned by 20 degrees about the grey axis; a vivid product (saturation 1.4) with lifted
    mid-tones (gamma 0.8); pan-sharpening, its colour (the difference from luma) area-averaged
    over 4 x 4 pixels and spread back bilinearly while the luminance stays sharp; noise on
    luminance; then JPEG."""
    from PIL import Image

    from geotiles.image_effects import LUMA_RGB, scale_saturation, tone_curve

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    bearing = np.deg2rad(PANSHARP_GRADIENT_BEARING_DEG)
    along = (np.arange(cols, dtype=np.float32)[None, :] * np.sin(bearing)
             - np.arange(rows, dtype=np.float32)[:, None] * np.cos(bearing))
    along = (along - along.min()) / max(float(along.max() - along.min()), 1e-6)
    low, high = PANSHARP_GRADIENT
    x = x * (low + (high - low) * along)[..., None]
    x = np.clip(x, 0, 1) @ hue_rotation(PANSHARP_HUE_DEG).T
    x = tone_curve(scale_saturation(np.clip(x, 0, 1), PANSHARP_SATURATION), PANSHARP_GAMMA)
    luma = x @ LUMA_RGB
    small = (max(1, cols // PANSHARP_CHROMA_FACTOR), max(1, rows // PANSHARP_CHROMA_FACTOR))
    chroma = np.stack([
        np.asarray(Image.fromarray(np.ascontiguousarray(x[..., band] - luma, np.float32))
                   .resize(small, Image.Resampling.BOX)
                   .resize((cols, rows), Image.Resampling.BILINEAR), np.float32)
        for band in range(3)], axis=-1)
    x = (luma[..., None] + chroma) * 255.0
    x = x + rng.normal(0, PANSHARP_NOISE_LUMA, x.shape[:2]).astype(np.float32)[..., None]
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap5's look, fixed on 2026-12-21 before any run of it (see the module docstring): a product
# of another season under scattered cloud, its vegetation dry and its sun low.
SEASON_STRAW, SEASON_GREEN_SPAN, SEASON_DRY_SHARE = (0.62, 0.55, 0.38), 0.06, 0.8
SEASON_GAMMA, SEASON_CONTRAST, SEASON_CLOUD_CELL_M = 1.2, 1.15, 90.0
SEASON_SHADOW, SEASON_THIN_CLOUD = 0.4, 0.35
SEASON_CLOUD_RGB = np.array([0.92, 0.93, 0.95], np.float32)
SEASON_BLUR_PX, SEASON_NOISE = 0.7, 3.0


def relief(rng: np.random.Generator, rows: int, cols: int, cell_px: float) -> np.ndarray:
    """Smooth random relief (rows, cols): unit noise on a grid of ``cell_px`` cells, spread
    bicubically over the image (the looks' clouds and haze)."""
    from PIL import Image

    grid = rng.normal(size=(int(rows / cell_px) + 2, int(cols / cell_px) + 2)).astype(np.float32)
    return np.asarray(Image.fromarray(grid).resize((cols, rows), Image.Resampling.BICUBIC), np.float32)


def cloud_field(rng: np.random.Generator, rows: int, cols: int, cell_px: float) -> np.ndarray:
    """A smooth random cover in [0, 1] (rows, cols): :func:`relief` where it stands above 0.8
    (about a fifth of the ground, in blobs a few cells wide), ramping to full over another 0.6."""
    return np.clip((relief(rng, rows, cols, cell_px) - 0.8) / 0.6, 0.0, 1.0)


def seasonal_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
                  valid: np.ndarray | None = None, gsd_m: float = 0.9) -> np.ndarray:
    """gap5's satellite look (uint8 RGB -> uint8 RGB): another season, its vegetation dry (each
    pixel in proportion to its green excess, up to 80 %, towards the straw colour of its own
    luma, 0.62 : 0.55 : 0.38; the rest untouched); a low sun (gamma 1.2, contrast 1.15); scattered
    cloud (shadows darkening by up to 40 %, and thin cloud veiling other places by up to 35 %
    towards white, each a smooth random field with cells of 90 m); an optics blur of 0.7 px;
    colour noise of 3/255; then JPEG."""
    from geotiles.image_effects import LUMA_RGB, masked_blur, scale_contrast, tone_curve

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    green = x[..., 1] - 0.5 * (x[..., 0] + x[..., 2])
    dry = SEASON_DRY_SHARE * np.clip(green / SEASON_GREEN_SPAN, 0.0, 1.0)[..., None]
    straw = np.asarray(SEASON_STRAW, np.float32)
    x = x * (1 - dry) + (x @ LUMA_RGB)[..., None] * (straw / (straw @ LUMA_RGB)) * dry
    x = scale_contrast(tone_curve(np.clip(x, 0, 1), SEASON_GAMMA), SEASON_CONTRAST)
    cell = SEASON_CLOUD_CELL_M / gsd_m
    shadow = cloud_field(rng, rows, cols, cell)[..., None]
    veil = cloud_field(rng, rows, cols, cell)[..., None]
    x = np.clip(x, 0, 1) * (1 - SEASON_SHADOW * shadow)
    x = x * (1 - SEASON_THIN_CLOUD * veil) + SEASON_CLOUD_RGB * (SEASON_THIN_CLOUD * veil)
    x = masked_blur(x, SEASON_BLUR_PX, valid) * 255.0
    x = x + rng.normal(0, SEASON_NOISE, x.shape).astype(np.float32)
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


@dataclass(frozen=True)
class Study:
    name: str
    region: Region
    budget: dict
    rows: tuple[tuple[str, str, dict], ...]  # (row, label, TrainConfig overrides)
    recipes: tuple[str, ...] = ("today", "robust")
    val_fraction: float = 0.0


# gap6's look, fixed on 2026-12-21 before any run of it (see the module docstring): a product
# of the wet season from a pushbroom sensor, under valley haze that thickens and thins.
WET_DEEPEN, WET_GREEN_SPAN, WET_DARKEN, WET_SATURATION = 0.6, 0.06, 0.75, 1.4
WET_HAZE, WET_HAZE_CELL_M = (0.08, 0.40), 250.0
WET_AIRLIGHT = np.array([0.70, 0.76, 0.86], np.float32)
WET_GAINS, WET_GAMMA = (0.93, 1.00, 1.10), 0.9
WET_BLUR_PX, WET_NOISE_LUMA = (1.3, 0.4), 3.0  # (across rows, i.e. along x; along columns)


def wet_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
             valid: np.ndarray | None = None, gsd_m: float = 1.1) -> np.ndarray:
    """gap6's satellite look (uint8 RGB -> uint8 RGB): the wet season, its vegetation lush (each
    pixel in proportion to its green excess over 0.06, up to 60 %, towards itself darkened to
    0.75 and saturated 1.4); valley haze towards a blue-grey airlight (0.70, 0.76, 0.86), from
    0.08 to 0.40 across the scene as a smooth random field of 250 m cells; another sensor's
    balance (gains 0.93, 1.00, 1.10) and gamma 0.9; a pushbroom's smear (blur sigma 1.3 px
    along x, 0.4 px along y); noise of 3/255 on luminance; then JPEG."""
    from scipy import ndimage

    from geotiles.image_effects import scale_saturation, tone_curve, white_balance

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    green = x[..., 1] - 0.5 * (x[..., 0] + x[..., 2])
    lush = WET_DEEPEN * np.clip(green / WET_GREEN_SPAN, 0.0, 1.0)[..., None]
    deep = np.clip(scale_saturation(x * np.float32(WET_DARKEN), WET_SATURATION), 0, 1)
    x = x * (1 - lush) + deep * lush
    field = relief(rng, rows, cols, WET_HAZE_CELL_M / gsd_m)
    low, high = WET_HAZE
    spread = max(float(field.max() - field.min()), 1e-6)
    haze = (low + (high - low) * (field - field.min()) / spread)[..., None]
    x = x * (1 - haze) + WET_AIRLIGHT * haze
    x = tone_curve(white_balance(np.clip(x, 0, 1), WET_GAINS), WET_GAMMA)
    weights = np.ones((rows, cols), np.float32) if valid is None else valid.astype(np.float32)
    sigma = (WET_BLUR_PX[1], WET_BLUR_PX[0], 0)
    blurred = ndimage.gaussian_filter(x * weights[..., None], sigma)
    norm = ndimage.gaussian_filter(weights, sigma[:2])[..., None]
    x = np.where(norm > 1e-6, blurred / np.maximum(norm, 1e-6), x) * 255.0
    x = x + rng.normal(0, WET_NOISE_LUMA, x.shape[:2]).astype(np.float32)[..., None]
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap7's look, fixed on 2026-12-22 before any run of it (see the module docstring): an archive
# aerial mosaic of film frames, each vignetted and exposed on its own, scanned with film grain.
ARCHIVE_FRAME_M, ARCHIVE_VIGNETTE = 300.0, 0.25
ARCHIVE_EXPOSURE, ARCHIVE_TILT = (0.9, 1.1), 0.05
ARCHIVE_SATURATION, ARCHIVE_SEPIA, ARCHIVE_SEPIA_RGB = 0.7, 0.15, (1.07, 1.0, 0.85)
ARCHIVE_CONTRAST, ARCHIVE_GRAIN, ARCHIVE_GRAIN_PX, ARCHIVE_BLUR_PX = 1.25, 5.0, 1.0, 0.6


def archive_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
                 valid: np.ndarray | None = None, gsd_m: float = 0.8) -> np.ndarray:
    """gap7's satellite look (uint8 RGB -> uint8 RGB): an archive mosaic of square film frames
    300 m wide (the grid at a random offset), each vignetted (gain falling from 1 at its centre
    to 0.75 at its corners, with the squared distance) and with its own exposure (a gain uniform
    in 0.9..1.1) and colour temperature (red and blue gains 1 + t and 1 - t, t uniform within
    0.05); then faded film (saturation 0.7, a sepia tint of 15 % towards luma coloured 1.07 :
    1.00 : 0.85), a hard print (contrast 1.25), an optics blur of 0.6 px, film grain (luminance
    noise clumped by a 1 px blur, 5/255 after it), and JPEG."""
    from scipy import ndimage

    from geotiles.image_effects import LUMA_RGB, masked_blur, scale_contrast, scale_saturation

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    frame = ARCHIVE_FRAME_M / gsd_m
    offset = rng.uniform(0, frame, size=2)
    gain = np.ones((rows, cols, 3), np.float32)
    row_frame = np.floor((np.arange(rows) + offset[0]) / frame).astype(int)
    col_frame = np.floor((np.arange(cols) + offset[1]) / frame).astype(int)
    u = 2 * ((np.arange(rows) + offset[0]) / frame - row_frame) - 1  # -1..1 across a frame
    v = 2 * ((np.arange(cols) + offset[1]) / frame - col_frame) - 1
    vignette = 1 - ARCHIVE_VIGNETTE * (u[:, None] ** 2 + v[None, :] ** 2) / 2
    gain *= vignette[..., None].astype(np.float32)
    for r in np.unique(row_frame):
        for c in np.unique(col_frame):
            exposure, tilt = rng.uniform(*ARCHIVE_EXPOSURE), rng.uniform(-ARCHIVE_TILT, ARCHIVE_TILT)
            cell = np.ix_(row_frame == r, col_frame == c)
            gain[cell] *= np.float32(exposure) * np.array([1 + tilt, 1.0, 1 - tilt], np.float32)
    x = np.clip(x * gain, 0, 1)
    x = scale_saturation(x, ARCHIVE_SATURATION)
    x = x * (1 - ARCHIVE_SEPIA) + (x @ LUMA_RGB)[..., None] * np.asarray(
        ARCHIVE_SEPIA_RGB, np.float32) * ARCHIVE_SEPIA
    x = scale_contrast(np.clip(x, 0, 1), ARCHIVE_CONTRAST)
    x = masked_blur(x, ARCHIVE_BLUR_PX, valid) * 255.0
    grain = ndimage.gaussian_filter(rng.normal(size=(rows, cols)).astype(np.float32), ARCHIVE_GRAIN_PX)
    grain *= np.float32(ARCHIVE_GRAIN / max(float(grain.std()), 1e-6))
    x = x + grain[..., None]
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


# gap8's look, fixed on 2026-12-22 before any run of it (see the module docstring): a dusty
# pre-monsoon product, orthorectified on a coarse terrain model, over-exposed and posterised.
ORTHO_WARP_M, ORTHO_WARP_CELL_M = 1.5, 200.0
DUST_GAINS, DUST_HAZE, DUST_AIRLIGHT = (1.12, 1.08, 0.80), 0.20, (0.80, 0.72, 0.60)
ORTHO_EXPOSURE, ORTHO_BLACK, ORTHO_LEVELS = 1.3, 0.06, 32


def ortho_look(rgb: np.ndarray, rng: np.random.Generator, jpeg_quality: int,
               valid: np.ndarray | None = None, gsd_m: float = 0.9) -> np.ndarray:
    """gap8's satellite look (uint8 RGB -> uint8 RGB): orthorectified on a coarse terrain
    model, so the ground is displaced by a smooth random field (each axis its own
    :func:`relief` of 200 m cells, scaled to a standard deviation of 1.5 m, sampled
    bilinearly); pre-monsoon dust (gains 1.12 : 1.08 : 0.80, then haze 0.20 towards a dust
    airlight 0.80 : 0.72 : 0.60); over-exposed (gain 1.3, clipped: bright roofs burn out);
    lifted blacks (0.06); posterised to 32 levels per channel; then JPEG."""
    from scipy import ndimage

    from geotiles.image_effects import white_balance

    x = rgb.astype(np.float32) / 255.0
    rows, cols = x.shape[:2]
    cell = ORTHO_WARP_CELL_M / gsd_m
    shifts = []
    for _ in range(2):
        field = relief(rng, rows, cols, cell)
        shifts.append(field * np.float32(ORTHO_WARP_M / gsd_m / max(float(field.std()), 1e-6)))
    grid_r, grid_c = np.meshgrid(np.arange(rows, dtype=np.float32),
                                 np.arange(cols, dtype=np.float32), indexing="ij")
    where = [grid_r + shifts[0], grid_c + shifts[1]]
    x = np.stack([ndimage.map_coordinates(x[..., band], where, order=1, mode="nearest")
                  for band in range(3)], axis=-1)
    x = white_balance(x, DUST_GAINS)
    airlight = np.asarray(DUST_AIRLIGHT, np.float32)
    x = np.clip(x, 0, 1) * np.float32(1 - DUST_HAZE) + airlight * np.float32(DUST_HAZE)
    x = np.clip(x * np.float32(ORTHO_EXPOSURE), 0, 1)
    x = ORTHO_BLACK + (1 - ORTHO_BLACK) * x
    x = np.rint(np.round(x * (ORTHO_LEVELS - 1)) / (ORTHO_LEVELS - 1) * 255.0)
    return decode_jpeg(encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), jpeg_quality))


@dataclass(frozen=True)
class Look:
    """A derived satellite raster of Banepa: a neutral ``geotiles degrade`` to ``gsd_m`` shifted
    by ``shift_m`` (east, north), then ``look`` on the whole image."""

    region: str
    file: str
    gsd_m: float
    shift_m: tuple[float, float]
    jpeg: int
    seed: int
    look: object  # (rgb, rng, jpeg_quality, valid) -> rgb

    def path(self, work: Path) -> Path:
        return work / self.region / "inputs" / self.file


LOOKS = {
    "banepa-ux": Look("banepa-ux", "banepa_unseen_70cm.tif", 0.7, (-1.5, 1.0), 40, 13,
                      lambda rgb, rng, quality, valid: unseen_look(rgb, rng, quality)),
    "banepa-hx": Look("banepa-hx", "banepa_harsh_100cm.tif", 1.0, (2.0, -1.5), 20, 14, harsh_look),
    "banepa-mx": Look("banepa-mx", "banepa_mosaic_120cm.tif", 1.2, (-2.5, 1.0), 25, 15, mosaic_look),
    "banepa-px": Look("banepa-px", "banepa_pansharp_100cm.tif", 1.0, (1.0, 2.5), 30, 16, pansharp_look),
    "banepa-sx": Look("banepa-sx", "banepa_season_90cm.tif", 0.9, (-1.0, -2.0), 35, 17, seasonal_look),
    "banepa-wx": Look("banepa-wx", "banepa_wet_110cm.tif", 1.1, (1.5, -1.0), 30, 18, wet_look),
    "banepa-ax": Look("banepa-ax", "banepa_archive_80cm.tif", 0.8, (-2.0, -0.5), 35, 19, archive_look),
    "banepa-ox": Look("banepa-ox", "banepa_dusty_90cm.tif", 0.9, (0.5, 2.0), 40, 20, ortho_look),
    # banepa-wx's resolution and shift with no look at all: what the coarser map alone costs.
    "banepa-rx": Look("banepa-rx", "banepa_plain_110cm.tif", 1.1, (1.5, -1.0), 100, 0,
                      lambda rgb, rng, quality, valid: rgb),
}


def regions(work: Path) -> dict[str, Region]:
    """naip-xt as the ablation has it, and the Banepa regions of the gap studies."""

    def look(name: str, kind: str) -> Region:  # the orthophoto's views against a derived map
        # Region.inputs joins an absolute path to the shared data folder as that path.
        return replace(REGIONS["banepa-xp"], name=name, kind=kind,
                       satellite=(str(LOOKS[name].path(work)),), preset=dict(tile_px=128))

    return {
        "naip-xt": REGIONS["naip-xt"],
        "banepa-ux": look("banepa-ux", "cross-platform, unseen look: 13 cm UAV orthophoto against "
                                       "a 0.7 m satellite version no recipe was tuned on"),
        "banepa-hx": look("banepa-hx", "cross-platform, harsh unseen look: 13 cm UAV orthophoto "
                                       "against a hazy, desaturated 1.0 m satellite version, JPEG 20"),
        "banepa-mx": look("banepa-mx", "cross-platform, third unseen look: 13 cm UAV orthophoto "
                                       "against a 1.2 m mosaic of strips of other colours, flat "
                                       "and over-sharpened, JPEG 25"),
        "banepa-px": look("banepa-px", "cross-platform, fourth unseen look: 13 cm UAV orthophoto "
                                       "against a 1.0 m pan-sharpened product of other bands, its "
                                       "colour 4 m, under an illumination gradient, JPEG 30"),
        "banepa-sx": look("banepa-sx", "cross-platform and cross-season, fifth unseen look: 13 cm "
                                       "UAV orthophoto against a 0.9 m product of a dry season "
                                       "under scattered cloud, JPEG 35"),
        "banepa-wx": look("banepa-wx", "cross-platform and cross-season, sixth unseen look: 13 cm "
                                       "UAV orthophoto against a 1.1 m pushbroom product of the "
                                       "wet season under uneven valley haze, JPEG 30"),
        "banepa-ax": look("banepa-ax", "cross-platform and cross-time, seventh unseen look: 13 cm "
                                       "UAV orthophoto against a 0.8 m archive mosaic of "
                                       "vignetted film frames, faded and grainy, JPEG 35"),
        "banepa-ox": look("banepa-ox", "cross-platform and cross-season, eighth unseen look: 13 cm "
                                       "UAV orthophoto against a 0.9 m dusty product on a coarse "
                                       "terrain model, over-exposed and posterised, JPEG 40"),
        "banepa-rx": look("banepa-rx", "cross-platform, resolution only: 13 cm UAV orthophoto "
                                       "against itself area-averaged to 1.1 m and shifted as "
                                       "banepa-wx is, with no other change"),
        "banepa-ss": replace(REGIONS["banepa-xp"], name="banepa-ss",
                             kind="same source: views and tiles from the 13 cm orthophoto",
                             satellite=(REGIONS["banepa-xp"].ortho,), preset={}),
    }


def make_look_raster(work: Path, look: Look) -> Path:
    """A region's derived satellite raster: the orthophoto area-averaged to the look's GSD in
    UTM and shifted by ``geotiles degrade`` with every effect off, then the look on the whole
    image (empty areas stay 0, valid pixels at least 1)."""
    import rasterio

    from geotiles.degrade import DegradeSettings, degrade

    target = look.path(work)
    if target.is_file():
        return target
    plain = target.with_name(f"plain_{look.file}")
    if not plain.is_file():
        neutral = DegradeSettings(gsd_m=look.gsd_m, blur_sigma_px=0.0, saturation=1.0,
                                  white_balance=(1.0, 1.0, 1.0), gamma=1.0, black_level=0.0,
                                  white_level=1.0, noise_sigma=0.0, jpeg_quality=None,
                                  shift_m=look.shift_m)
        degrade(SHARED_DATA / REGIONS["banepa-xp"].ortho, plain, neutral, nodata=0.0)
    with rasterio.open(plain) as source:
        profile, pixels = source.profile, np.moveaxis(source.read(), 0, -1)
    valid = (pixels != 0).any(axis=2)
    out = look.look(pixels, np.random.default_rng(look.seed), look.jpeg, valid)
    out = np.maximum(out, 1)
    out[~valid] = 0
    with atomic_file(target) as temporary, rasterio.open(temporary, "w", **profile) as dst:
        dst.write(np.moveaxis(out, -1, 0))
    return target


def studies(work: Path) -> dict[str, list[Study]]:
    found = regions(work)
    full = (("8", "L_P + L_G", {"parts": ALL_PARTS}),)
    every = tuple(RECIPE_SETTINGS)
    ablation = {**ABLATION_BUDGET, **REGIONS["naip-xt"].budget}
    return {
        "naip": [Study("naip", found["naip-xt"], PIPELINE_BUDGET, full,
                       recipes=("today", "robust", "long64"))],
        "gap": [Study("gap", found["banepa-ux"], PIPELINE_BUDGET, full, recipes=every),
                Study("gap", found["banepa-ss"], PIPELINE_BUDGET, full, recipes=every)],
        # banepa-ss, gap's same-source reference, is gap2's and gap3's too.
        "gap2": [Study("gap2", found["banepa-hx"], PIPELINE_BUDGET, full, recipes=every)],
        "gap3": [Study("gap3", found["banepa-mx"], PIPELINE_BUDGET, full,
                       recipes=("today", "robust", "long64", "wide64"))],
        "gap4": [Study("gap4", found["banepa-px"], PIPELINE_BUDGET, full,
                       recipes=("long64", "wide64", "today", "wide64-ranges", "wide64-often",
                                "mixpv64"))],
        "gap5": [Study("gap5", found["banepa-sx"], PIPELINE_BUDGET, full,
                       recipes=("wide64", "colour64", "today", "mix64", "perview64", "mixpv64"))],
        "gap6": [Study("gap6", found["banepa-wx"], PIPELINE_BUDGET, full,
                       recipes=("wide64", "mix64", "today", "perview64", "mixpv64"))],
        "gap7": [Study("gap7", found["banepa-ax"], PIPELINE_BUDGET, full,
                       recipes=("perview64", "mixpv64", "wide64", "mix64", "today"))],
        "gap8": [Study("gap8", found["banepa-ox"], PIPELINE_BUDGET, full,
                       recipes=("mixpv64", "today"))],
        "ablation": [Study("ablation", found["naip-xt"], ablation,
                           (("1", "L_P", {"parts": ("P",)}), ("8", "L_P + L_G", {"parts": ALL_PARTS})),
                           recipes=("robust",))],
        # Which parts of the robust recipe earn their place: each taken out (or the
        # randomisation on both sides), paired by seed with robust run the same day.
        "parts": [Study("parts", found["banepa-ux"], PIPELINE_BUDGET, full, recipes=PARTS_RECIPES),
                  Study("parts", found["naip-xt"], ablation, full, recipes=PARTS_RECIPES),
                  # The coarse unseen map at the budget the pipeline gives it (long64's).
                  Study("parts", found["banepa-mx"],
                        {**PIPELINE_BUDGET, **{k: RECIPE_SETTINGS["long64"][k] for k in ("image_size", "epochs")}},
                        full, recipes=PARTS_RECIPES)],
        # At the ablation's budget: the pipeline's did not fit the CPU time left.
        # banepa-wx's resolution gap alone, at the budget the pipeline gives it (wide64).
        "floor": [Study("floor", found["banepa-rx"], PIPELINE_BUDGET, full, recipes=("wide64",))],
        "select": [Study("select", found["naip-xt"], {**ablation, "val_every": 1}, full,
                         recipes=("robust",), val_fraction=0.1)],
    }


def run_folder(work: Path, study: Study, recipe: str, row: str, seed: int) -> Path:
    # naip's today rows are where ablation.py --rows 8 --set epochs=12 --set image_size=128
    # of the baseline code puts them (runs/8), so a study begun that way is picked up.
    name = row if (recipe, study.name) in (("today", "naip"), ("today", "gap")) else \
        f"{study.name}-{recipe}-{row}"
    return work / study.region.name / "runs" / name / f"seed{seed}"


def prepared(work: Path, study: Study, progress: bool) -> Path:
    """The study's dataset; with a validation fraction, a copy of it re-split with 'val'."""
    from geotiles.split import split_dataset

    prep = work / study.region.name / "prep"
    state = prep / "pipeline.json"
    steps = set(json.loads(state.read_text())["done"]) if state.is_file() else set()
    if {"cut", "simulate", "neighbours", "split"} <= steps:
        # Prepared once (by this script or ablation.py, from whichever checkout): reused as it
        # is, wherever the shared data folder was reached from then.
        data = prep / "data"
    else:
        if study.region.name in LOOKS:
            make_look_raster(work, LOOKS[study.region.name])
        data = prepare_region(study.region, work, progress)
    if not study.val_fraction:
        return data
    target = work / study.region.name / f"prep-val{study.val_fraction:g}" / "data"
    if not (target / "index.gpkg").is_file():
        staging = target.with_name("data.partial")
        shutil.rmtree(staging, ignore_errors=True)
        shutil.copytree(data, staging)
        preset = json.loads((data.parent / "pipeline.json").read_text())["settings"]["preset"]
        split_dataset(staging, test_fraction=preset["test_fraction"], buffer_m=preset["buffer_m"],
                      seed=preset["seed"], overwrite=True, val_fraction=study.val_fraction)
        os.replace(staging, target)
    return target


def config_for(data: Path, study: Study, overrides: dict, seed: int, cache: Path):
    from g2cl.train.config import TrainConfig

    return TrainConfig(index=str(data), seed=seed, device="cpu", cache_dir=str(cache),
                       **{**study.budget, **overrides})


def run_today(code: Path, data: Path, out: Path, config) -> dict:
    """One run by the baseline code, in a subprocess (its TrainConfig has none of the new
    fields; the ones it has are passed as they are)."""
    from g2cl.train.config import TrainConfig

    fields = {k: v for k, v in _settings(config).items()
              if k in TrainConfig.__dataclass_fields__ and k not in NEW_FIELDS}
    program = (
        "import json, sys; from pathlib import Path\n"
        f"sys.path[:0] = [{str(code / 'benchmarks')!r}, {str(code / 'pipelines')!r}]\n"
        "from ablation import run_one\n"
        "from g2cl.train.config import TrainConfig\n"
        f"fields = json.loads({json.dumps(json.dumps(fields))})\n"
        "fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}\n"
        f"run_one(Path({str(data)!r}), Path({str(out)!r}), TrainConfig(**fields), False)\n")
    env = {**os.environ, "PYTHONPATH": str(code)}
    subprocess.run([sys.executable, "-c", program], env=env, check=True, cwd=code)
    return json.loads((out / "result.json").read_text())


# Fields issue 13 added to TrainConfig: the baseline code has none of them.
NEW_FIELDS = ("augment_shift", "augment_turn_deg", "augment_scale", "appearance",
              "appearance_strength", "appearance_probability", "photometric",
              "appearance_colour", "appearance_mix", "batch_norm")
# Each recipe's settings over the study's: "robust" is the issue-13 recipe as first measured
# (images fed as they are), "standardised" the same with each image standardised per channel
# inside the encoder (g2cl.model.encoder.standardise).
ROBUST = {"photometric": "none"}
# The robust recipe on 64 px images for 8 times the epochs (about twice the training time of
# 128 px for 12 on Banepa), the region pipeline's budget for a coarse map. Chosen on banepa-hx,
# seed 0 (see the module docstring).
LONG64 = {**ROBUST, "image_size": 64, "epochs": 96}
# long64 with the sensor-gap randomisation wider and more often: the ranges at 1.5 times their
# reach (gamma 0.63..1.53, JPEG 15..97, haze <= 0.38, ...) on 80 % of the tiles, not 50 %. Set
# on 2026-12-21 from what banepa-hx and banepa-mx go past (gamma 1.6, JPEG 20-25, haze 0.35) and
# from the parts study (the randomisation worth 15 points on banepa-mx); tested on banepa-px.
WIDER, OFTENER = {"appearance_strength": 1.5}, {"appearance_probability": 0.8}
WIDE64 = {**LONG64, **WIDER, **OFTENER}
RECIPE_SETTINGS = {"today": {}, "robust": ROBUST,
                   "standardised": {"photometric": "channel"},
                   "long64": LONG64, "wide64": WIDE64,
                   # wide64 with another sensor's bands and colour processing on half of the
                   # randomised tiles (appearance_colour 0.5: band cross-talk, hue turn,
                   # saturation; at strength 1.5 up to 9 %, 18 degrees and 0.55..1.45). Set on
                   # 2026-12-21 from what no recipe drew before (banepa-ux's, -hx's, -mx's
                   # cross-talk, banepa-hx's desaturation, banepa-px's hue turn and saturation);
                   # tested on banepa-sx.
                   "colour64": {**WIDE64, "appearance_colour": 0.5},
                   # wide64 with a second gap over part of half the randomised tiles
                   # (appearance_mix 0.5: in smooth patches, or where the ground has a colour).
                   # Set on 2026-12-21 from banepa-sx's, banepa-mx's and banepa-px's changes that
                   # vary across a tile (cloud, vegetation, strips, a gradient), which no recipe
                   # drew; tested on banepa-wx.
                   "mix64": {**WIDE64, "appearance_mix": 0.5},
                   # wide64 with each view normalised by its own batch-norm statistics (every
                   # weight shared). Set from no look (2026-12-22); tested on banepa-wx and
                   # banepa-sx.
                   "perview64": {**WIDE64, "batch_norm": "per-view"},
                   # Both: perview64 with mix64's second gap (2026-12-22; tested on banepa-ax).
                   "mixpv64": {**WIDE64, "appearance_mix": 0.5, "batch_norm": "per-view"},
                   # Which of wide64's two changes does the work (2026-12-21, evening; seed 0 on
                   # banepa-px, no setting chosen on it): the wider ranges alone, on half the
                   # tiles as long64 has it, and the 80 % alone, at long64's strength 1.
                   "wide64-ranges": {**LONG64, **WIDER}, "wide64-often": {**LONG64, **OFTENER},
                   # The parts study: the robust recipe with one part taken out or changed.
                   "no-appearance": {**ROBUST, "appearance": "off"},
                   "no-pose": {**ROBUST, "augment_shift": 0.0, "augment_turn_deg": 0.0,
                               "augment_scale": 0.0},
                   "both-sides": {**ROBUST, "appearance": "both"}}
PARTS_RECIPES = ("robust", "no-appearance", "no-pose", "both-sides")
# Runs recorded before the photometric setting fed their images as they were.
OLDER_DEFAULTS = {"photometric": "none", "appearance_colour": 0.0, "appearance_mix": 0.0,
                  "batch_norm": "shared"}


def finished(out: Path, config, recipe: str) -> dict | None:
    path = out / "result.json"
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    expected = _settings(config)
    stored = result["config"]
    # Where the data and cache lie is the run folder's region (work folders move); the rest
    # must match.
    keys = [k for k in expected if (recipe != "today" or k not in NEW_FIELDS)
            and k not in ("index", "cache_dir", "device")]
    same = all(stored.get(k, OLDER_DEFAULTS.get(k)) == expected[k] for k in keys)
    return result if same else None


def evaluate_best(out: Path, data: Path, config) -> dict:
    """best.pt (chosen on the val views) evaluated on the test views into out/eval-best."""
    from g2cl.deploy.engines import load_engine
    from g2cl.evaluation.evaluate import evaluate
    from g2cl.train.state import BEST
    from geotiles.index import read_index

    done = out / "eval-best" / "metrics.json"
    if done.is_file():
        return json.loads(done.read_text())
    return evaluate(load_engine(out / "train" / BEST, device="cpu"), read_index(data),
                    out / "eval-best", overwrite=True)


def run_study(study: Study, work: Path, seeds, code: Path | None, progress: bool,
              recipes=None, start_until: float | None = None) -> None:
    """Every (seed, recipe, row) of the study not yet finished; ``recipes`` keeps only those,
    and no run is started after the Unix time ``start_until`` (a time-boxed session)."""
    data = prepared(work, study, progress)
    cache = work / study.region.name / "cache"
    for seed in seeds:
        for recipe in study.recipes:
            if recipes is not None and recipe not in recipes:
                continue
            for row, _, overrides in study.rows:
                config = config_for(data, study, {**overrides, **RECIPE_SETTINGS[recipe]}, seed,
                                    cache)
                out = run_folder(work, study, recipe, row, seed)
                if finished(out, config, recipe) is not None:
                    continue
                if recipe == "today" and code is None:
                    print(f"[robust] {study.region.name} today row {row} seed {seed}: needs "
                          "--baseline-code", file=sys.stderr, flush=True)
                    continue
                if start_until is not None and time.time() >= start_until:
                    print(f"[robust] {study.region.name} {recipe} row {row} seed {seed}: not "
                          "started, past --start-until", file=sys.stderr, flush=True)
                    continue
                if not claim(out):
                    continue
                try:
                    if recipe == "today":
                        if out.exists():
                            shutil.rmtree(out)
                        result = run_today(code, data, out, config)
                    else:
                        result = run_one(data, out, config, progress)
                    if study.name == "select":
                        evaluate_best(out, data, config)
                finally:
                    release(out)
                m = result["metrics"]
                print(f"[robust] {study.name} {study.region.name} {recipe} row {row} seed {seed}: "
                      f"R@1 {m['recall@1']:.3f} (train {result['train_seconds']:.0f} s)",
                      file=sys.stderr, flush=True)
                write_table(work)


def collect(work: Path):
    import pandas as pd

    records = []
    for name, group in studies(work).items():
        for study in group:
            data_root = work / study.region.name / "prep" / "data"
            for recipe in study.recipes:
                for row, label, overrides in study.rows:
                    for seed_dir in sorted((run_folder(work, study, recipe, row, 0).parent).glob("seed*")):
                        if not seed_dir.is_dir():
                            continue
                        seed = int(seed_dir.name[4:])
                        data = data_root if not study.val_fraction else \
                            work / study.region.name / f"prep-val{study.val_fraction:g}" / "data"
                        config = config_for(data, study, {**overrides, **RECIPE_SETTINGS[recipe]},
                                            seed, work / study.region.name / "cache")
                        result = finished(seed_dir, config, recipe)
                        if result is None:
                            continue
                        base = {"study": name, "region": study.region.name, "recipe": recipe}
                        checkpoints = [("last", result["metrics"])]
                        best = seed_dir / "eval-best" / "metrics.json"
                        if best.is_file():
                            checkpoints.append(("best", json.loads(best.read_text())))
                        for checkpoint, metrics in checkpoints:
                            record = _record(Row(row, label), seed, metrics, result)
                            records.append({**base, "checkpoint": checkpoint, **record})
    return pd.DataFrame.from_records(records)


NOTES = """## What each recipe was tuned on, what it is tested on

- today: tuned on zanzibar-xp (benchmarks/ablation.py, PUSH_BUDGET's note) and banepa-xp's
  look; the region pipeline's defaults. Tested here on naip-xt's, banepa-ux's, banepa-hx's
  and banepa-ss's test views.
- robust: the augmentation ranges (TrainConfig.augment_*, geotiles.appearance.SensorGapRanges)
  and the satellite side were fixed before any run of this study and not changed after; no
  setting was chosen on naip-xt, banepa-ux, banepa-hx or banepa-ss.
- banepa-ux's look (robust.unseen_look: channel cross-talk, warm cast, S-curve, unsharp mask,
  luminance noise, JPEG 40, 0.7 m) has operations neither recipe draws. The raster measured
  here was made before the merge of geotiles degrade (regions.satellite_version with this look,
  commit 66108ab); the script now makes it on a neutral `geotiles degrade` of the same GSD and
  shift, the same look at the same mean level (102.8 vs 102.8 of 255) but not the same bytes
  (mean absolute difference 10.9 of 255, mostly the noise: its grid moved by 1-2 cm and grew by
  one row and column).
- banepa-hx's look (robust.harsh_look, the gap2 study: 1.0 m, shifted about two pixels,
  saturation 0.55, strong cross-talk, cool-green cast, haze 0.35, blur 1.2 px, colour noise
  6/255, JPEG 20) was fixed before any run of it and not changed after. It goes beyond the
  robust recipe's ranges (haze <= 0.25, gains 0.85..1.15, JPEG >= 30) and has operations
  neither recipe draws (cross-talk, desaturation). On it the goal (within 10 points of the
  same-source banepa-ss) is missed by far with either recipe (measured 2026-12-15, 3 seeds
  each); the robust recipe's gain over today's is real there but small against the gap.
- banepa-mx's look (robust.mosaic_look, the gap3 study: 1.2 m, strips of other colours,
  gamma 1.6, a warm-magenta cast, cross-talk, contrast 0.7, blur then over-sharpening, noise,
  JPEG 25) was fixed on 2026-12-20 before any run of it, and no setting of any recipe was
  chosen on it: it is the unseen gap of the long64 recipe, which was chosen on banepa-hx
  (seed 0; the runs are listed in the module docstring). banepa-hx is therefore not unseen
  for long64 (nor for standardised).
- banepa-px's look (robust.pansharp_look, the gap4 study: 1.0 m, an illumination gradient, a
  hue turned 20 degrees, saturation 1.4, gamma 0.8, colour at 4 m under sharp luminance,
  JPEG 30) and the wide64 recipe (long64 with the randomisation at strength 1.5 on 80 % of the
  satellite tiles) were fixed and committed together on 2026-12-21 (2e28411) before any run of
  either. wide64 was set from banepa-hx's and banepa-mx's looks and the parts study, so only
  banepa-px is unseen for it. The rule for adopting it (a paired gain of at least 2 points on
  the mean over seeds 0-2, no seed worse) was committed after banepa-px seed 0 and before seeds
  1 and 2 (8ddb10a); it held (+6.1, +7.2, +5.3), and wide64 is the region pipeline's budget
  for a coarse map since. Today's recipe on banepa-px falls 33.4 points below same-source, the
  size of the gap the issue described (38). wide64 on banepa-mx was run afterwards (3 seeds);
  banepa-hx was not rerun with it.
- banepa-sx's look (robust.seasonal_look, the gap5 study: 0.9 m, a dry season, a low sun,
  scattered cloud shadows and thin cloud, blur 0.7 px, colour noise 3/255, JPEG 35) and the
  colour64 recipe (wide64 with band cross-talk, a hue turn and saturation on half of the
  randomised tiles) were fixed and committed together on 2026-12-21 (783a37d), with the rule
  for adopting colour64 (a paired gain over wide64 of at least 2 points on the mean over seeds
  0-2, no seed worse), before any run of either. colour64's colour changes were set from what
  the earlier looks had and no recipe drew (cross-talk, desaturation, banepa-px's hue turn and
  saturation), so those looks are not unseen for it; banepa-sx is unseen for wide64 and for
  colour64. Measured (3 seeds): colour64 over wide64 +1.5, +4.7, -1.8 (mean +1.5 ± 3.3): the
  rule is not met (under 2 on the mean, seed 2 worse), so the pipeline keeps wide64 and
  appearance_colour stays 0 by default. banepa-sx is a harsher gap than the issue's: today's
  recipe falls 52.4 ± 4.1 points below same-source there (38 in the issue), wide64 33.0 ± 0.7.
- banepa-wx's look (robust.wet_look, the gap6 study: 1.1 m, the wet season's lush vegetation,
  valley haze from 0.08 to 0.40 in 250 m cells, gains 0.93 : 1.00 : 1.10, gamma 0.9, a
  pushbroom's smear of 1.3 px along x and 0.4 px along y, luminance noise 3/255, JPEG 30) and
  the mix64 recipe (wide64 with a second gap over part of half the randomised tiles) were fixed
  and committed together on 2026-12-21, with the rule for adopting mix64 (a paired gain over
  wide64 of at least 2 points on the mean over seeds 0-2, no seed worse), before any run of
  either. mix64 was set from banepa-sx's, banepa-mx's and banepa-px's changes across a tile, so
  those are not unseen for it; banepa-wx is unseen for wide64 and mix64. Measured (3 seeds):
  mix64 over wide64 -1.8, +6.6, +14.9 (mean +6.6 ± 8.4). The mean passes the rule's 2 points but
  seed 0 is worse, so the rule is not met: the pipeline keeps wide64 and appearance_mix stays 0
  by default. wide64's seeds spread widely here (77.0, 77.0, 67.9); mix64's less (75.2, 83.6,
  82.8). On banepa-sx, a look mix64 was set from (so a check, not a test), it gave +7.3, +13.1
  and +13.2 over wide64 (71.8 ± 3.2 against 60.6 ± 1.0). banepa-wx is a harsher gap than the
  issue's: today's recipe falls 59.0 ± 6.0 points
  below same-source, wide64 19.6 ± 5.3. The floor study's banepa-rx (banepa-wx's resolution and
  shift, no look) is 1.5 ± 0.8 below with wide64: nearly all of banepa-wx's distance is its look.
- perview64 (wide64 with each view normalised by its own batch-norm statistics; no setting, set
  from no look) was committed with its rule on 2026-12-22 before any run: a paired gain over
  wide64 of at least 2 points on the mean over seeds 0-2 on each of banepa-wx and banepa-sx, at
  most one of the six seeds worse. Every seed gained (banepa-wx +5.8, +2.6, +12.8; banepa-sx
  +7.7, +4.4, +5.1), so the coarse-map budget took it.
- banepa-ax's look (robust.archive_look, the gap7 study: 0.8 m, an archive mosaic of vignetted
  film frames with their own exposure and colour temperature, faded, contrast 1.25, clumped
  grain, JPEG 35) and mixpv64 (perview64 with appearance_mix 0.5) were committed together with
  the rule (a paired gain over the pick of at least 2 points on the mean over seeds 0-2, no seed
  worse) before any run on banepa-ax; banepa-ax is unseen for every recipe. mixpv64 over
  perview64: +4.8, +4.5, +6.3, so the coarse-map budget took appearance_mix 0.5. mixpv64 is
  5.1 ± 0.6 below same-source there, today's recipe 29.1 ± 0.7.
- banepa-ox's look (robust.ortho_look, the gap8 study: 0.9 m, the ground displaced by a smooth
  random field of 1.5 m standard deviation as a coarse terrain model gives, pre-monsoon dust
  and haze, over-exposure with clipping, lifted blacks, 32 levels per channel, JPEG 40) was
  committed with its rule (240486b) after every recipe and the pipeline's coarse-map budget were
  set, and before any run on it; it is unseen by every recipe and nothing is chosen on it. The
  rule: issue 13's goal is met on an unseen look if mixpv64 (the coarse-map budget) is within 10
  points of banepa-ss on the mean over seeds 0-2, paired. It is: 6.7 ± 1.4 below (86.9 ± 1.0);
  today's recipe 24.5 ± 2.5 below (65.6 ± 2.0).
- parts (2026-12-21): the variants (no-appearance, no-pose, both-sides) and the two regions
  were fixed before the first run; nothing was chosen on them and no default changed after.
  banepa-ux was prepared again in a new work folder by the same steps, so its robust row here is
  a new run of the same recipe (88.0 ± 2.6 against the gap study's 87.9 ± 1.6). Only the two
  milder gaps were run with 3 seeds; banepa-mx, added after them, has seed 0 only (its runs
  took 12 minutes each), so its differences are single runs, not paired means.
- Work folders: the rows of the first one (benchmarks/_work/robust, since deleted) are kept
  from robust.csv; the later runs come from benchmarks/_work/robust2. banepa-ss was prepared
  again there by the same steps (the same 280 queries and 1,026 tiles).
- Each (region, seed) pair of recipes trains on the same data and split; today's runs are made
  by commit 3b46ea3's own code, the robust runs by this branch (before and after the merge of
  main the training code is the same; the later change that an index without 'val' is not
  validated leaves these runs alike, as they never validate: val_every 0)."""


def _paired(pivot, first: str, second: str, label: str) -> list[str]:
    """One line: the seed-paired difference first - second of a seed x column table, or none
    when no seed has both."""
    if not {first, second} <= set(pivot.columns):
        return []
    both = pivot[[first, second]].dropna()
    if not len(both):
        return []
    return [f"- {label}: {_mean_sd(both[first] - both[second])} ({len(both)} seed(s))"]


def _mean_sd(values) -> str:
    values = np.asarray(values, np.float64) * 100
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{values.mean():.1f} ± {values.std(ddof=1):.1f}"


KEY = ["study", "region", "recipe", "checkpoint", "row", "seed"]


def merged(published: Path, new):
    """The rows of the published CSV with the work folder's runs: work folders come and go
    (the first one is gone), the published rows stay. A run of the same key (study, region,
    recipe, checkpoint, row, seed) in the work folder replaces the published row."""
    import pandas as pd

    if not published.is_file():
        return new
    old = pd.read_csv(published, dtype={"row": str})
    frame = pd.concat([old, new], ignore_index=True).drop_duplicates(KEY, keep="last")
    order = {name: rank for rank, name in enumerate(STUDY_ORDER)}
    # Stable: the published order, then new rows, grouped by study as the catalogue lists them.
    return frame.sort_values("study", key=lambda c: c.map(order).fillna(len(order)),
                             kind="stable").reset_index(drop=True)


STUDY_ORDER = ("naip", "gap", "gap2", "gap3", "gap4", "gap5", "gap6", "gap7", "gap8", "floor",
               "ablation", "parts",
               "select")


# The recipe the region pipeline's budget rule gives each region (g2cl.pipeline.fitting:
# mixpv64 since the afternoon of 2026-12-22, perview64 that morning, wide64 before, long64 until
# 2026-12-21, where the map reaches the encoder at least 1.5 times coarser than the views). Where
# the newer picks were not run (on banepa-hx, -mx and -rx) the earlier pick's rows stand, under
# their own name. The gaps, from resolution_gap on these rasters: banepa-hx and banepa-px 2.06,
# banepa-mx 2.48, banepa-wx 2.27, banepa-sx and banepa-ox 1.86, banepa-ax 1.65, banepa-ux 1.45,
# banepa-ss and naip-xt 1.00.
PIPELINE_PICKS = {"banepa-hx": "wide64", "banepa-mx": "wide64", "banepa-px": "mixpv64",
                  "banepa-sx": "mixpv64", "banepa-wx": "mixpv64", "banepa-rx": "wide64",
                  "banepa-ax": "mixpv64", "banepa-ox": "mixpv64",
                  "banepa-ux": "robust", "banepa-ss": "robust", "naip-xt": "robust"}


def write_table(work: Path, results: Path = RESULTS) -> Path:
    frame = merged(results / "robust.csv", collect(work))
    if frame.empty:  # a wrong --work must not publish an empty table
        raise InputError(work, "holds no finished run to tabulate, and nothing is published")
    lines = ["# Robustness (issue 13): today's recipe against the robust one", "",
             "Command: `python benchmarks/robust.py --baseline-code DIR` (DIR: a checkout of "
             f"{BASELINE_COMMIT}). See the script's docstring for what each recipe was tuned on.",
             "", "- **today**: commit 3b46ea3 as pushed (flips drawn per side, tiles drawn "
             "uniformly, colour jitter only).",
             "- **robust**: this branch's defaults (mirror and quarter turns per pair, each side "
             "its own small shift/turn/scale, epoch-first tile draws, sensor-gap randomisation "
             "of the satellite side), images fed as they are, 128 px for 12 epochs.",
             "- **standardised**: robust, each image standardised per channel inside the encoder "
             "(photometric = channel).",
             "- **long64**: robust on 64 px images for 96 epochs: the region pipeline's budget "
             "since 2026-12-20 where the map reaches the encoder at least 1.5 times coarser than "
             "the views (g2cl.pipeline.fitting) until 2026-12-21; elsewhere it keeps robust's.",
             "- **wide64**: long64 with the sensor-gap randomisation at 1.5 times its reach on 80 % "
             "of the satellite tiles (50 % at strength 1 before): the coarse-map budget since "
             "2026-12-21.",
             "- **colour64**: wide64 with another sensor's bands and colour processing (band "
             "cross-talk, a hue turn, saturation) on half of the randomised tiles "
             "(appearance_colour 0.5).",
             "- **mix64**: wide64 with a second sensor gap over part of half the randomised tiles, "
             "in smooth patches or where the ground has a colour (appearance_mix 0.5).",
             "- **perview64**: wide64 with each view normalised by its own batch-norm statistics, "
             "in training and after it; every weight shared (batch_norm per-view).", "",
             "Every run: MobileNetV2, ImageNet weights, CPU, 2 cores shared with other jobs "
             "(seconds are slowed by them; results are not). Mean ± sample standard deviation "
             "over seeds; Δ is paired by seed.", ""]
    lines += ["| study | region | recipe | row | checkpoint | seeds | R@1 % | SDM@1 % | "
              "R@5 % | median error m | train s (median) |", "|" + "---|" * 11]
    keys = ["study", "region", "recipe", "row", "checkpoint"]
    for key, part in frame.groupby(keys, sort=False):
        lines.append("| " + " | ".join(map(str, key)) + f" | {len(part)} | "
                     f"{_mean_sd(part['recall@1'])} | {_mean_sd(part['sdm@1'])} | "
                     f"{_mean_sd(part['recall@5'])} | {part['median_error_m'].mean():.1f} | "
                     f"{part['train_seconds'].median():.0f} |")
    lines += ["", "Paired differences of R@1 (points):", ""]
    last = frame[frame["checkpoint"] == "last"]
    for (study, region), here in last[last["row"] == "8"].groupby(["study", "region"], sort=False):
        pivot = here.pivot_table(index="seed", columns="recipe", values="recall@1")
        lines += _paired(pivot, "robust", "today", f"{study}, {region}, robust − today")
        lines += _paired(pivot, "long64", "robust", f"{study}, {region}, long64 − robust")
        lines += _paired(pivot, "standardised", "robust", f"{study}, {region}, standardised − robust")
        lines += _paired(pivot, "wide64", "long64", f"{study}, {region}, wide64 − long64")
        lines += _paired(pivot, "colour64", "wide64", f"{study}, {region}, colour64 − wide64")
        lines += _paired(pivot, "mix64", "wide64", f"{study}, {region}, mix64 − wide64")
        lines += _paired(pivot, "perview64", "wide64", f"{study}, {region}, perview64 − wide64")
        lines += _paired(pivot, "mixpv64", "perview64", f"{study}, {region}, mixpv64 − perview64")
        lines += _paired(pivot, "mixpv64", "wide64", f"{study}, {region}, mixpv64 − wide64")
        lines += _paired(pivot, "mixpv64", "today", f"{study}, {region}, mixpv64 − today")
        for half in ("wide64-ranges", "wide64-often"):
            lines += _paired(pivot, half, "long64", f"{study}, {region}, {half} − long64")
        lines += _paired(pivot, "wide64", "today", f"{study}, {region}, wide64 − today")
        lines += _paired(pivot, "long64", "today", f"{study}, {region}, long64 − today")
        for variant in PARTS_RECIPES[1:]:
            lines += _paired(pivot, variant, "robust", f"{study}, {region}, {variant} − robust")
    ablation = last[last["study"] == "ablation"].pivot_table(index="seed", columns="row",
                                                              values="recall@1")
    lines += _paired(ablation, "8", "1", "ablation (robust recipe, naip-xt), row 8 − row 1")
    select = frame[frame["study"] == "select"].pivot_table(index="seed", columns="checkpoint",
                                                          values="recall@1")
    lines += _paired(select, "best", "last", "select (naip-xt with val blocks), best.pt by val − last.pt")
    lines += ["", "Same-source result minus the unseen gap's, R@1 points, paired by seed (the "
              "goal: within 10):", ""]
    banepa = last[last["study"].isin(["gap", "gap2", "gap3", "gap4", "gap5", "gap6", "gap7",
                                       "gap8", "floor"])
                  & (last["row"] == "8")]
    for recipe, here in banepa.groupby("recipe", sort=False):
        pivot = here.pivot_table(index="seed", columns="region", values="recall@1")
        for unseen in LOOKS:
            lines += _paired(pivot, "banepa-ss", unseen, f"{recipe}: banepa-ss − {unseen}")
    picked = banepa[[PIPELINE_PICKS.get(region) == recipe
                     for region, recipe in zip(banepa["region"], banepa["recipe"])]]
    pivot = picked.pivot_table(index="seed", columns="region", values="recall@1")
    for unseen in LOOKS:
        lines += _paired(pivot, "banepa-ss", unseen,
                         f"the region pipeline's pick ({PIPELINE_PICKS['banepa-ss']} / "
                         f"{PIPELINE_PICKS[unseen]}): banepa-ss − {unseen}")
    lines += ["", NOTES, ""]
    results.mkdir(parents=True, exist_ok=True)
    target = results / "robust.md"
    write_text_atomic(target, "\n".join(lines))
    with atomic_file(results / "robust.csv") as temporary:
        frame.to_csv(temporary, index=False)
    return target


def _clock_time(clock: str, now: float | None = None) -> float:
    """The Unix time of HH:MM UTC nearest to ``now`` (within 12 hours either way): 00:20 asked
    at 23:30 is the coming midnight's, not the past one's; 23:00 asked at 23:30 is past."""
    from datetime import datetime, timedelta

    hours, minutes = (int(part) for part in clock.split(":"))
    moment = datetime.fromtimestamp(time.time() if now is None else now, UTC)
    at = moment.replace(hour=hours, minute=minutes, second=0, microsecond=0)
    if at - moment > timedelta(hours=12):
        at -= timedelta(days=1)
    elif moment - at >= timedelta(hours=12):
        at += timedelta(days=1)
    return at.timestamp()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--studies", default="naip,gap,gap2,ablation,select")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--regions", help="only these regions of the studies (comma-separated)")
    parser.add_argument("--recipes", help="only these recipes (comma-separated: today, robust)")
    parser.add_argument("--start-until", metavar="HH:MM",
                        help="start no run after this time of day (UTC); runs begun go on")
    parser.add_argument("--baseline-code", help=f"a checkout of {BASELINE_COMMIT} for 'today'")
    parser.add_argument("--work", default=str(DEFAULT_WORK))
    parser.add_argument("--table-only", action="store_true")
    parser.add_argument("-q", "--quiet", action="store_true")
    args = parser.parse_args(argv)
    work = Path(args.work).resolve()
    code = Path(args.baseline_code).resolve() if args.baseline_code else None
    progress = not args.quiet and sys.stderr.isatty()
    recipes = args.recipes.split(",") if args.recipes else None
    start_until = _clock_time(args.start_until) if args.start_until else None
    catalogue = studies(work)
    if not args.table_only:
        for name in args.studies.split(","):
            for study in catalogue[name]:
                if args.regions and study.region.name not in args.regions.split(","):
                    continue
                run_study(study, work, [int(s) for s in args.seeds.split(",")], code, progress,
                          recipes, start_until)
    print(write_table(work))
    return 0


if __name__ == "__main__":
    from g2cl.pipeline.cli import exit_cleanly

    exit_cleanly(main)
