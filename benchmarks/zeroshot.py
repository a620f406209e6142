"""Zero-shot: the base recipe on a development region it never saw, leave-one-region-out.

    python -m benchmarks.zeroshot                          # every development region
    python -m benchmarks.zeroshot --regions naip-xt        # some

For each development region R (``benchmarks/base_recipe.py``), on R's own test queries:

- **own**: the region's own model, the ablation's row 8 at its budget (6 epochs), trained on R;
- **own, 12 epochs**: the same with 12 epochs (the base recipe has 24, and more randomisation);
- **base without R**: the base recipe trained on every other development region, never on R;
- **from base**: that base model fine-tuned on R with a third of the longer own model's
  epochs (4), its stem and first 2 stages kept (``g2cl train --weights``, ``frozen_stages``),
  timed beside the own models' training;
- **shipped base**: the shipped base model (g2cl/model/base), trained on every development
  region's training split, R's included: not zero-shot, the figure a user of it gets on R.

Each prints Recall@1, Recall@5, SDM@1 and the top-1 median error, the training seconds, and
the base training's peak memory. Runs are kept under ``benchmarks/_work/track/zeroshot`` and
skipped when finished with the same settings; the table is
``benchmarks/results/zeroshot.md``. No region of ``../shared/data/holdout`` is used.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import resource
import sys
from pathlib import Path

from g2cl.model.base import BASE_MODEL
from geotiles.outputs import write_text_atomic

from .ablation import ABLATION_BUDGET, ROW_BY_NAME, run_config, run_one
from .base_recipe import BASE_WORK, DEVELOPMENT, base_run, region_datasets
from .measure import machine
from .regions import REGIONS

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
ZEROSHOT_WORK = BASE_WORK.parent / "zeroshot"
OWN_LONG_EPOCHS = 12
MODELS = ("own", "own, 12 epochs", "base without it", "from base", "shipped base")


def log(message: str) -> None:
    print(f"[zeroshot] {message}", flush=True)


def own_budget(name: str) -> dict:
    return {**ABLATION_BUDGET, **REGIONS[name].budget}


def fine_tune_budget(name: str) -> dict:
    """A third of the longer own model's epochs (rounded up), with a short warm-up, the stem and
    first stages kept, at the region's own image size: what ``train_region.py --from-base``
    does with a region's epochs (g2cl.pipeline.region.from_base)."""
    from g2cl.pipeline.region import FROM_BASE_FROZEN_STAGES

    return {**own_budget(name), "epochs": math.ceil(OWN_LONG_EPOCHS / 3), "warmup_epochs": 0.5,
            "frozen_stages": FROM_BASE_FROZEN_STAGES}


def _row(name: str, model: str, result: dict) -> dict:
    metrics = result["metrics"]
    return {"region": name, "model": model, "recall@1": metrics["recall@1"],
            "recall@5": metrics["recall@5"], "sdm@1": metrics["sdm@1"],
            "median_m": metrics["localisation"]["top1"]["median_m"],
            "train_seconds": result.get("train_seconds"), "queries": metrics["queries"]}


def measure_region(name: str, seed: int, device: str, progress: bool) -> list[dict]:
    """The three models of one left-out region, trained where missing, on its test queries."""
    data = region_datasets((name,), progress)[name]
    work = ZEROSHOT_WORK / name
    cache = work / "cache"
    own = run_one(data, work / "own", run_config(data, ROW_BY_NAME["8"], seed, own_budget(name),
                                                 cache, device), progress)
    log(f"{name}: own model R@1 {own['metrics']['recall@1']:.3f} ({own['train_seconds']} s)")
    longer = run_one(data, work / "own-12", run_config(
        data, ROW_BY_NAME["8"], seed, {**own_budget(name), "epochs": OWN_LONG_EPOCHS},
        cache, device), progress)
    others = tuple(region for region in DEVELOPMENT if region != name)
    base = base_run(others, work / "base", seed, device, progress)
    log(f"{name}: base without it trained in {base['train_seconds']} s")
    zero = evaluate_model(base["checkpoint"], data, work / "zero-shot", progress)
    fine_config = run_config(data, ROW_BY_NAME["8"], seed, fine_tune_budget(name), cache, device)
    fine = run_one(data, work / "from-base",
                   dataclasses.replace(fine_config, weights=base["checkpoint"]), progress)
    log(f"{name}: zero-shot R@1 {zero['metrics']['recall@1']:.3f}, from base "
        f"{fine['metrics']['recall@1']:.3f} ({fine['train_seconds']} s)")
    zero["train_seconds"] = base["train_seconds"]
    shipped = evaluate_model(str(BASE_MODEL), data, work / "shipped", progress)
    return [_row(name, "own", own), _row(name, "own, 12 epochs", longer),
            _row(name, "base without it", zero), _row(name, "from base", fine),
            _row(name, "shipped base", shipped)]


def evaluate_model(checkpoint: str, data: Path, out: Path, progress: bool) -> dict:
    """A trained model evaluated on a dataset's test queries into ``out`` (kept when the
    checkpoint is the same file): {"checkpoint_sha256", "metrics"}."""
    from g2cl.deploy.engines import load_engine
    from g2cl.evaluation.evaluate import evaluate
    from g2cl.model.checkpoint import file_sha256
    from geotiles.index import read_index

    digest = file_sha256(checkpoint)
    done = out / "result.json"
    if done.is_file() and json.loads(done.read_text()).get("checkpoint_sha256") == digest:
        return json.loads(done.read_text())
    metrics = evaluate(load_engine(checkpoint), read_index(data), out / "eval", overwrite=True,
                       progress=progress)
    result = {"checkpoint_sha256": digest,
              "metrics": {k: v for k, v in metrics.items() if k != "files"}}
    write_text_atomic(done, json.dumps(result, indent=1))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regions", default=",".join(DEVELOPMENT),
                        help="comma-separated development regions to leave out in turn")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("-q", "--quiet", action="store_true")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.regions.split(",") if n.strip()]
    unknown = [n for n in names if n not in DEVELOPMENT]
    if unknown:
        parser.error(f"not development regions: {', '.join(unknown)} (one of {', '.join(DEVELOPMENT)})")
    progress = not args.quiet and sys.stderr.isatty()
    rows = []
    for name in names:
        rows += measure_region(name, args.seed, args.device, progress)
        write_table(rows, args.seed, peak_mib())
    log(f"peak resident memory {peak_mib():.0f} MiB")
    print(json.dumps(rows, indent=1))
    return 0


def peak_mib() -> float:
    """This process's peak resident memory so far (the base trainings' peak dominates)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _cell(value, percent: bool = True) -> str:
    if value is None:
        return ""
    return f"{100 * value:.1f}" if percent else f"{value:.1f}"


def write_table(rows: list[dict], seed: int, peak: float) -> Path:
    """benchmarks/results/zeroshot.md from the rows measured so far."""
    lines = ["# Zero-shot: the base recipe on a region it never saw", "",
             f"`python -m benchmarks.zeroshot` (seed {seed}); {machine().header()}.", "",
             "Every row of a region is measured on that region's test queries. *own*: the "
             "ablation's row 8 trained on the region at its budget (6 epochs); *own, 12 epochs*: "
             "the same with 12 epochs; *base without it*: the base recipe "
             "(benchmarks/base_recipe.py) trained on every other development region; *from "
             "base*: that base model fine-tuned on the region with a third of the longer own "
             "model's epochs (4), its stem and first 2 stages kept; *shipped base*: the shipped "
             "model, trained on every region's training split, this one's included (not "
             "zero-shot). Training seconds are on this machine's 2 CPU "
             f"cores (kept from the run that trained them); this run's peak resident memory was {peak:.0f} "
             "MiB (a training kept from an earlier run adds nothing to it).", "",
             "| region | model | R@1 | R@5 | SDM@1 | median m | train s | R@1 minus the better own |",
             "|---|---|---|---|---|---|---|---|"]
    own: dict[str, float] = {}
    for row in rows:
        if row["model"].startswith("own"):
            own[row["region"]] = max(own.get(row["region"], 0.0), row["recall@1"])
    for row in rows:
        gap = None if row["model"].startswith("own") else 100 * (row["recall@1"] - own[row["region"]])
        lines.append(f"| {row['region']} | {row['model']} | {_cell(row['recall@1'])} | "
                     f"{_cell(row['recall@5'])} | {_cell(row['sdm@1'])} | "
                     f"{row['median_m']:.1f} | {_cell(row['train_seconds'], False)} | "
                     f"{'' if gap is None else f'{gap:+.1f}'} |")
    target = RESULTS / "zeroshot.md"
    write_text_atomic(target, "\n".join(lines) + "\n")
    write_text_atomic(RESULTS / "zeroshot.json", json.dumps(rows, indent=1))
    return target


if __name__ == "__main__":
    from g2cl.pipeline.cli import exit_cleanly

    exit_cleanly(main)
