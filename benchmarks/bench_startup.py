"""Start-up of the on-board command: `g2cl localise` with an exported ONNX model and a saved
gallery, for one photo, and a call that fails on a missing photo, against another checkout of
the code in the same run.

    python -m benchmarks.bench_startup --baseline-code DIR      # e.g. `git worktree add DIR dd4ed0f`

Each code (this checkout and DIR) makes its own model and gallery with its own command line, the
same commands for both: the embedded sample cut (2 scales, 96 px tiles), views simulated,
neighbours, a split, one epoch of training at 32 px from random weights (start-up does not depend
on what the weights learnt), `g2cl export`, `g2cl gallery build`. Then the two codes' commands are
timed in turns, ``--repeat`` times each, wall clock of the whole process (Python's start, the
imports, the model, the gallery, the photo, the fix written): the median and the ratio, and
whether the process imported torch. Goals (issue 34): under 1.5 s for one photo on 2 cores; a
missing photo refused in under 1 s. Results: ``benchmarks/results/startup.md``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

from .measure import machine, median, ratio, stopwatch
from .regions import REPO, SAMPLE

HERE = Path(__file__).resolve().parent
BIN = Path(sys.executable).parent
# Prints whether torch was imported, after the command ran (or failed).
PROBE = ("import sys; sys.argv = ['g2cl', *sys.argv[1:]]\n"
         "try:\n    from g2cl.cli import main; main()\n"
         "finally:\n    print('torch imported:', 'torch' in sys.modules, file=sys.stderr)\n")


def run(code: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """A command of ``code`` (its packages first on the path): geotiles or g2cl."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    result = subprocess.run([str(BIN / args[0]), *args[1:]], env=env, capture_output=True,
                            text=True, cwd=code)
    if check and result.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed with {code}:\n{result.stderr[-2000:]}")
    return result


def prepare(code: Path, work: Path) -> tuple[Path, Path, Path]:
    """(photo, ONNX model, gallery) made by ``code``'s own commands in ``work``."""
    data, model, gallery = work / "data", work / "encoder.onnx", work / "gallery"
    if not gallery.is_dir():
        run(code, "geotiles", "cut", str(SAMPLE), "--out", str(data), "--scales", "2",
            "--size", "62", "--tile-px", "96", "--overwrite", "-q")
        run(code, "geotiles", "simulate", str(SAMPLE), "--out", str(data), "--altitudes", "80",
            "--view-px", "128x96", "-q")
        run(code, "geotiles", "neighbours", str(data), "--k", "8")
        run(code, "geotiles", "split", str(data), "--test-fraction", "0.3", "--buffer", "40")
        run(code, "g2cl", "train", "--index", str(data), "--out", str(work / "run"), "--epochs",
            "1", "--image-size", "32", "--batch-size", "16", "--weights", "random", "--device",
            "cpu", "--overwrite", "-q")
        run(code, "g2cl", "export", str(work / "run" / "last.pt"), "--out", str(model),
            "--overwrite", "-q")
        run(code, "g2cl", "gallery", "build", "--checkpoint", str(model), "--engine", "onnx",
            "--index", str(data), "--out", str(gallery), "--overwrite", "-q")
    photo = sorted((data / "uav").rglob("*.jpg"))[0]
    return photo, model, gallery


def timed(code: Path, args: list[str]) -> tuple[float, int, bool]:
    """(seconds, exit code, torch imported) of one `g2cl ARGS` process of ``code``."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    # Run from the code's own folder: `python -c` puts the working folder first on the path.
    with stopwatch() as timing:
        result = subprocess.run([sys.executable, "-c", PROBE, *args], env=env, capture_output=True,
                                text=True, cwd=code)
    return timing.wall_s, result.returncode, "torch imported: True" in result.stderr


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-code", type=Path, required=True,
                        help="another checkout of the repository (e.g. a git worktree)")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--work", type=Path, default=HERE / "_work" / "startup")
    parser.add_argument("--results", type=Path, default=HERE / "results")
    args = parser.parse_args(argv)
    codes = {"baseline": args.baseline_code.resolve(), "this code": REPO}
    cases = {}
    for name, code in codes.items():
        photo, model, gallery = prepare(code, args.work / name.replace(" ", "_"))
        out = args.work / f"{name.replace(' ', '_')}.csv"
        cases[name] = {
            "localise one photo (onnx, gallery)": ["localise", str(photo), "--gallery", str(gallery),
                                                   "--checkpoint", str(model), "--engine", "onnx",
                                                   "--unrotated", "--out", str(out), "--overwrite",
                                                   "-q"],
            "a missing photo refused": ["localise", str(args.work / "missing.jpg"), "--checkpoint",
                                        str(args.work / name.replace(" ", "_") / "run"), "--index",
                                        str(args.work / name.replace(" ", "_") / "data")],
        }
    times = {(name, case): [] for name in codes for case in cases[name]}
    torch_loaded = {}
    for _ in range(args.repeat):  # in turns, so the two codes share the machine's moods
        for name, code in codes.items():
            for case, command in cases[name].items():
                seconds, status, loaded = timed(code, command)
                expected_failure = case.startswith("a missing")
                if (status != 0) != expected_failure:
                    raise SystemExit(f"{name}, {case}: exit {status}")
                times[name, case].append(seconds)
                torch_loaded[name, case] = loaded
    lines = ["# Start-up of `g2cl localise` on board", "",
             f"Command: `python -m benchmarks.bench_startup --baseline-code {args.baseline_code}"
             f" --repeat {args.repeat}`", "",
             f"{machine().header()}; wall clock of "
             f"the whole process, median of {args.repeat} in turns.", "",
             "| case | baseline s | this code s | ratio | torch imported (baseline, this code) |",
             "|---|---|---|---|---|"]
    for case in cases["this code"]:
        before, after = times["baseline", case], times["this code", case]
        lines.append(f"| {case} | {median(before):.2f} | {median(after):.2f} | "
                     f"{ratio(before, after):.1f}x faster | "
                     f"{torch_loaded['baseline', case]}, {torch_loaded['this code', case]} |")
    one_photo = median(times["this code", "localise one photo (onnx, gallery)"])
    refused = median(times["this code", "a missing photo refused"])
    lines += ["", f"Goals: one photo under 1.5 s: {one_photo:.2f} s, "
              f"{'met' if one_photo < 1.5 else 'missed'}; a missing photo refused under 1 s: "
              f"{refused:.2f} s, {'met' if refused < 1 else 'missed'}.", ""]
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "startup.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
