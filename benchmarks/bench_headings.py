"""Retrieval with a compass that may lie (issue 36): Recall@1 and cost under each heading prior,
for the north-up row-8 model and for the heading-doubt recipe trained for ``--heading unknown``.

    python -m benchmarks.bench_headings [--region banepa-xp]

- The models: the region's row-8 model (``benchmarks/tracking.region_model``, views trained
  within 5 deg of north-up); the same recipe with every UAV view turned by up to +-45 deg
  (``heading_doubt_deg``: the error of the nearest of ``--heading unknown``'s four bearings)
  and a longer schedule (:data:`DOUBT`), each view turned from the ground around it (and, to
  show what that is worth, :data:`REFLECTED`, turned with reflected borders); and the
  north-up recipe at that schedule (:data:`LONG`), to tell the schedule's share from the
  turns'. All trained here and cached under ``benchmarks/_work/track/REGION``.
- Each model embeds the map once; then the views of the buffer split (the recipe was chosen
  on these: never trained on, not the test split) and of the test split are localised under
  four priors: the true heading (k = 1), the true heading and its flip (k = 2),
  ``--heading unknown`` at k = 4 and k = 8. Recall@1 and milliseconds per view (decoding,
  turning, embedding, search; the median of 5 rounds of all four, after a warm-up), all in
  one run; the same cost on 18 real 4000 x 3000 photos (Brighton's), whose decoding weighs
  more.
- How fast each model loses its tile as the heading errs: Recall@1 of the test views turned
  0, 15, 30 and 45 deg off their true heading (one bearing each).

Nothing here reads ``../shared/data/holdout``. Results: ``benchmarks/results/headings_REGION.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .measure import machine, publish, ratio, stopwatch
from .regions import REGIONS, SHARED_DATA
from .tracking import RESULTS, WORK, log, region_model

# The heading-doubt recipe: row 8 with every view turned up to +-45 deg, trained 60 epochs.
# Chosen on banepa-xp's buffer views (Recall@1 under --heading unknown, k = 4) among: row 8's
# own 6 epochs with both sides' small turn raised to 45 deg (p 0.5); that turn on every image,
# 18 epochs; heading_doubt_deg 45 at 18, 30, 60 and 90 epochs (90 on 2026-12-25: buffer
# 0.773 at k = 4, 0.891 with the true heading, against 60's 0.781 and 0.906; not kept). Then
# the turn made from the ground around each view instead of reflected borders
# (heading_doubt_ground, g2cl.train.ground): buffer 0.793 at k = 4 and 0.938 with the true
# heading against 0.781 and 0.906; kept. The reflected turn stays in the table (REFLECTED).
DOUBT = {"heading_doubt_deg": 45.0, "epochs": 60, "heading_doubt_ground": True}
REFLECTED = {**DOUBT, "heading_doubt_ground": False}
# The north-up recipe at the same schedule: what the longer training alone gives.
LONG = {"epochs": DOUBT["epochs"]}
PRIORS = ("true heading, k = 1", "true heading and its flip, k = 2", "--heading unknown, k = 4",
          "--heading unknown, k = 8")
OFFSETS_DEG = (0.0, 15.0, 30.0, 45.0)
REPEATS = 5


def recipe_folder(overrides: dict) -> str:
    """The cache folder of row 8 with ``overrides``: named by them, so that a changed recipe
    never finds another recipe's model."""
    return "row8-" + "-".join(f"{key}{value:g}" for key, value in sorted(overrides.items()))


def recipe_model(name: str, overrides: dict) -> Path:
    """The region's row-8 model with ``overrides`` (cached in ``WORK/name/recipe_folder(...)``;
    a cached model whose config says otherwise is trained again)."""
    import dataclasses

    import yaml

    from g2cl.train.state import LAST
    from g2cl.train.trainer import train

    from .ablation import ABLATION_BUDGET, ROW_BY_NAME, run_config

    data, _ = region_model(name)
    model = WORK / name / recipe_folder(overrides)
    cached = model / "config.yaml"
    stale = cached.is_file() and any(
        (yaml.safe_load(cached.read_text()) or {}).get(key) != value for key, value in overrides.items())
    if stale or not (model / LAST).is_file():
        config = run_config(data, ROW_BY_NAME["8"], 0, {**ABLATION_BUDGET, **REGIONS[name].budget},
                            WORK / name / "cache", "cpu")
        with stopwatch() as training:
            train(dataclasses.replace(config, **overrides), model, overwrite=True, progress=False)
        log(f"{name}: trained row 8 with {overrides} in {training.wall_s:.0f} s")
    return model / LAST


def priors_of():
    from g2cl.position.flight_headings import PriorSettings

    return dict(zip(PRIORS, (PriorSettings(flips=False), PriorSettings(),
                             PriorSettings(unknown=True, turns=4),
                             PriorSettings(unknown=True, turns=8))))


def measure_model(checkpoint: Path, data: Path) -> dict:
    """{split: {prior: (Recall@1, ms per view)}} and {offset: Recall@1} of one model."""
    from g2cl.deploy.engines import load_engine
    from g2cl.model.card import Selection
    from g2cl.position.localise import localise
    from g2cl.search.map import SearchMap
    from g2cl.search.queries import query_views
    from geotiles.index import read_index

    engine, index = load_engine(checkpoint), read_index(data)
    search_map = SearchMap.from_index(engine, index)
    found, locations = {}, search_map.tiles["location_id"].to_numpy()
    for split in ("buffer", "test"):
        views, _ = query_views(index, split, Selection.of(engine.card))
        images = [index.image_path(p) for p in views["image"]]
        truth = views["location_id"].to_numpy()
        localise(engine, search_map, images[:8], prior=priors_of()[PRIORS[0]])  # warm-up
        tables, ms = timed_priors(engine, search_map, images)
        found[split] = {name: ((tables[name]["location_1"].to_numpy() == truth).mean(),
                               ms[name], len(images)) for name in PRIORS}
    # the test split's views, the loop's last
    headings = views["heading_deg"].to_numpy()
    offsets = {}
    for offset in OFFSETS_DEG:
        features = engine.embed_files(images, headings=headings + offset, view="uav")
        best = (features @ search_map.embeddings.T).argmax(axis=1)
        offsets[offset] = float((locations[best] == truth).mean())
    return {"splits": found, "offsets": offsets}


def timed_priors(engine, search_map, images: list) -> tuple[dict, dict]:
    """({prior: localise's table}, {prior: the median of its milliseconds per image}) over
    :data:`REPEATS` rounds, each round running every prior once (so that the machine's drift
    falls on all alike)."""
    from g2cl.position.localise import localise

    tables, times = {}, {name: [] for name in PRIORS}
    for _ in range(REPEATS):
        for name, prior in priors_of().items():
            with stopwatch() as run:
                tables[name], _ = localise(engine, search_map, images, prior=prior)
            times[name].append(1000 * run.wall_s / len(images))
    return tables, {name: float(np.median(t)) for name, t in times.items()}


def photo_cost(checkpoint: Path, data: Path) -> list[str]:
    """Milliseconds per real photo under each prior: Brighton's 18 DJI JPEGs (4000 x 3000),
    decoded in draft mode as on board, against this region's map (what is timed does not depend
    on where the photos are; their headings are taken as the XMP yaw)."""
    from g2cl.deploy.engines import load_engine
    from g2cl.position.localise import localise
    from g2cl.search.map import SearchMap
    from geotiles.index import read_index

    photos = sorted((SHARED_DATA / "brighton_uav").glob("*.JPG"))
    if not photos:
        return ["(no Brighton photos in ../shared/data/brighton_uav: real-photo cost not measured)"]
    engine = load_engine(checkpoint)
    search_map = SearchMap.from_index(engine, read_index(data))
    localise(engine, search_map, photos[:2], prior=priors_of()[PRIORS[0]])  # warm-up
    cost = timed_priors(engine, search_map, photos)[1]
    base = cost[PRIORS[0]]
    return ([f"Real photos: the {len(photos)} Brighton DJI JPEGs (4000 x 3000), the heading-doubt "
             "model, median of 5 rounds:", "", "| heading prior | ms per photo | cost against k = 1 |",
             "|---|---|---|"]
            + [f"| {name} | {ms:.1f} | {ratio(ms, base):.2f}x |" for name, ms in cost.items()])


def table_lines(results: dict) -> list[str]:
    lines = ["| model | split | views | heading prior | Recall@1 | ms per view | cost against "
             "k = 1 |", "|---|---|---|---|---|---|---|"]
    for model, result in results.items():
        for split, rows in result["splits"].items():
            base = rows[PRIORS[0]][1]
            lines += [f"| {model} | {split} | {count} | {name} | {hit:.3f} | {ms:.1f} | "
                      f"{ratio(ms, base):.2f}x |" for name, (hit, ms, count) in rows.items()]
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", default="banepa-xp", choices=sorted(REGIONS))
    args = parser.parse_args(argv)
    data, north_up = region_model(args.region)
    doubt = recipe_model(args.region, DOUBT)
    results = {"row 8 (north-up)": measure_model(north_up, data),
               f"row 8, {LONG['epochs']} epochs (north-up)":
                   measure_model(recipe_model(args.region, LONG), data),
               "heading doubt, reflected borders":
                   measure_model(recipe_model(args.region, REFLECTED), data),
               "heading doubt": measure_model(doubt, data)}
    known = results["row 8 (north-up)"]["splits"]["test"][PRIORS[0]][0]
    long_known = results[f"row 8, {LONG['epochs']} epochs (north-up)"]["splits"]["test"][
        PRIORS[0]][0]
    own = results["heading doubt"]["splits"]["test"]
    unknown, cost = own[PRIORS[2]][0], ratio(own[PRIORS[2]][1], own[PRIORS[0]][1])
    lines = ["# Retrieval when the compass may lie", "",
             f"Command: `python -m benchmarks.bench_headings --region {args.region}`; "
             f"{machine().header()}.", "",
             f"The map embedded beforehand by each model; each view embedded at every bearing "
             f"of its prior (the bearings a quarter turn apart from one decoded and turned "
             f"once). Heading-doubt recipe: row 8 with {DOUBT}, chosen on the buffer split.", "",
             *table_lines(results), "",
             "Recall@1 of the test views turned off their true heading (one bearing each):", "",
             "| model | " + " | ".join(f"{o:g} deg" for o in OFFSETS_DEG) + " |",
             "|---|" + "---|" * len(OFFSETS_DEG)]
    lines += [f"| {model} | " + " | ".join(f"{r['offsets'][o]:.3f}" for o in OFFSETS_DEG) + " |"
              for model, r in results.items()]
    lines += ["", *photo_cost(doubt, data)]
    lines += ["", f"Test split: `--heading unknown` (k = 4) with the heading-doubt model "
              f"{unknown:.3f} against the north-up model's {known:.3f} with the true heading: "
              f"{100 * (known - unknown):.1f} points lost (goal: at most 5); against the "
              f"north-up recipe trained as long ({long_known:.3f}) "
              f"{100 * (long_known - unknown):.1f} points; against its own true-heading figure "
              f"{100 * (own[PRIORS[0]][0] - unknown):.1f} points. k = 4 "
              f"costs {cost:.2f}x k = 1 (goal: at most 2.5x).", ""]
    publish(RESULTS / f"headings_{args.region}.md", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
