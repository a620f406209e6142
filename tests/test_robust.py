"""benchmarks/robust.py's table: published rows survive a new work folder, new runs join them;
its looks (benchmarks/looks.py) and its --start-until clock."""

from __future__ import annotations

import json
from datetime import UTC

import pandas as pd
import pytest

from benchmarks import ablation, looks, robust, robust_table, studies
from geotiles.errors import InputError


def _metrics(recall: float) -> dict:
    return {"recall@1": recall, "recall@5": 0.9, "ap": 0.5,
            **{f"sdm@{k}": recall for k in (1, 3, 5, 10)},
            "localisation": {"top1": {"median_m": 4.0}, "refined_k5": {"median_m": 9.0}},
            "queries": 280, "gallery_images": 1026}


def _finish(work, study_name: str, region: str, recipe: str, seed: int, recall: float) -> None:
    """A finished run as run_study leaves it: result.json with the run's own config."""
    study = next(s for s in studies.STUDIES[study_name] if s.region.name == region)
    row, _, overrides = study.rows[0]
    data = work / region / "prep" / "data"
    config = studies.config_for(data, study, overrides, seed, work / region / "cache")
    out = studies.run_folder(work, study, recipe, row, seed)
    out.mkdir(parents=True)
    (out / "result.json").write_text(json.dumps({
        "config": ablation._settings(config), "metrics": _metrics(recall),
        "train_seconds": 600.0, "eval_seconds": 30.0}))


def _published(results, rows) -> None:
    """A published robust.csv of (study, region, recipe, seed, recall@1) rows."""
    records = [{"study": s, "region": r, "recipe": c, "checkpoint": "last", "row": "8",
                "loss": "L_P + L_G", "seed": seed, "recall@1": recall, "recall@5": 0.9, "ap": 0.5,
                "sdm@1": recall, "sdm@3": recall, "sdm@5": recall, "sdm@10": recall,
                "median_error_m": 4.0, "refined_median_error_m": 9.0, "train_seconds": 500.0,
                "eval_seconds": 20.0, "queries": 280, "gallery_images": 1026}
               for s, r, c, seed, recall in rows]
    results.mkdir()
    pd.DataFrame.from_records(records).to_csv(results / "robust.csv", index=False)


def test_a_new_work_folder_keeps_the_published_rows_and_adds_its_runs(tmp_path):
    results, work = tmp_path / "results", tmp_path / "work"
    _published(results, [("naip", "naip-xt", "today", 0, 0.60),
                         ("gap", "banepa-ss", "today", 0, 0.90)])
    _finish(work, "gap2", "banepa-hx", "today", 0, 0.55)
    _finish(work, "naip", "naip-xt", "today", 0, 0.65)  # the same key as a published row

    markdown = robust_table.write_table(work, results).read_text()
    table = pd.read_csv(results / "robust.csv", dtype={"row": str})
    found = {(r.study, r.region, r.recipe, r.seed): r["recall@1"] for _, r in table.iterrows()}
    assert found == {("naip", "naip-xt", "today", 0): 0.65,  # replaced by the work folder's run
                     ("gap", "banepa-ss", "today", 0): 0.90,  # kept from the published table
                     ("gap2", "banepa-hx", "today", 0): 0.55}
    assert list(table["study"]) == ["naip", "gap", "gap2"]  # the catalogue's order
    assert "| gap | banepa-ss | today | 8 | last | 1 | 90.0 |" in markdown
    assert "| gap2 | banepa-hx | today | 8 | last | 1 | 55.0 |" in markdown
    # 90.0 - 55.0, the published same-source row against the new run of the same seed.
    assert "- today: banepa-ss − banepa-hx: 35.0 (1 seed(s))" in markdown

    # A work folder with nothing finished republishes the published rows unchanged.
    before = (results / "robust.csv").read_text()
    robust_table.write_table(tmp_path / "empty", results)
    assert (results / "robust.csv").read_text() == before


def test_nothing_published_and_nothing_finished_is_refused(tmp_path):
    with pytest.raises(InputError, match="no finished run"):
        robust_table.write_table(tmp_path / "empty", tmp_path / "results")
    assert not (tmp_path / "results" / "robust.md").exists()


def test_the_seasonal_look_dries_vegetation_and_leaves_grey_ground_grey(monkeypatch):
    import numpy as np

    # Left half vegetation (green excess 75 of 255), right half grey; no valid mask.
    rgb = np.zeros((96, 96, 3), np.uint8)
    rgb[:, :48] = (60, 130, 50)
    rgb[:, 48:] = (110, 110, 110)
    out = looks.seasonal_look(rgb, np.random.default_rng(0), 95).astype(np.float32)
    monkeypatch.setattr(looks, "SEASON_DRY_SHARE", 0.0)  # the same look, clouds and noise, not dried
    wet = looks.seasonal_look(rgb, np.random.default_rng(0), 95).astype(np.float32)

    def green_excess(pixels):
        return float(np.mean(pixels[..., 1] - 0.5 * (pixels[..., 0] + pixels[..., 2])))

    # 80 % of the way to straw of the same luma (0.62 : 0.55 : 0.38 scaled to luma 0.39: green
    # excess 9 of 255): 0.2 x 75 + 0.8 x 9 = 22, 0.30 of the undried 75, by hand.
    assert green_excess(out[8:-8, 8:40]) < 0.4 * green_excess(wet[8:-8, 8:40])
    # The grey side has no green excess to lose and stays within noise of grey.
    grey = out[8:-8, 56:-8]
    assert abs(green_excess(grey)) < 2.0
    assert np.abs(grey.mean(axis=(0, 1)) - grey.mean()).max() < 4.0


def test_cloud_fields_are_smooth_partial_covers():
    import numpy as np

    field = looks.cloud_field(np.random.default_rng(3), 400, 500, cell_px=50)
    assert field.shape == (400, 500) and field.min() >= 0.0 and field.max() <= 1.0
    covered = float((field > 0).mean())
    assert 0.05 < covered < 0.45  # where unit noise stands above 0.8, about a fifth
    assert np.abs(np.diff(field, axis=1)).max() < 0.35  # no edges (a hard one steps by 1)


def test_the_pansharp_look_keeps_luminance_detail_and_coarsens_colour():
    import numpy as np

    # Left half grey stripes one pixel wide (luminance detail), right half red and green
    # columns two pixels wide (colour detail that JPEG's 4:2:0 chroma keeps, a 4 m colour not).
    rgb = np.zeros((32, 64, 3), np.uint8)
    rgb[:, 0:32:2] = 200
    rgb[:, 1:32:2] = 60
    columns = np.arange(32, 64)
    rgb[:, columns[columns % 4 < 2]] = (180, 60, 60)
    rgb[:, columns[columns % 4 >= 2]] = (60, 120, 60)
    weights = np.array([0.299, 0.587, 0.114], np.float32)  # Rec. 601 luma

    def colour_steps(image):  # mean step of colour (the difference from luma) between columns
        image = image.astype(np.float32)
        chroma = image - (image @ weights)[..., None]
        return np.abs(np.diff(chroma[8:24, 40:60], axis=1)).mean()

    out = looks.pansharp_look(rgb, np.random.default_rng(0), 95)
    # The grey stripes survive as luminance steps; the colour columns do not survive as colour.
    assert np.abs(np.diff((out @ weights)[8:24, 4:28], axis=1)).mean() > 40
    assert colour_steps(out) < 0.25 * colour_steps(rgb)


def test_the_wet_look_deepens_vegetation_hazes_unevenly_and_smears_along_x(monkeypatch):
    import numpy as np

    # Left half vegetation (green excess 75 of 255), right half grey.
    rgb = np.zeros((96, 96, 3), np.uint8)
    rgb[:, :48] = (60, 130, 50)
    rgb[:, 48:] = (110, 110, 110)
    out = looks.wet_look(rgb, np.random.default_rng(0), 95, gsd_m=1.1).astype(np.float32)
    monkeypatch.setattr(looks, "WET_DEEPEN", 0.0)  # the same haze and noise, vegetation as it was
    dry = looks.wet_look(rgb, np.random.default_rng(0), 95, gsd_m=1.1).astype(np.float32)
    # The grey side has no green excess: untouched by the season (JPEG aside).
    assert np.abs(out[8:-8, 56:-8] - dry[8:-8, 56:-8]).mean() < 1.0
    # The vegetation darker (60 % of the way to 0.75 of itself) and greener (saturation 1.4).
    lush, plain = out[8:-8, 8:40].mean(axis=(0, 1)), dry[8:-8, 8:40].mean(axis=(0, 1))
    assert lush.mean() < plain.mean() - 5
    assert lush[1] - 0.5 * (lush[0] + lush[2]) > plain[1] - 0.5 * (plain[0] + plain[2])
    # Haze varies across the scene: the grey side's brightness is not one level.
    rows = dry[8:-8, 56:-8].mean(axis=(1, 2))
    cols = dry[8:-8, 56:-8].mean(axis=(0, 2))
    assert max(rows.max() - rows.min(), cols.max() - cols.min()) > 3.0
    # The smear: a vertical edge (across x) spreads wider than a horizontal one (across y).
    step = np.zeros((64, 64, 3), np.uint8)
    step[:, 32:] = 200
    across_x = looks.wet_look(step, np.random.default_rng(1), 100).astype(np.float32)
    across_y = looks.wet_look(np.ascontiguousarray(step.transpose(1, 0, 2)), np.random.default_rng(1),
                               100).astype(np.float32)
    ramp_x = across_x[20:44, 28:36].mean(axis=(0, 2))
    ramp_y = across_y[28:36, 20:44].mean(axis=(1, 2))
    assert np.abs(np.diff(ramp_x)).max() < 0.8 * np.abs(np.diff(ramp_y)).max()


def test_the_archive_look_vignettes_each_frame_fades_colour_and_clumps_its_grain(monkeypatch):
    import numpy as np

    # A flat, coloured scene four frames wide (the frame is 300 m: 375 px at 0.8 m).
    rgb = np.zeros((750, 750, 3), np.uint8)
    rgb[:] = (150, 110, 70)
    monkeypatch.setattr(looks, "ARCHIVE_GRAIN", 0.0)
    monkeypatch.setattr(looks, "ARCHIVE_CONTRAST", 1.0)  # on a flat scene: none either way
    out = looks.archive_look(rgb, np.random.default_rng(0), 100).astype(np.float32)
    luma = out @ np.array([0.299, 0.587, 0.114], np.float32)
    # Vignetting: each frame darker towards its edges than at its centre. Walk one row: the
    # brightest points are frame centres, the darkest the seams, about 12.5 % apart (one axis).
    profile = luma[10]
    assert profile.max() / profile.min() > 1.08
    # Frames differ in exposure or temperature: the same place in two frames is not alike.
    seam = np.argmax(np.abs(np.diff(profile)))
    left, right = out[10, max(seam - 3, 0)], out[10, min(seam + 4, 749)]
    assert np.abs(left - right).max() > 2.0
    # Faded colour: the red-blue spread (80 of 255 in the source) shrinks by more than 20 %.
    spread = out[..., 0] - out[..., 2]
    assert spread.mean() < 0.8 * 80
    # Grain: noise clumped over neighbouring pixels, not independent per pixel.
    monkeypatch.setattr(looks, "ARCHIVE_GRAIN", 5.0)
    grainy = looks.archive_look(rgb, np.random.default_rng(0), 100).astype(np.float32)
    noise = (grainy - out).mean(axis=2)[100:300, 100:300]
    assert 3.0 < noise.std() < 7.0
    neighbours = np.corrcoef(noise[:, :-1].ravel(), noise[:, 1:].ravel())[0, 1]
    assert neighbours > 0.5


def test_the_ortho_look_displaces_the_ground_smoothly_burns_highlights_and_posterises(monkeypatch):
    import numpy as np

    # Ramps (red along columns, green along rows, 1 level per pixel): with the colour changes
    # off, each output pixel's value is where its ground came from, so the displacement reads off.
    size = 240
    ramp = np.zeros((size, size, 3), np.uint8)
    ramp[..., 0] = np.arange(size)[None, :]
    ramp[..., 1] = np.arange(size)[:, None]
    changes = (("DUST_GAINS", (1.0, 1.0, 1.0)), ("DUST_HAZE", 0.0), ("ORTHO_EXPOSURE", 1.0),
               ("ORTHO_BLACK", 0.0), ("ORTHO_LEVELS", 256))
    kept = {name: getattr(looks, name) for name, _ in changes}
    for name, value in changes:
        monkeypatch.setattr(looks, name, value)
    monkeypatch.setattr(looks, "decode_jpeg", lambda data: data)  # the values before JPEG
    monkeypatch.setattr(looks, "encode_jpeg", lambda rgb, quality: rgb)
    out = looks.ortho_look(ramp, np.random.default_rng(0), 100).astype(np.float32)
    inner = np.s_[20:-20, 20:-20]  # away from the clamped edges
    moved_c = (out[..., 0] - ramp[..., 0])[inner]
    moved_r = (out[..., 1] - ramp[..., 1])[inner]
    for moved in (moved_c, moved_r):
        # 1.5 m at 0.9 m is 1.67 px of standard deviation (a 240 px scene holds few 222 px
        # cells, so its own spread varies), and smooth: neighbours move together.
        assert 0.6 < moved.std() < 3.5
        assert np.corrcoef(moved[:, :-1].ravel(), moved[:, 1:].ravel())[0, 1] > 0.9
    assert np.corrcoef(moved_c.ravel(), moved_r.ravel())[0, 1] ** 2 < 0.5  # each axis its own
    for name, value in kept.items():
        monkeypatch.setattr(looks, name, value)
    # Bright roofs burn out, dark ground is lifted, and the levels are posterised to 32.
    scene = np.zeros((64, 128, 3), np.uint8)
    scene[:, :64] = (215, 215, 215)
    scene[:, 64:] = (0, 0, 0)
    plain = looks.ortho_look(scene, np.random.default_rng(0), 100)
    assert (plain[8:-8, 8:56, :2] == 255).all()  # red and green clip; blue's dust gain is 0.8
    assert (plain[8:-8, 72:-8] >= 0.06 * 255).all()  # no black left
    levels = np.unique(plain)
    assert len(levels) <= 32
    assert set(levels) <= set(np.rint(np.arange(32) * 255 / 31).astype(np.uint8))


def test_start_until_is_the_clock_time_nearest_now_across_midnight():
    from datetime import datetime

    def at(text):
        return datetime.fromisoformat(text).replace(tzinfo=UTC).timestamp()

    now = at("2026-12-21T23:30:00")
    assert robust._clock_time("00:20", now) == at("2026-12-22T00:20:00")  # the coming midnight's
    assert robust._clock_time("23:00", now) == at("2026-12-21T23:00:00")  # already past
    assert robust._clock_time("23:45", now) == at("2026-12-21T23:45:00")
    morning = at("2026-12-22T00:10:00")
    assert robust._clock_time("23:50", morning) == at("2026-12-21T23:50:00")  # last night's: past
    assert robust._clock_time("00:40", morning) == at("2026-12-22T00:40:00")
