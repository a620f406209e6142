"""The pipelines run end to end, write their reports, and rerun without redoing finished steps."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from geotiles.index import read_index
from tests.test_denseuav import make_tree

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample" / "banepa_sample.tif"


def _run(script, *args):
    return subprocess.run([sys.executable, str(ROOT / "pipelines" / script), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)


@pytest.mark.slow
def test_train_denseuav_on_a_generated_tree(tmp_path):
    root = make_tree(tmp_path / "DenseUAV")
    args = [root, "--setting", "5", "--out", tmp_path / "run", "--epochs", "1", "--batch-size", "4",
            "--image-size", "32", "--weights", "random", "--device", "cpu", "--k", "4"]
    first = _run("train_denseuav.py", *args)
    assert first.returncode == 0, first.stderr
    metrics = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())
    assert metrics["queries"] == 3 * 3  # 3 test locations x 3 drone heights
    assert metrics["gallery_images"] == 7 * 6  # setting 5: all scales and epochs, all locations
    assert "DenseUAV, setting 5" in (tmp_path / "run" / "report.md").read_text()
    state = json.loads((tmp_path / "run" / "pipeline.json").read_text())
    assert set(state["done"]) == {"import", "neighbours", "train", "evaluate"}

    again = _run("train_denseuav.py", *args)
    assert again.returncode == 0 and "training" not in again.stderr

    other = _run("train_denseuav.py", *[a if a != "5" else "4" for a in args])
    assert other.returncode == 1 and "other settings" in other.stderr and "--overwrite" in other.stderr


@pytest.mark.slow
def test_train_region_quick_on_the_sample(tmp_path, monkeypatch):
    args = [SAMPLE, "--quick", "--out", tmp_path / "runs" / "sample", "--epochs", "1",
            "--image-size", "32", "--device", "cpu"]
    result = _run("train_region.py", *args)
    assert result.returncode == 0, result.stderr
    run = tmp_path / "runs" / "sample"
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    assert metrics["queries"] > 20 and 0 <= metrics["recall@1"] <= 1
    for name in ("report.md", "eval/results.gpkg", "eval/rankings.csv", "train/last.pt"):
        assert (run / name).is_file(), name
    # The split has no 'val' blocks: nothing is picked on the test views, so no best.pt.
    assert not (run / "train" / "best.pt").exists()
    rerun = _run("train_region.py", *args)
    assert rerun.returncode == 0 and "cutting" not in rerun.stderr and "training" not in rerun.stderr

    # --flights is additive: the finished steps are skipped, a survey is flown and tracked.
    flown = _run("train_region.py", *args, "--flights", "1")
    assert flown.returncode == 0, flown.stderr
    assert "training" not in flown.stderr and "flying 1 survey" in flown.stderr
    block = json.loads((run / "eval-flights" / "metrics.json").read_text())["flights"]
    assert block["flights"] == 1 and block["left_out"] == [] and block["frames"] > 10
    index = read_index(run / "data")
    frames = index.uav().query("sequence_id == 'lawnmower-s0:000'")
    splits = index.locations.set_index("location_id").loc[frames["location_id"], "split"]
    assert len(frames) == block["frames"] and set(splits) == {"test"}
    assert frames["altitude_m"].median() == pytest.approx(90.0, abs=3.0)  # the preset's 80-100 m
    smoothed = block["sequences"]["lawnmower-s0:000"]["smoothed"]
    report = (run / "report.md").read_text()
    assert "## Flights over the test split" in report
    assert (f"| lawnmower-s0:000 | smoothed | {smoothed['median_m']:.1f} | {smoothed['max_m']:.1f} | "
            in report)
    again = _run("train_region.py", *args, "--flights", "1")
    assert again.returncode == 0 and "flying" not in again.stderr and "tracking" not in again.stderr
    assert "## Flights over the test split" in (run / "report.md").read_text()

    # The README's Python example runs as it stands in the folder the README's first command
    # leaves (runs/sample), twice (a rerun replaces its own gallery).
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sample").symlink_to(ROOT / "sample")  # the example's photos, sample/flight
    example = readme_example()
    for _ in range(2):
        scope = {}
        exec(compile(example, "README.md", "exec"), scope)
        assert len(scope["table"]) == 15 and scope["warnings"] == []
        assert scope["table"]["error_m"].notna().all()  # the photos' EXIF GPS is the truth
        assert scope["search_map"].card.selection == scope["engine"].card.selection
        assert scope["saved"].gallery.card == scope["engine"].card
    # The run folder is a model for every model command.
    exported = _g2cl("export", "runs/sample", "--out", "sample.onnx")
    assert exported.exit_code == 0, exported.output
    evaluated = _g2cl("evaluate", "--checkpoint", "runs/sample", "--index", "runs/sample/data",
                      "--out", "eval-again", "--device", "cpu", "-q")
    assert evaluated.exit_code == 0, evaluated.output
    assert json.loads(Path("eval-again/metrics.json").read_text())["recall@1"] == metrics["recall@1"]


def readme_example() -> str:
    """The README's Python example: the python block of its api-example part."""
    text = (ROOT / "README.md").read_text()
    part = text.split("[start:api-example]", 1)[1].split("[end:api-example]", 1)[0]
    return part.split("```python", 1)[1].split("```", 1)[0]


def _g2cl(*args):
    from click.testing import CliRunner

    from g2cl.cli import main

    return CliRunner().invoke(main, list(args))


def test_train_region_refuses_a_missing_raster(tmp_path):
    result = _run("train_region.py", tmp_path / "nope.tif", "--out", tmp_path / "run")
    assert result.returncode == 1
    assert "nope.tif" in result.stderr and "no such file" in result.stderr


def test_report_tables_the_metrics_settings_and_plots(tmp_path):
    from g2cl.pipeline.report import write_report
    from g2cl.pipeline.run import Run

    def summary(median):
        return {"mean_m": median + 4, "median_m": median, "p90_m": 3 * median, "within_5m": 0.25,
                "within_10m": 0.5, "within_20m": 0.75, "within_50m": 1.0}

    def block(queries, r1):
        return {"queries": queries, "recall@1": r1, "recall@5": 0.9, "recall@10": 0.95, "ap": 0.5,
                "sdm@1": 0.6, "sdm@3": 0.55, "sdm@5": 0.5, "sdm@10": 0.45,
                "localisation": {"top1": summary(8.0), "refined_top5": summary(9.5)}}

    metrics = {**block(40, 0.8125), "gallery_images": 300, "query_note": "test views",
               "gallery": {"locations": 100, "distractor_locations": 80},
               "by_altitude": {"80": block(20, 0.75), "100": block(20, 0.875)},
               "by_scale": {"0": block(40, 0.7)},
               "files": {"plots": ["errors_map.png", "error_cdf.png", "recall_at_k.png"]}}
    settings = {"rasters": ["/data/a.tif", "/data/b.tif"], "nodata": None,
                "preset": {"tile_px": 128, "altitudes_m": [80.0, 100.0]}}
    with Run(tmp_path / "run", settings, overwrite=False) as run:
        run.finish("train", seconds=12.5)
        write_report(run.out, run, metrics, "Region run")
    report = (tmp_path / "run" / "report.md").read_text()
    lines = report.splitlines()
    assert "| all | 40 | 81.2 % | 90.0 % | 95.0 % | 50.0 % | 60.0 % | 55.0 % | 50.0 % | 45.0 % |" in lines
    assert "| altitude 100 m | 20 | 87.5 % |" in report and "| gallery scale 0 only | 40 | 70.0 % |" in report
    estimates = [line for line in lines if line.startswith(("| top-1", "| similarity"))]
    # the recommended estimate first: median, p90, mean, within 5 / 10 / 20 m
    assert estimates[0] == "| top-1 tile centre (recommended) | 8.0 | 24.0 | 12.0 | 25.0 % | 50.0 % | 75.0 % |"
    assert estimates[1].startswith("| similarity-weighted mean of the top-5 centres | 9.5 | 28.5 |")
    assert "| top-1 tile centre, altitude 80 m | 8.0 |" in report
    for plot in metrics["files"]["plots"]:
        assert any(line.startswith("![") and line.endswith(f"](eval/{plot})") for line in lines)
    assert "| preset.tile_px | 128 |" in lines and "| rasters | /data/a.tif, /data/b.tif |" in lines
    assert "| preset.altitudes_m | 80.0, 100.0 |" in lines and "| nodata | - |" in lines
    assert "| train | seconds 12.5 |" in lines
    assert "```json" not in report and "{" not in report  # no JSON dump: it stays in metrics.json
