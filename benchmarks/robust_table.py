"""The robustness study's table (benchmarks/results/robust.md and .csv): every finished run,
the published rows kept, the seed-paired differences, and what each recipe was tuned on."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geotiles.errors import InputError
from geotiles.outputs import atomic_file, write_text_atomic

from .regions import LOOKS
from .studies import BASELINE_COMMIT, PARTS_RECIPES, collect

RESULTS = Path(__file__).resolve().parent / "results"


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
             "Command: `python -m benchmarks.robust --baseline-code DIR` (DIR: a checkout of "
             f"{BASELINE_COMMIT}). See benchmarks/results/robust_notes.md for what each recipe was "
             "tuned on.",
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


NOTES = """## What each recipe was tuned on, what it is tested on

- today: tuned on zanzibar-xp (benchmarks/ablation.py, PUSH_BUDGET's note) and banepa-xp's
  look; the region pipeline's defaults. Tested here on naip-xt's, banepa-ux's, banepa-hx's
  and banepa-ss's test views.
- robust: the augmentation ranges (TrainConfig.augment_*, geotiles.appearance.SensorGapRanges)
  and the satellite side were fixed before any run of this study and not changed after; no
  setting was chosen on naip-xt, banepa-ux, banepa-hx or banepa-ss.
- banepa-ux's look (looks.unseen_look: channel cross-talk, warm cast, S-curve, unsharp mask,
  luminance noise, JPEG 40, 0.7 m) has operations neither recipe draws. The raster measured
  here was made before the merge of geotiles degrade (regions.satellite_version with this look,
  commit 66108ab); the script now makes it on a neutral `geotiles degrade` of the same GSD and
  shift, the same look at the same mean level (102.8 vs 102.8 of 255) but not the same bytes
  (mean absolute difference 10.9 of 255, mostly the noise: its grid moved by 1-2 cm and grew by
  one row and column).
- banepa-hx's look (looks.harsh_look, the gap2 study: 1.0 m, shifted about two pixels,
  saturation 0.55, strong cross-talk, cool-green cast, haze 0.35, blur 1.2 px, colour noise
  6/255, JPEG 20) was fixed before any run of it and not changed after. It goes beyond the
  robust recipe's ranges (haze <= 0.25, gains 0.85..1.15, JPEG >= 30) and has operations
  neither recipe draws (cross-talk, desaturation). On it the goal (within 10 points of the
  same-source banepa-ss) is missed by far with either recipe (measured 2026-12-15, 3 seeds
  each); the robust recipe's gain over today's is real there but small against the gap.
- banepa-mx's look (looks.mosaic_look, the gap3 study: 1.2 m, strips of other colours,
  gamma 1.6, a warm-magenta cast, cross-talk, contrast 0.7, blur then over-sharpening, noise,
  JPEG 25) was fixed on 2026-12-20 before any run of it, and no setting of any recipe was
  chosen on it: it is the unseen gap of the long64 recipe, which was chosen on banepa-hx
  (seed 0; the runs are listed in results/robust_notes.md). banepa-hx is therefore not unseen
  for long64 (nor for standardised).
- banepa-px's look (looks.pansharp_look, the gap4 study: 1.0 m, an illumination gradient, a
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
- banepa-sx's look (looks.seasonal_look, the gap5 study: 0.9 m, a dry season, a low sun,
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
- banepa-wx's look (looks.wet_look, the gap6 study: 1.1 m, the wet season's lush vegetation,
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
- banepa-ax's look (looks.archive_look, the gap7 study: 0.8 m, an archive mosaic of vignetted
  film frames with their own exposure and colour temperature, faded, contrast 1.25, clumped
  grain, JPEG 35) and mixpv64 (perview64 with appearance_mix 0.5) were committed together with
  the rule (a paired gain over the pick of at least 2 points on the mean over seeds 0-2, no seed
  worse) before any run on banepa-ax; banepa-ax is unseen for every recipe. mixpv64 over
  perview64: +4.8, +4.5, +6.3, so the coarse-map budget took appearance_mix 0.5. mixpv64 is
  5.1 ± 0.6 below same-source there, today's recipe 29.1 ± 0.7.
- banepa-ox's look (looks.ortho_look, the gap8 study: 0.9 m, the ground displaced by a smooth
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
