"""Issue 13: today's recipe against the robust recipe, on gaps neither was tuned on.

    python -m benchmarks.robust --baseline-code DIR                  # every study, seeds 0 1 2
    python -m benchmarks.robust --baseline-code DIR --studies naip --seeds 0
    python -m benchmarks.robust --studies gap --regions banepa-ss --seeds 0   # one region of a study
    python -m benchmarks.robust --table-only

DIR is a checkout of commit 3b46ea3 (the last commit before issue 13: per-side flips, uniform
tile draws, no sensor-gap randomisation): ``git worktree add DIR 3b46ea3``; its runs are made by
that code (its own benchmarks/ablation.py ``run_one``, in a subprocess), so "today" is exactly
what was pushed, not an imitation. Its shared data must be at DIR/../shared/data, as in a
workplace checkout (a symlink does).

The studies, recipes and runs are in ``benchmarks/studies.py``, the unseen looks in
``benchmarks/looks.py`` (their regions in ``benchmarks/regions.py``), the table in
``benchmarks/robust_table.py``. What each study, look and recipe is, what each recipe was tuned
on and the rules for adopting them: ``benchmarks/results/robust_notes.md``, the study's record.
Results: benchmarks/results/robust.md and .csv, rewritten after every run.
"""

from __future__ import annotations

import argparse
import sys
import time
from datetime import UTC
from pathlib import Path

from .robust_table import write_table
from .studies import BASELINE_COMMIT, DEFAULT_WORK, STUDIES, run_study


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
    if not args.table_only:
        for name in args.studies.split(","):
            for study in STUDIES[name]:
                if args.regions and study.region.name not in args.regions.split(","):
                    continue
                run_study(study, work, [int(s) for s in args.seeds.split(",")], code, progress,
                          recipes, start_until, after_each=lambda: write_table(work))
    print(write_table(work))
    return 0


if __name__ == "__main__":
    from g2cl.pipeline.cli import exit_cleanly

    exit_cleanly(main)
