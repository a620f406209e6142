"""The base model's recipe: which development regions it is trained on, and how.

Shared by ``benchmarks/train_base.py`` (the shipped model: every development region) and
``benchmarks/zeroshot.py`` (leave-one-region-out: the same recipe without the region it is
measured on). Each region's dataset is the benchmarks' own (``benchmarks/regions.py``,
made by :func:`benchmarks.ablation.prepare_region`); the regions are merged into one index by
``geotiles merge``, so that each keeps its neighbour sets and the geographic loss never crosses
regions.

The recipe was fixed before any zero-shot figure was measured and not tuned on them: the
ablation's row 8 (L_P + L_GS + L_GU + L_GC, alpha 3, the sensor-gap randomisation on the
satellite side) at its budget (batch 64, lr 3e-4, 96 px), with twice its epochs, since the
merged data has about four times the locations of one region. It is therefore not chosen on
the held-out figures it reports; no other recipe was tried.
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
BASE_BUDGET = {**ABLATION_BUDGET, "epochs": 12}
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
