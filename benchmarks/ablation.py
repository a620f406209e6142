"""The paper's ablation (Tables 2-4) on real regions, under one fixed budget for every row.

    python -m benchmarks.ablation --region banepa-xp                 # every row, seeds 0 1 2
    python -m benchmarks.ablation --region naip-xt --rows 1,8        # some rows
    python -m benchmarks.ablation --region banepa-xp --push          # the full method, 30 min budget
    python -m benchmarks.ablation --region banepa-xp --table-only    # rewrite the tables

Rows: Table 2's eight combinations of L_GS, L_GU, L_GC on top of L_P (``1`` .. ``8``),
Table 4's L_P + triplet and L_P + hard-mined triplet (``triplet``, ``hard-triplet``) and the
alpha sweep of Table 3 (``alpha1`` .. ``alpha5``; ``alpha3`` is row 8, the paper's alpha).
Every row of a region trains on the same data, with the same seeds and the same budget
(epochs, batch, image size, schedule) and differs only in its loss.

Regions (``benchmarks/regions.py``) are prepared once with the region pipeline's own steps into
``WORK/REGION/prep/data``. Each (row, seed) trains into ``WORK/REGION/runs/ROW/seedN/train`` and is
evaluated from its **last** checkpoint (no checkpoint is picked on the test queries:
validation is off) into ``.../eval``. A finished run is skipped on a rerun with the same
settings; an unfinished or differently configured one starts again from nothing. Several
workers may run the same command on one machine (e.g. one per core or GPU): each (row, seed)
is claimed with a lock file, and a worker skips the runs another live one holds. The tables
(``benchmarks/results/ablation_REGION.md`` and ``.csv``) are rewritten from every finished run
after each one, so an interrupted study still leaves a correct, smaller table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from g2cl.model.devices import resolve_device
from g2cl.train.config import TrainConfig
from geotiles.errors import InputError
from geotiles.outputs import atomic_file, process_alive, write_text_atomic

from .measure import machine, stopwatch
from .regions import REGIONS, Region

HERE = Path(__file__).resolve().parent

RESULTS = HERE / "results"
DEFAULT_WORK = HERE / "_work" / "ablation"
ALL = ("P", "GS", "GU", "GC")


@dataclass(frozen=True)
class Row:
    name: str
    label: str
    overrides: dict = field(default_factory=dict)  # TrainConfig fields


def _parts(*geographic: str) -> dict:
    return {"parts": ("P", *geographic)}


ROWS = [
    Row("1", "L_P (baseline)", _parts()),
    Row("2", "L_P + L_GS", _parts("GS")),
    Row("3", "L_P + L_GU", _parts("GU")),
    Row("4", "L_P + L_GC", _parts("GC")),
    Row("5", "L_P + L_GS + L_GU", _parts("GS", "GU")),
    Row("6", "L_P + L_GU + L_GC", _parts("GU", "GC")),
    Row("7", "L_P + L_GS + L_GC", _parts("GS", "GC")),
    Row("8", "L_P + L_G (all three), alpha 3", _parts("GS", "GU", "GC")),
    Row("triplet", "L_P + triplet", _parts("triplet")),
    Row("hard-triplet", "L_P + hard-mined triplet", _parts("hard_triplet")),
    *[Row(f"alpha{a}", f"L_P + L_G, alpha {a}", {"parts": ALL, "alpha": float(a)})
      for a in (1, 2, 4, 5)],
]
ROW_BY_NAME = {row.name: row for row in ROWS}

# One budget for every ablation row of a region (``Region.budget`` may change a field for a
# region): small enough for 3 seeds x 14 rows x 2 regions on 2 cores.
ABLATION_BUDGET = dict(epochs=6, batch_size=64, image_size=96, lr=3e-4, warmup_epochs=1.0,
                       val_every=0)

# The full method pushed within 30 minutes of training on the 2-core machine.
# Chosen on zanzibar-xp (a 60-epoch run at 160 px on its 1-view data: validation Recall@1 flat
# from epoch 15 on, the loss still falling: the data, not the schedule, runs out), hence 3 views
# per altitude.
PUSH_ROWS = [Row("push", "L_P + L_G, pushed recipe (3 views per altitude)", {"parts": ALL})]
PUSH_BUDGET = dict(epochs=60, batch_size=64, image_size=160, lr=3e-4, warmup_epochs=2.0,
                   val_every=0)
# The pushed model is also evaluated on the ablation's own queries (1 view per altitude).
ALSO_ROWS = [Row("push-on-ablation-queries", "the same model, the ablation's queries")]


def prepare_region(region: Region, work: Path, progress: bool, push: bool = False) -> Path:
    """The region's dataset (tiles, views, neighbours, split) in WORK/REGION/prep/data, or with
    ``push`` its denser variant (``Region.push_preset``) in WORK/REGION/prep-push/data."""
    from g2cl.pipeline import PRESETS, Run, prepare_data

    preset = dataclasses.replace(PRESETS["default"], **region.preset,
                                 **(region.push_preset if push else {}))
    out = work / region.name / ("prep-push" if push else "prep")
    rasters, ortho = region.inputs(work / region.name / "inputs")
    settings = {"region": region.name, "rasters": rasters, "ortho": ortho, "nodata": region.nodata,
                "preset": dataclasses.asdict(preset)}
    with Run(out, json.loads(json.dumps(settings)), overwrite=False) as run:
        return prepare_data(run, preset, rasters, ortho, region.nodata, progress)


def run_config(data: Path, row: Row, seed: int, budget: dict, cache: Path, device: str) -> TrainConfig:
    return TrainConfig(index=str(data), seed=seed, device=device, cache_dir=str(cache),
                       **{**budget, **row.overrides})


def _settings(config: TrainConfig) -> dict:
    """The config as result.json stores it (tuples as lists), for comparing runs."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def same_settings(stored: dict, expected: dict) -> bool:
    """Whether a stored run's settings are ``expected``; a setting that TrainConfig gained
    after the run was stored counts as its default there (a new setting's default is the
    behaviour from before it), so adding one does not throw every finished run away."""
    defaults = _settings(TrainConfig())
    return all(stored.get(key, defaults.get(key)) == value for key, value in expected.items())


def run_one(data: Path, out: Path, config: TrainConfig, progress: bool,
            also_on: Path | None = None) -> dict:
    """Train and evaluate one (row, seed) into ``out``; skipped when already finished alike.

    ``also_on``: a second dataset to evaluate the same model on (into ``out/eval-also``), e.g. the
    ablation's own queries for the pushed recipe trained on denser data."""
    from g2cl.deploy.engines import load_engine
    from g2cl.evaluation.evaluate import evaluate
    from g2cl.train.state import LAST
    from g2cl.train.trainer import train
    from geotiles.index import read_index

    settings = _settings(config)
    done_file = out / "result.json"
    if done_file.is_file():
        result = json.loads(done_file.read_text())
        if same_settings(result["config"], settings):
            return result
    if out.exists():
        shutil.rmtree(out)  # unfinished or other settings: start clean, never mix
    with stopwatch() as training:
        train(config, out / "train", overwrite=True, progress=progress)
    with stopwatch() as evaluation:
        engine = load_engine(out / "train" / LAST, device=resolve_device(config.device))
        metrics = evaluate(engine, read_index(data), out / "eval", overwrite=True, progress=progress)
    result = {"config": settings, "train_seconds": round(training.wall_s, 1),
              "eval_seconds": round(evaluation.wall_s, 1),
              "metrics": {k: v for k, v in metrics.items() if k != "files"}}
    if also_on is not None:
        also = evaluate(engine, read_index(also_on), out / "eval-also", overwrite=True,
                        progress=progress)
        result["also_on"] = str(also_on)
        result["metrics_also"] = {k: v for k, v in also.items() if k != "files"}
    write_text_atomic(done_file, json.dumps(result, indent=1))
    return result


def _lock(out: Path) -> Path:
    return out.with_name(out.name + ".lock")


def claim(out: Path) -> bool:
    """Take the (row, seed) run ``out`` for this process, so that several workers on one
    machine can share a study; False while another live process holds it. A lock left by a
    process that is gone is taken over."""
    lock = _lock(out)
    lock.parent.mkdir(parents=True, exist_ok=True)
    try:
        handle = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        try:
            holder = int(lock.read_text() or 0)
        except (OSError, ValueError):
            holder = 0
        if holder and holder != os.getpid() and process_alive(holder):
            return False
        lock.unlink(missing_ok=True)
        return claim(out)
    with os.fdopen(handle, "w") as stream:
        stream.write(str(os.getpid()))
    return True


def release(out: Path) -> None:
    _lock(out).unlink(missing_ok=True)


def result_frame(work: Path, region: Region, rows: list[Row], seeds: list[int], budget: dict,
                 data: Path, device: str) -> pd.DataFrame:
    """One line per finished (row, seed) whose settings are the current ones."""
    records = []
    for row in rows:
        for seed in seeds:
            path = work / region.name / "runs" / row.name / f"seed{seed}" / "result.json"
            if not path.is_file():
                continue
            result = json.loads(path.read_text())
            expected = run_config(data, row, seed, budget, work / region.name / "cache", device)
            if not same_settings(result["config"], _settings(expected)):
                continue
            records.append(_record(row, seed, result["metrics"], result))
            if "metrics_also" in result:
                records.append(_record(ALSO_ROWS[0], seed, result["metrics_also"], result))
    return pd.DataFrame.from_records(records)


def _record(row: Row, seed: int, m: dict, result: dict) -> dict:
    return {
        "row": row.name, "loss": row.label, "seed": seed,
        "recall@1": m["recall@1"], "recall@5": m["recall@5"], "ap": m["ap"],
        **{f"sdm@{k}": m[f"sdm@{k}"] for k in (1, 3, 5, 10)},
        "median_error_m": m["localisation"]["top1"]["median_m"],
        "refined_median_error_m": next(v["median_m"] for k, v in m["localisation"].items()
                                       if k.startswith("refined")),
        "train_seconds": result["train_seconds"], "eval_seconds": result["eval_seconds"],
        "queries": m["queries"], "gallery_images": m["gallery_images"],
    }


PERCENT = ("recall@1", "sdm@1", "sdm@3", "sdm@5", "sdm@10")


def _cell(values: pd.Series, scale: float, digits: int) -> str:
    values = values.to_numpy(np.float64) * scale
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{values.mean():.{digits}f} ± {values.std(ddof=1):.{digits}f}"


def markdown_table(frame: pd.DataFrame, rows: list[Row], baseline: str | None = "1") -> list[str]:
    """Mean ± sample standard deviation over seeds; Δ R@1 is paired by seed against ``baseline``."""
    header = ["row", "loss", "seeds", "R@1 %", "SDM@1 %", "SDM@3 %", "SDM@5 %", "SDM@10 %",
              "median error m", "Δ R@1 vs row 1 (paired)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    if frame.empty:
        return lines
    base = frame[frame["row"] == baseline].set_index("seed")["recall@1"] if baseline else None
    for row in rows:
        part = frame[frame["row"] == row.name]
        if part.empty:
            continue
        cells = [row.name, row.label, str(len(part))]
        cells += [_cell(part[c], 100, 1) for c in PERCENT]
        cells.append(_cell(part["median_error_m"], 1, 1))
        delta = "–"
        if base is not None and row.name != baseline:
            paired = part.set_index("seed")["recall@1"] - base
            paired = paired.dropna()
            if len(paired):
                delta = _cell(paired, 100, 1)
        cells.append(delta)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def write_tables(frame: pd.DataFrame, region: Region, rows: list[Row], budget: dict, data: Path,
                 command: str, stem: Path, device: str = "cpu") -> Path:
    from geotiles.index import read_index

    index = read_index(data)
    split = index.locations["split"].value_counts().to_dict()
    lines = [f"# {stem.name.split('_')[0].capitalize()} on `{region.name}`", "",
             f"Region: {region.kind}.", "",
             f"Data: {split.get('train', 0)} train and {split.get('test', 0)} test locations "
             f"({split.get('buffer', 0)} in the buffer); "
             + (f"{int(frame['queries'].iloc[0])} queries (UAV views of the test locations) against "
                f"{int(frame['gallery_images'].iloc[0])} satellite tiles." if len(frame) else ""),
             "",
             "Budget, the same for every row: `" + json.dumps(budget) + "` (MobileNetV2, "
             "ImageNet weights, AdamW, warm-up then cosine; the last checkpoint is evaluated).", "",
             f"Command: `{command}`", "",
             f"Compute: {machine().header()}, torch device {device}; "
             + (f"training {frame['train_seconds'].median():.0f} s and evaluation "
                f"{frame['eval_seconds'].median():.0f} s per run (median; the machine was at "
                "times shared with other jobs, which slows a run but does not change its "
                "result)." if len(frame) else ""),
             "",
             "Mean ± sample standard deviation over seeds. Median error: top-1 tile centre to the "
             "view's true position, metres.", ""]
    lines += markdown_table(frame, rows, baseline="1" if "1" in set(frame.get("row", [])) else None)
    lines.append("")
    stem.parent.mkdir(parents=True, exist_ok=True)
    target = stem.with_suffix(".md")
    write_text_atomic(target, "\n".join(lines))
    with atomic_file(stem.with_suffix(".csv")) as temporary:
        frame.to_csv(temporary, index=False)
    return target


def add_run_options(parser: argparse.ArgumentParser, work_help: str | None = None,
                    results_help: str | None = None) -> None:
    """The options of the commands that train in the ablation's work folder: --work, --results,
    --device, -q."""
    parser.add_argument("--work", default=str(DEFAULT_WORK), help=work_help)
    parser.add_argument("--results", default=str(RESULTS), help=results_help)
    parser.add_argument("--device", default="auto")
    parser.add_argument("-q", "--quiet", action="store_true")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--region", required=True, choices=sorted(REGIONS))
    parser.add_argument("--rows", default="all", help="comma-separated row names, or 'all'")
    parser.add_argument("--seeds", help="comma-separated seeds [default: 0,1,2; with --push: 0, "
                                         "one 20-minute run]")
    parser.add_argument("--push", action="store_true", help="the pushed full-method recipe instead")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="change a budget field for every row, e.g. --set epochs=20 (a "
                             "different study: its runs and table are kept apart only by settings)")
    add_run_options(parser, work_help="where data and runs are kept",
                    results_help="where the tables are written")
    parser.add_argument("--table-only", action="store_true", help="only rewrite the tables")
    args = parser.parse_args(argv)

    region = REGIONS[args.region]
    work = Path(args.work).resolve()
    catalogue = PUSH_ROWS if args.push else ROWS
    table_rows = PUSH_ROWS + ALSO_ROWS if args.push else ROWS
    budget = dict(PUSH_BUDGET) if args.push else {**ABLATION_BUDGET, **region.budget}
    for item in args.overrides:
        key, sep, value = item.partition("=")
        if not sep or key not in TrainConfig.__dataclass_fields__ or key in ("parts", "alpha", "seed"):
            raise InputError(None, f"--set {item!r}: expected KEY=VALUE with KEY a training "
                                   "setting other than the rows' own parts, alpha and seed")
        budget[key] = yaml.safe_load(value)
    if args.rows == "all":
        rows = catalogue
    else:
        names = {row.name: row for row in catalogue}
        unknown = [n for n in args.rows.split(",") if n not in names]
        if unknown:
            raise InputError(None, f"unknown row(s) {', '.join(unknown)}; rows are "
                                   + ", ".join(names))
        rows = [names[n] for n in args.rows.split(",")]
    seeds = [int(s) for s in (args.seeds or ("0" if args.push else "0,1,2")).split(",")]
    progress = not args.quiet and sys.stderr.isatty()
    data = prepare_region(region, work, progress, push=args.push)
    also_on = prepare_region(region, work, progress) if args.push else None
    stem = f"{'push' if args.push else 'ablation'}_{region.name}"
    command = " ".join(["python -m benchmarks.ablation --region", region.name]
                       + (["--push"] if args.push else []) + [f"--set {o}" for o in args.overrides])
    results = Path(args.results)
    cache = work / region.name / "cache"

    if not args.table_only:
        for seed in seeds:  # seed-major: an interrupted study still covers every row
            for row in rows:
                config = run_config(data, row, seed, budget, cache, args.device)
                out = work / region.name / "runs" / row.name / f"seed{seed}"
                if not claim(out):
                    print(f"[ablation] {region.name} row {row.name} seed {seed}: another worker "
                          "has it", file=sys.stderr, flush=True)
                    continue
                try:
                    result = run_one(data, out, config, progress, also_on=also_on)
                finally:
                    release(out)
                m = result["metrics"]
                print(f"[ablation] {region.name} row {row.name} seed {seed}: "
                      f"R@1 {m['recall@1']:.3f} SDM@1 {m['sdm@1']:.3f} "
                      f"median {m['localisation']['top1']['median_m']:.1f} m "
                      f"(train {result['train_seconds']:.0f} s)", file=sys.stderr, flush=True)
                frame = result_frame(work, region, catalogue, seeds, budget, data, args.device)
                write_tables(frame, region, table_rows, budget, data, command, results / stem,
                             resolve_device(args.device))
    frame = result_frame(work, region, catalogue, seeds, budget, data, args.device)
    print(write_tables(frame, region, table_rows, budget, data, command, results / stem,
                       resolve_device(args.device)))
    return 0


if __name__ == "__main__":
    from g2cl.pipeline.cli import exit_cleanly

    exit_cleanly(main)
