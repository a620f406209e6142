"""The base model's recipe: which development regions it is trained on, and how.

Shared by ``benchmarks/train_base.py`` (the shipped model: every development region) and
``benchmarks/zeroshot.py`` (leave-one-region-out: the same recipe without the region it is
measured on). Each region's dataset is the benchmarks' own (``benchmarks/regions.py``,
made by :func:`benchmarks.ablation.prepare_region`); the regions are merged into one index by
``geotiles merge``, so that each keeps its neighbour sets and the geographic loss never crosses
regions.

The recipe: the ablation's row 8 (L_P + L_GS + L_GU + L_GC, alpha 3) at its budget (batch 64,
lr 3e-4, 96 px) for 24 epochs, with the sensor-gap randomisation on both sides at 1.5 times its
reach on 80 % of the images, half of those with a second gap over part of the image and half
with another sensor's colour (``BASE_APPEARANCE``). Chosen on one leave-one-region-out
validation, naip-xt left out (the one development region whose map is real imagery of other
years), among seven variants, each trained once (seed 0) on the other four regions:

- row 8 for 12 epochs, the randomisation as the ablation has it (satellite side, strength 1,
  half the tiles): R@1 41.9 (the recipe shipped before, fixed before any zero-shot figure);
- the randomisation at 1.5 on 80 %: with a second gap on half of those 49.5, with colour too
  49.9, on both sides 49.7, on both sides with colour 50.5; with per-view batch norm 27.4;
- on both sides with colour, 24 epochs: 58.9, kept.

The first and the last are ``benchmarks.zeroshot``'s naip-xt row under each recipe; the five
between came from a one-off script (this recipe's machinery, other settings), not kept. The
other regions' zero-shot figures were measured once, after the choice; the held-out regions
are not used here.
"""

from __future__ import annotations

import json
from pathlib import Path

from .ablation import ABLATION_BUDGET, ROW_BY_NAME, prepare_region, run_config, run_one
from .regions import REGIONS
from .tracking import WORK

# Every development region the base model learns from: two cross-platform looks of OAM
# orthophotos, NAIP across years, and the two MassGIS aerials (8- and 16-bit samples).
DEVELOPMENT = ("banepa-xp", "naip-xt", "zanzibar-xp", "massgis-xp", "massgis16-xp")
BASE_ROW = ROW_BY_NAME["8"]
# The randomisation of the pipeline's coarse-map budget (g2cl.pipeline.fitting), on both sides
# and with another sensor's colour on half the randomised images.
BASE_APPEARANCE = dict(appearance="both", appearance_strength=1.5, appearance_probability=0.8,
                       appearance_mix=0.5, appearance_colour=0.5)
BASE_BUDGET = {**ABLATION_BUDGET, "epochs": 24, **BASE_APPEARANCE}
BASE_WORK = WORK / "base"


def region_datasets(names: tuple[str, ...], progress: bool = False) -> dict[str, Path]:
    """Each region's dataset, made where missing (the tracking benchmarks' folders)."""
    return {name: prepare_region(REGIONS[name], WORK, progress) for name in names}


def merged_dataset(names: tuple[str, ...], out: Path, progress: bool = False) -> Path:
    """The regions ``names`` merged into one index in ``out`` (kept where it merged the same)."""
    from geotiles.index import read_index_meta
    from geotiles.merge import REGIONS as REGIONS_KEY
    from geotiles.merge import merge_indexes

    datasets = region_datasets(names, progress)
    if (out / "index.gpkg").is_file():
        facts = read_index_meta(out).get(REGIONS_KEY, [])
        if [(f["name"], f["source"]) for f in facts] == [(n, str(datasets[n])) for n in names]:
            return out
    merge_indexes([datasets[n] for n in names], out, names=list(names), overwrite=True)
    return out


def base_run(names: tuple[str, ...], out: Path, seed: int, device: str,
             progress: bool = False) -> dict:
    """Train the base recipe on the merged ``names`` into ``out`` (kept when finished alike):
    run_one's result (config, train_seconds, metrics on the merged test views) and the
    checkpoint's path."""
    data = merged_dataset(names, out / "data", progress)
    config = run_config(data, BASE_ROW, seed, BASE_BUDGET, out / "cache", device)
    result = run_one(data, out / f"seed{seed}", config, progress)
    return {**result, "checkpoint": str(out / f"seed{seed}" / "train" / "last.pt"),
            "regions": list(names)}


def describe(result: dict) -> str:
    return json.dumps({k: result[k] for k in ("regions", "train_seconds", "checkpoint")})
