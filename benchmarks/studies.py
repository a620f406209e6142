"""The robustness study's machinery (benchmarks/robust.py): the recipes, the studies (a region,
a budget, rows and recipes each), their runs (claimed by one worker at a time, today's recipe by
the baseline code in a subprocess) and the finished runs collected for the table.

What each recipe and look was set on, and the rules for adopting them, are the study's record:
``benchmarks/results/robust_notes.md``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .ablation import ABLATION_BUDGET, Row, _record, _settings, claim, prepare_region, release, run_one
from .regions import REGIONS, Region

HERE = Path(__file__).resolve().parent
# The first work folder (benchmarks/_work/robust) is gone; its runs live on as the published
# rows of results/robust.csv, which the table keeps.
DEFAULT_WORK = HERE / "_work" / "robust2"
BASELINE_COMMIT = "3b46ea3"
# The region pipeline's default training budget (pipelines/train_region.py Preset).
PIPELINE_BUDGET = dict(epochs=12, batch_size=64, image_size=128, lr=3e-4, warmup_epochs=1.0,
                       val_every=0)
ALL_PARTS = ("P", "GS", "GU", "GC")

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
# seed 0 (see results/robust_notes.md).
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


@dataclass(frozen=True)
class Study:
    name: str
    region: Region
    budget: dict
    rows: tuple[tuple[str, str, dict], ...]  # (row, label, TrainConfig overrides)
    recipes: tuple[str, ...] = ("today", "robust")
    val_fraction: float = 0.0


# The row every study but "ablation" trains (L_P + L_G); naip-xt at the ablation's budget.
FULL = (("8", "L_P + L_G", {"parts": ALL_PARTS}),)
EVERY = tuple(RECIPE_SETTINGS)
NAIP_ABLATION_BUDGET = {**ABLATION_BUDGET, **REGIONS["naip-xt"].budget}
# The studies by name, each a list of (region, budget, rows, recipes).
STUDIES = {
    "naip": [Study("naip", REGIONS["naip-xt"], PIPELINE_BUDGET, FULL,
                   recipes=("today", "robust", "long64"))],
    "gap": [Study("gap", REGIONS["banepa-ux"], PIPELINE_BUDGET, FULL, recipes=EVERY),
            Study("gap", REGIONS["banepa-ss"], PIPELINE_BUDGET, FULL, recipes=EVERY)],
    # banepa-ss, gap's same-source reference, is gap2's and gap3's too.
    "gap2": [Study("gap2", REGIONS["banepa-hx"], PIPELINE_BUDGET, FULL, recipes=EVERY)],
    "gap3": [Study("gap3", REGIONS["banepa-mx"], PIPELINE_BUDGET, FULL,
                   recipes=("today", "robust", "long64", "wide64"))],
    "gap4": [Study("gap4", REGIONS["banepa-px"], PIPELINE_BUDGET, FULL,
                   recipes=("long64", "wide64", "today", "wide64-ranges", "wide64-often",
                            "mixpv64"))],
    "gap5": [Study("gap5", REGIONS["banepa-sx"], PIPELINE_BUDGET, FULL,
                   recipes=("wide64", "colour64", "today", "mix64", "perview64", "mixpv64"))],
    "gap6": [Study("gap6", REGIONS["banepa-wx"], PIPELINE_BUDGET, FULL,
                   recipes=("wide64", "mix64", "today", "perview64", "mixpv64"))],
    "gap7": [Study("gap7", REGIONS["banepa-ax"], PIPELINE_BUDGET, FULL,
                   recipes=("perview64", "mixpv64", "wide64", "mix64", "today"))],
    "gap8": [Study("gap8", REGIONS["banepa-ox"], PIPELINE_BUDGET, FULL,
                   recipes=("mixpv64", "today"))],
    "ablation": [Study("ablation", REGIONS["naip-xt"], NAIP_ABLATION_BUDGET,
                       (("1", "L_P", {"parts": ("P",)}), ("8", "L_P + L_G", {"parts": ALL_PARTS})),
                       recipes=("robust",))],
    # Which parts of the robust recipe earn their place: each taken out (or the
    # randomisation on both sides), paired by seed with robust run the same day.
    "parts": [Study("parts", REGIONS["banepa-ux"], PIPELINE_BUDGET, FULL, recipes=PARTS_RECIPES),
              Study("parts", REGIONS["naip-xt"], NAIP_ABLATION_BUDGET, FULL, recipes=PARTS_RECIPES),
              # The coarse unseen map at the budget the pipeline gives it (long64's).
              Study("parts", REGIONS["banepa-mx"],
                    {**PIPELINE_BUDGET, **{k: RECIPE_SETTINGS["long64"][k] for k in ("image_size", "epochs")}},
                    FULL, recipes=PARTS_RECIPES)],
    # At the ablation's budget: the pipeline's did not fit the CPU time left.
    # banepa-wx's resolution gap alone, at the budget the pipeline gives it (wide64).
    "floor": [Study("floor", REGIONS["banepa-rx"], PIPELINE_BUDGET, FULL, recipes=("wide64",))],
    "select": [Study("select", REGIONS["naip-xt"], {**NAIP_ABLATION_BUDGET, "val_every": 1}, FULL,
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
    else:  # a look region's satellite raster is made on the way (Region.inputs)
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
    fields; the ones it has are passed as they are). The baseline's scripts import each other
    by bare name, so its benchmarks and pipelines folders lead the child's PYTHONPATH."""
    from g2cl.train.config import TrainConfig

    fields = {k: v for k, v in _settings(config).items()
              if k in TrainConfig.__dataclass_fields__ and k not in NEW_FIELDS}
    program = (
        "import json; from pathlib import Path\n"
        "from ablation import run_one\n"
        "from g2cl.train.config import TrainConfig\n"
        f"fields = json.loads({json.dumps(json.dumps(fields))})\n"
        "fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}\n"
        f"run_one(Path({str(data)!r}), Path({str(out)!r}), TrainConfig(**fields), False)\n")
    path = os.pathsep.join(str(folder) for folder in (code / "benchmarks", code / "pipelines", code))
    subprocess.run([sys.executable, "-c", program], env={**os.environ, "PYTHONPATH": path},
                   check=True, cwd=code)
    return json.loads((out / "result.json").read_text())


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
              recipes=None, start_until: float | None = None,
              after_each: Callable[[], object] | None = None) -> None:
    """Every (seed, recipe, row) of the study not yet finished; ``recipes`` keeps only those,
    and no run is started after the Unix time ``start_until`` (a time-boxed session).
    ``after_each`` is called after every finished run (the command rewrites its table)."""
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
                if after_each is not None:
                    after_each()


def collect(work: Path):
    """One record per finished (study, region, recipe, row, seed, checkpoint) in ``work``."""
    import pandas as pd

    records = []
    for name, group in STUDIES.items():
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

