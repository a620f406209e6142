"""Rebuild the shipped base model from the open data in ../shared/data, in one command.

    python -m benchmarks.train_base [--seed 0] [--device cpu] [--out g2cl/model/base/g2cl_base.pt]

It lives with the benchmarks because its recipe and regions are theirs
(benchmarks/base_recipe.py): every development region's dataset (made where missing, as the
benchmarks make it), merged by `geotiles merge`, trained with the base recipe (the ablation's
row 8 with the base budget and randomisation). The checkpoint is slimmed to a float16 base
model file (g2cl/model/base.py) whose sha256 is printed; the model card
(g2cl/model/base/MODEL_CARD.md) names the one shipped.
Finished steps are kept under benchmarks/_work/track/base, so a rerun with the same settings
only writes the file again. Needs ../shared/data; never reads its holdout folder.
"""

from __future__ import annotations

import resource
import sys
from pathlib import Path

from g2cl.model.base import BASE_MODEL, slim_checkpoint
from g2cl.pipeline.cli import OneLineParser, exit_cleanly

from .base_recipe import BASE_BUDGET, BASE_ROW, BASE_WORK, DEVELOPMENT, base_run
from .measure import stopwatch


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--device", default="cpu", help="cpu | cuda")
    parser.add_argument("--out", type=Path, default=BASE_MODEL, help="the base model file to write")
    args = parser.parse_args(argv)
    with parser.worded(), stopwatch() as took:
        result = base_run(DEVELOPMENT, BASE_WORK, args.seed, args.device,
                          progress=sys.stderr.isatty())
        metrics = result["metrics"]
        facts = {"regions": list(DEVELOPMENT), "seed": args.seed, "row": BASE_ROW.label,
                 "budget": BASE_BUDGET,
                 "merged_test": {k: metrics[k] for k in ("recall@1", "recall@5", "sdm@1")},
                 "rebuild": f"python -m benchmarks.train_base --seed {args.seed}"}
        digest = slim_checkpoint(result["checkpoint"], args.out, facts)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"trained on {', '.join(DEVELOPMENT)} in {result['train_seconds']} s "
          f"({took.wall_s:.0f} s in all, peak resident memory {peak:.0f} MiB); merged test views "
          f"R@1 {100 * metrics['recall@1']:.1f}%")
    print(f"wrote {args.out}\nsha256: `{digest}`")
    return 0


if __name__ == "__main__":
    exit_cleanly(main)
