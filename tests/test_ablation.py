"""The ablation study: its rows, its derived satellite raster, its tables, and one small study."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import rasterio
from pyproj import Transformer

from benchmarks import ablation, regions
from tests.rasters import position_raster, write_raster

ROOT = Path(__file__).resolve().parents[1]


def test_rows_cover_tables_2_to_4():
    table2 = [set(ablation.ROW_BY_NAME[str(i)].overrides["parts"]) for i in range(1, 9)]
    expected = [{"P", *combo} for n in range(4) for combo in itertools.combinations(("GS", "GU", "GC"), n)]
    assert sorted(map(sorted, table2)) == sorted(map(sorted, expected))
    assert ablation.ROW_BY_NAME["triplet"].overrides["parts"] == ("P", "triplet")
    assert ablation.ROW_BY_NAME["hard-triplet"].overrides["parts"] == ("P", "hard_triplet")
    alphas = {ablation.ROW_BY_NAME[f"alpha{a}"].overrides["alpha"] for a in (1, 2, 4, 5)}
    assert alphas == {1.0, 2.0, 4.0, 5.0}
    # alpha 3 is row 8 under the default alpha
    from g2cl.train.config import TrainConfig
    assert "alpha" not in ablation.ROW_BY_NAME["8"].overrides and TrainConfig().alpha == 3.0


def test_markdown_table_mean_spread_and_paired_delta():
    frame = pd.DataFrame({
        "row": ["1", "1", "1", "8", "8", "8"], "seed": [0, 1, 2, 0, 1, 2],
        "recall@1": [0.70, 0.80, 0.90, 0.75, 0.90, 0.92],
        "sdm@1": [0.8] * 6, "sdm@3": [0.7] * 6, "sdm@5": [0.6] * 6, "sdm@10": [0.5] * 6,
        "median_error_m": [4.0, 5.0, 9.0, 3.0, 3.0, 3.0],
    })
    rows = [ablation.ROW_BY_NAME["1"], ablation.ROW_BY_NAME["8"]]
    lines = ablation.markdown_table(frame, rows)
    baseline, full = (line.split(" | ") for line in lines[2:4])
    assert baseline[3] == "80.0 ± 10.0"  # mean 0.8, sample sd 0.1
    assert baseline[8] == "6.0 ± 2.6"  # mean 6, sd sqrt(7)
    # paired by seed: +5, +10, +2 points -> mean 5.67, sd 4.04
    assert full[9].rstrip(" |") == "5.7 ± 4.0"
    assert full[3] == "85.7 ± 9.3"


def test_satellite_version_is_coarser_in_utm_shifted_and_keeps_empty_areas(tmp_path):
    lon, lat = 85.52, 27.63  # Banepa
    source = position_raster(tmp_path / "ortho.tif", "EPSG:3857", lon, lat, extent_m=60, res_m=0.125,
                             ground_units=1 / np.cos(np.radians(lat)))
    with rasterio.open(source) as src:
        data, profile = src.read(), src.profile
    data = np.maximum(data, 1)
    data[:, :, :100] = 0  # the western 12.5 m are empty
    ortho = write_raster(tmp_path / "holes.tif", data, profile["crs"], profile["transform"])

    target = regions.satellite_version(ortho, tmp_path / "sat.tif", nodata=0, gsd_m=0.5,
                                       shift_m=(1.5, -1.0))
    with rasterio.open(target) as sat:
        assert sat.crs.to_epsg() == 32645  # UTM zone 45N
        # 0.5 ground metres: UTM's scale factor is within 0.04 % of 1
        assert sat.res == pytest.approx((0.5, 0.5), rel=4e-4) and sat.nodata == 0
        pixels = sat.read()
        bounds, transform = sat.bounds, sat.transform
    assert not list(tmp_path.glob("*.partial"))

    # the grid's centre is the source centre moved by the shift (pyproj as the truth)
    to_utm = Transformer.from_crs("EPSG:4326", "EPSG:32645", always_xy=True)
    x, y = to_utm.transform(lon, lat)
    centre = ((bounds.left + bounds.right) / 2, (bounds.bottom + bounds.top) / 2)
    assert abs(centre[0] - (x + 1.5)) < 0.75 and abs(centre[1] - (y - 1.0)) < 0.75

    empty = (pixels == 0).all(axis=0)
    valid = (pixels > 0).all(axis=0)
    assert (empty | valid).all()  # no pixel is half empty
    columns = (np.arange(pixels.shape[2]) + 0.5) * transform.a + transform.c
    west_edge = x - 30 + 1.5  # the source's western edge, shifted
    assert empty[:, columns < west_edge + 12.5 - 1.5].mean() > 0.95
    assert valid[5:-5, columns > west_edge + 12.5 + 1.5].mean() > 0.95


@pytest.mark.slow
def test_a_small_study_runs_resumes_and_tabulates(tmp_path, monkeypatch):
    sample = ROOT / "sample" / "banepa_sample.tif"
    region = regions.Region(
        name="sample-xp", kind="test", ortho=str(sample), satellite=("derived:sat.tif",), nodata=0.0,
        preset=dict(tile_px=64, scales=1, spacing_m=30.0, altitudes_m=(80.0,), view_size=(128, 96),
                    buffer_m=20.0))
    monkeypatch.setitem(regions.REGIONS, region.name, region)
    monkeypatch.setitem(ablation.REGIONS, region.name, region)
    argv = ["--region", region.name, "--rows", "1,8", "--seeds", "0,1", "--work", str(tmp_path / "w"),
            "--results", str(tmp_path / "results"), "--set", "epochs=1", "--set", "batch_size=8",
            "--set", "image_size=32", "--set", "weights=random", "--device", "cpu", "-q"]
    assert ablation.main(argv) == 0

    runs = tmp_path / "w" / region.name / "runs"
    results = {(row, seed): json.loads((runs / row / f"seed{seed}" / "result.json").read_text())
               for row in ("1", "8") for seed in (0, 1)}
    assert results["1", 0]["config"]["parts"] == ["P"]
    assert results["8", 0]["config"]["parts"] == ["P", "GS", "GU", "GC"]
    assert all(r["config"]["epochs"] == 1 for r in results.values())

    table = (tmp_path / "results" / f"ablation_{region.name}.md").read_text()
    recalls = [results["8", s]["metrics"]["recall@1"] * 100 for s in (0, 1)]
    cell = f"{np.mean(recalls):.1f} ± {np.std(recalls, ddof=1):.1f}"
    row8 = next(line for line in table.splitlines() if line.startswith("| 8 |"))
    assert row8.split(" | ")[3] == cell
    csv = pd.read_csv(tmp_path / "results" / f"ablation_{region.name}.csv")
    assert len(csv) == 4

    # a rerun with the same settings trains nothing; other settings leave the old runs out
    stamps = {key: (runs / key[0] / f"seed{key[1]}" / "result.json").stat().st_mtime_ns
              for key in results}
    assert ablation.main(argv) == 0
    assert stamps == {key: (runs / key[0] / f"seed{key[1]}" / "result.json").stat().st_mtime_ns
                      for key in results}
    other = [a if a != "epochs=1" else "epochs=2" for a in argv] + ["--table-only"]
    assert ablation.main(other) == 0
    table = (tmp_path / "results" / f"ablation_{region.name}.md").read_text()
    assert "| 8 |" not in table and "| 1 |" not in table


def test_workers_claim_runs_and_take_over_locks_of_dead_ones(tmp_path):
    out = tmp_path / "runs" / "8" / "seed0"
    assert ablation.claim(out)
    lock = out.with_name("seed0.lock")
    assert lock.read_text() == str(os.getpid())

    lock.write_text(str(os.getppid()))  # held by a live process
    assert not ablation.claim(out)

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    lock.write_text(gone)  # its holder has exited
    assert ablation.claim(out)
    ablation.release(out)
    assert not lock.exists()
