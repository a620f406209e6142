"""Bad input read back (issue 31, "validate on read"): indexes, galleries, checkpoints and
weights files that another program edited, or that were forged, are refused by every command
that reads them with one line naming the file and the field, with the table's assertions of
tests/test_bad_input.py (exit 1, one line, no traceback, inputs byte-identical, nothing left
behind); and what is valid still reads, so the checks have no false positives."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd
import pyogrio
import pytest
import torch

from g2cl.search.gallery import EMBEDDINGS, META, read_gallery
from geotiles.errors import InputError
from geotiles.index import read_index, rows_digest
from tests.test_bad_input import G2, Case, assert_one_line, run_case, tree_state, world  # noqa: F401 (a fixture)
from tests.test_data import make_dataset

pytestmark = pytest.mark.usefixtures("one_thread")


# --- the edited inputs, made beside the shared world's ------------------------------------------


def edit_index(dataset: Path, sql: str) -> Path:
    """One SQL statement on a dataset's GeoPackage, as a script with plain sqlite3 would run it
    (the GeoPackage's R-tree triggers name SpatiaLite functions, which only need to exist)."""
    connection = sqlite3.connect(dataset / "index.gpkg")
    for name in ("ST_IsEmpty", "ST_MinX", "ST_MaxX", "ST_MinY", "ST_MaxY"):
        connection.create_function(name, 1, lambda geometry: 0)
    with connection:
        connection.execute(sql)
    connection.close()
    return dataset


def _copy(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def _edited_indexes(root: Path, into: Path) -> None:
    small = root / "small"
    edit_index(_copy(small, into / "lon_nan"), "UPDATE locations SET lon = NULL WHERE location_id = 'L003'")
    edit_index(_copy(small, into / "lon_200"), "UPDATE locations SET lon = 200 WHERE location_id = 'L004'")
    edit_index(_copy(small, into / "unknown_location"),
               "UPDATE tiles SET location_id = 'L999' WHERE tile_id = 'L002_satellite_50'")
    edit_index(_copy(small, into / "heading_inf"),
               "UPDATE tiles SET heading_deg = 9e999 WHERE tile_id = 'L001_uav_80'")
    # Text in a number column, which GDAL reads as 0 (a valid longitude, a valid heading).
    edit_index(_copy(small, into / "lon_abc"), "UPDATE locations SET lon = 'abc' WHERE location_id = 'L003'")
    edit_index(_copy(small, into / "heading_text"),
               "UPDATE tiles SET heading_deg = 'nan' WHERE tile_id = 'L001_uav_80'")
    # Through GDAL, as QGIS or ogr2ogr would: the layer rewritten with one latitude past the pole.
    qgis = _copy(small, into / "lat_95")
    locations = pyogrio.read_dataframe(qgis / "index.gpkg", layer="locations")
    locations.loc[locations["location_id"] == "L005", "lat"] = 95.0
    pyogrio.write_dataframe(locations, qgis / "index.gpkg", layer="locations",
                            layer_options={"OVERWRITE": "YES"})


def _rewrite_meta(gallery: Path, change) -> None:
    meta = json.loads((gallery / META).read_text())
    change(meta)
    (gallery / META).write_text(json.dumps(meta, indent=2))


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _edited_galleries(root: Path, into: Path) -> None:
    good = root / "galleries" / "good"
    _rewrite_meta(_copy(good, into / "sha_string"), lambda m: m.update(sha256="all fine"))
    _rewrite_meta(_copy(good, into / "count_text"), lambda m: m.update(count="six"))
    _rewrite_meta(_copy(good, into / "sha_elsewhere"),
                  lambda m: m["sha256"].update({"../../../../etc/hostname": "0" * 64}))
    # The forgery: another model's embeddings, and the recorded hashes rewritten to match.
    swapped = _copy(good, into / "swapped")
    shutil.copyfile(root / "galleries" / "other" / EMBEDDINGS, swapped / EMBEDDINGS)
    _rewrite_meta(swapped, lambda m: m["sha256"].update({EMBEDDINGS: _sha256(swapped / EMBEDDINGS)}))


def _edited_models(root: Path, into: Path) -> None:
    good = torch.load(root / "models" / "good.pt", weights_only=True)
    for name, field, value in (("tau_nan", "tau", float("nan")), ("size_negative", "image_size", -3),
                               ("wider_card", "embed_dim", 64)):
        content = {**good, "model_card": {**good["model_card"], field: value}}
        torch.save(content, into / f"{name}.pt")

    class Evil:  # a pickle that runs code when loaded: os.mkdir makes a folder the tree would show
        def __reduce__(self):
            return os.mkdir, (str(into / "pwned"),)

    torch.save({"model": Evil()}, into / "evil_torch.pt")
    import pickle

    (into / "evil_pickle.pt").write_bytes(pickle.dumps(Evil()))
    (into / "garbage.pth").write_bytes(np.random.default_rng(0).bytes(4096))


def _moved_after_the_gallery(root: Path, into: Path) -> None:
    """A gallery of a dataset whose tile was then moved 10 m (a valid index, not the same one)."""
    from g2cl.deploy.engines import load_engine
    from g2cl.search.gallery import build_gallery
    from geotiles.index import update_index

    moved = _copy(root / "small", into / "moved")
    build_gallery(load_engine(root / "models" / "good.pt"), read_index(moved), into / "moved_gallery")
    tiles = read_index(moved).tiles
    tiles.loc[tiles["tile_id"] == "L007_satellite_50", "lon"] += 1e-4
    update_index(moved, tiles=tiles)


def _tiles_csv_edited(root: Path, into: Path) -> None:
    gallery = _copy(root / "galleries" / "good", into / "lon_text")
    tiles = (gallery / "tiles.csv").read_text().splitlines()
    cells = tiles[3].split(",")
    cells[2] = "east"
    tiles[3] = ",".join(cells)
    (gallery / "tiles.csv").write_text("\n".join(tiles) + "\n")
    _rewrite_meta(gallery, lambda m: m["sha256"].update({"tiles.csv": _sha256(gallery / "tiles.csv")}))


def _tiles_csv_swapped(root: Path, into: Path) -> None:
    """tiles.csv with two rows swapped whole (each row still the index's for its tile, the
    embeddings now on the other tile's row), and with only the location_id of two rows
    swapped; the recorded sha256 rewritten to match."""
    import csv
    import io

    for name, columns in (("rows_swapped", range(7)), ("locations_swapped", [1])):
        gallery = _copy(root / "galleries" / "good", into / name)
        rows = list(csv.reader(io.StringIO((gallery / "tiles.csv").read_text())))
        assert rows[1][1] != rows[3][1]  # tiles of two locations
        for column in columns:
            rows[1][column], rows[3][column] = rows[3][column], rows[1][column]
        text = io.StringIO()
        csv.writer(text, lineterminator="\n").writerows(rows)
        (gallery / "tiles.csv").write_text(text.getvalue())
        digest = _sha256(gallery / "tiles.csv")
        _rewrite_meta(gallery, lambda m, digest=digest: m["sha256"].update({"tiles.csv": digest}))


@pytest.fixture(scope="module")
def edited(world) -> Path:  # noqa: F811 (the imported fixture)
    into = world / "reads"
    into.mkdir()
    _edited_indexes(world, into)
    _edited_galleries(world, into)
    _edited_models(world, into)
    _moved_after_the_gallery(world, into)
    _tiles_csv_edited(world, into)
    _tiles_csv_swapped(world, into)
    return world


# --- the table ----------------------------------------------------------------------------------


def _index_cases(name: str, problem: str, *, of_locations: bool = True) -> dict[str, Case]:
    """The same edited index through every command that depends on what was edited (`geotiles
    neighbours` reads only the locations: a tile's fault is not its business)."""
    folder = lambda w: str(w / "reads" / name)  # noqa: E731
    model = lambda w: ["--checkpoint", str(w / "models" / "good.pt")]  # noqa: E731
    neighbours = {f"neighbours/{name}": Case("geotiles", lambda w: ["neighbours", folder(w), "--k", "2"],
                                             problem)} if of_locations else {}
    return {
        **neighbours,
        f"info/{name}": Case("geotiles", lambda w: ["info", folder(w)], problem),
        f"gallery build/{name}": Case("g2cl", lambda w: ["gallery", "build", *model(w), "--index", folder(w),
                                                         "--out", str(w / "o"), *G2], problem),
        f"evaluate/{name}": Case("g2cl", lambda w: ["evaluate", *model(w), "--index", folder(w),
                                                    "--out", str(w / "o"), *G2], problem),
    }


GOOD = lambda w: ["--checkpoint", str(w / "models" / "good.pt")]  # noqa: E731
SWAPPED = r"swapped/embeddings\.npy: row \d+ \(tile '\w+'\) is not what this model makes of"


def _read(name: str) -> str:
    return "{w}/reads/" + name


def _localise(gallery: str, *extra: str):
    return lambda w: ["localise", str(w / "small" / "L000_uav_80.jpg"), *GOOD(w), "--gallery", gallery,
                      "--heading", "0", *extra, "--out", str(w / "o.csv"), *G2]


def _track(gallery: str):
    return lambda w: ["track", *GOOD(w), "--gallery", gallery, "--frames",
                      str(w / "inputs" / "timed_frames.csv"), "--out", str(w / "o"), *G2]


def _evaluate(*extra: str, model: str = "{w}/models/good.pt"):
    return lambda w: ["evaluate", "--checkpoint", model, "--index", str(w / "small"), *extra,
                      "--out", str(w / "o"), *G2]


def _train_weights(weights: str):
    return lambda w: ["train", "--index", str(w / "small"), "--out", str(w / "o"), "--weights", weights,
                      "--batch-size", "8", *G2]


WITH_AND_WITHOUT_INDEX = (("", ()), (", with --index", ("--index", "{w}/small")))

CASES = {
    **_index_cases("lon_nan", r"lon_nan/index\.gpkg: locations\.lon: null is not a finite number "
                              r"\(location 'L003'\)"),
    **_index_cases("lon_200", r"lon_200/index\.gpkg: locations\.lon: 200 is outside \[-180, 180\] "
                              r"\(location 'L004'\)"),
    **_index_cases("unknown_location", r"index\.gpkg: tiles\.location_id: 'L999' is not in the locations layer "
                                       r"\(tile 'L002_satellite_50'\)", of_locations=False),
    **_index_cases("heading_inf", r"index\.gpkg: tiles\.heading_deg: inf is not a finite number "
                                  r"\(tile 'L001_uav_80'\)", of_locations=False),
    **_index_cases("lat_95", r"index\.gpkg: locations\.lat: 95 is outside \[-90, 90\] \(location 'L005'\)"),
    **_index_cases("lon_abc", r"lon_abc/index\.gpkg: locations\.lon: the text 'abc' is not a number "
                              r"\(location 'L003'\)"),
    **_index_cases("heading_text", r"heading_text/index\.gpkg: tiles\.heading_deg: the text 'nan' is not a "
                                   r"number \(tile 'L001_uav_80'\)", of_locations=False),
    # --- galleries
    "localise/gallery sha256 map a string": Case(
        "g2cl", _localise(_read("sha_string")),
        r"sha_string/gallery\.json: corrupt gallery metadata: sha256 must be"),
    "track/gallery count as text": Case(
        "g2cl", _track(_read("count_text")),
        r"count_text/gallery\.json: corrupt gallery metadata: count must be a whole"),
    "evaluate/gallery hashes a file outside it": Case(
        "g2cl", _evaluate("--gallery", _read("sha_elsewhere")),
        r"sha_elsewhere/gallery\.json: corrupt gallery metadata: sha256"),
    "localise/gallery tiles.csv lon as text": Case(
        "g2cl", _localise(_read("lon_text")), r"lon_text/tiles\.csv: lon: 'east' in row 3 is not within ±180"),
    "localise/swapped embeddings, hashes rewritten": Case("g2cl", _localise(_read("swapped")), SWAPPED),
    "localise/swapped embeddings, with --index": Case(
        "g2cl", _localise(_read("swapped"), "--index", "{w}/small"), SWAPPED),
    "track/swapped embeddings, hashes rewritten": Case("g2cl", _track(_read("swapped")), SWAPPED),
    "evaluate/swapped embeddings, hashes rewritten": Case("g2cl", _evaluate("--gallery", _read("swapped")), SWAPPED),
    # Rows of tiles.csv swapped, its sha256 rewritten: refused with the index given, and without
    # it where the index recorded at build time is still there as it was (here: small).
    **{f"localise/tiles.csv rows swapped{label}": Case(
        "g2cl", _localise(_read("rows_swapped"), *extra),
        r"rows_swapped/tiles\.csv: row 1 names tile 'L001_satellite_50', but the embedding of row 1 "
        r"is of tile 'L000_satellite_50'") for label, extra in WITH_AND_WITHOUT_INDEX},
    **{f"localise/tiles.csv location ids swapped{label}": Case(
        "g2cl", _localise(_read("locations_swapped"), *extra),
        r"locations_swapped/tiles\.csv: row 1 \(tile 'L000_satellite_50'\): location_id 'L001' is not "
        r"the index's 'L000'") for label, extra in WITH_AND_WITHOUT_INDEX},
    "localise/index changed since the gallery": Case(
        "g2cl", _localise(_read("moved_gallery"), "--index", _read("moved")),
        r"moved_gallery: its tiles have changed in \S*moved since the gallery was built"),
    # --- checkpoints and weights files
    "evaluate/card tau nan": Case(
        "g2cl", _evaluate(model=_read("tau_nan.pt")),
        r"tau_nan\.pt: model card: tau must be a positive number, not nan"),
    "gallery build/card image size -3": Case(
        "g2cl", lambda w: ["gallery", "build", "--checkpoint", f"{w}/reads/size_negative.pt", "--index",
                           str(w / "small"), "--out", str(w / "o"), *G2],
        r"size_negative\.pt: model card: image_size must be a positive whole"),
    "export/card wider than the network": Case(
        "g2cl", lambda w: ["export", f"{w}/reads/wider_card.pt", "--out", str(w / "o.onnx")],
        r"wider_card\.pt: model card: embed_dim 64 is not the network's \(1280\)"),
    "train/--weights a pickle that runs code": Case(
        "g2cl", _train_weights(_read("evil_pickle.pt")),
        r"evil_pickle\.pt: not a readable weights file, damaged or of another kind \(not a pickle of tensors\)$"),
    "train/--weights a torch file of objects": Case(
        "g2cl", _train_weights(_read("evil_torch.pt")),
        r"evil_torch\.pt: not a readable weights file, .*Python objects besides tensors"),
    "train/--weights garbage": Case(
        "g2cl", _train_weights(_read("garbage.pth")), r"garbage\.pth: not a readable weights file"),
    "evaluate/checkpoint a torch file of objects": Case(
        "g2cl", _evaluate(model=_read("evil_torch.pt")),
        r"evil_torch\.pt: not a readable g2cl checkpoint, .*Python objects besides tensors"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_read_back(name, edited, monkeypatch):
    case = CASES[name]
    before = tree_state(edited)
    code, stderr, ended = run_case(case, edited, monkeypatch)
    assert_one_line(case, code, stderr, ended)
    assert "weights_only" not in stderr and "trusted" not in stderr  # torch's advice, never
    assert tree_state(edited) == before, "an input changed or something was left behind"


# --- what is valid still reads (no false positives) ---------------------------------------------


def test_valid_indexes_of_every_maker_read(edited):
    for dataset in ("small", "ds", "reads/moved"):
        index = read_index(edited / dataset)
        assert len(index.locations) and len(index.tiles)
    flights = make_dataset(edited.parent / "flights")  # a flight: frames 0..2, one second apart
    tiles = read_index(flights).tiles
    uav = tiles.index[tiles["platform"] == "uav"][:3]
    tiles.loc[uav, "sequence_id"] = "f:000"
    tiles.loc[uav, "frame"] = [0, 1, 2]
    tiles.loc[uav, "time_s"] = [0.0, 1.0, 1.0]  # two frames at one time: a burst, not a fault
    from geotiles.index import update_index

    update_index(flights, tiles=tiles)
    assert (read_index(flights).tiles["sequence_id"] == "f:000").sum() == 3
    edit_index(flights, "UPDATE tiles SET frame = 1 WHERE frame = 2")
    with pytest.raises(InputError, match=r"tiles\.frame: frame 1 of flight 'f:000' is numbered twice"):
        read_index(flights)
    edit_index(flights, "UPDATE tiles SET frame = 2, time_s = 0.5 WHERE frame = 1 AND time_s = 1.0 "
                        "AND fid = (SELECT max(fid) FROM tiles WHERE frame = 1)")
    with pytest.raises(InputError, match=r"frame 2 of flight 'f:000' is timed before the frame before it"):
        read_index(flights)


def test_an_index_written_before_the_optional_columns_reads(tmp_path):
    """An index whose tiles have only the columns the first version wrote: the rest are nulls."""
    dataset = make_dataset(tmp_path / "ds")
    tiles = pyogrio.read_dataframe(dataset / "index.gpkg", layer="tiles")
    first = tiles[["tile_id", "location_id", "platform", "scale", "epoch", "location", "geometry"]]
    pyogrio.write_dataframe(first, dataset / "index.gpkg", layer="tiles",
                            layer_options={"OVERWRITE": "YES"})
    index = read_index(dataset)
    assert index.tiles["heading_deg"].isna().all() and (index.tiles["sequence_id"] == "").all()
    edit_index(dataset, "ALTER TABLE tiles DROP COLUMN platform")
    with pytest.raises(InputError, match="tiles lacks the column platform, which every reader needs"):
        read_index(dataset)


def test_numbers_stored_as_text_or_blobs_are_found_in_every_layer_read_from_the_geopackage(tmp_path):
    """What GDAL reads as 0 (or as the number a text starts with): text and blobs in a number
    column, found by SQLite; a neighbour distance only where it reads as 0 m (validate.py)."""
    dataset = make_dataset(tmp_path / "ds")  # with its neighbours (k = 4)
    gpkg = dataset / "index.gpkg"
    shutil.copyfile(gpkg, tmp_path / "as_made.gpkg")
    for sql, problem in (
            ("UPDATE tiles SET scale = x'0102' WHERE tile_id = 'L002_satellite_50'",
             r"tiles\.scale: a blob of 2 bytes is not a number \(tile 'L002_satellite_50'\)"),
            ("UPDATE locations SET lat = '" + "x" * 300 + "' WHERE location_id = 'L001'",
             r"locations\.lat: the text 'x{40}\.\.\.' is not a number \(location 'L001'\)$"),
            ("UPDATE neighbour_sets SET distance_m_3 = '' WHERE location_id = 'L004'",
             r"neighbour_sets\.distance_m_3: the text '' is not a number \(location 'L004'\)")):
        shutil.copyfile(tmp_path / "as_made.gpkg", gpkg)
        edit_index(dataset, sql)
        with pytest.raises(InputError, match=problem):
            read_index(dataset)
    shutil.copyfile(tmp_path / "as_made.gpkg", gpkg)
    edit_index(dataset, "UPDATE neighbour_sets SET distance_m_3 = '12 m' WHERE location_id = 'L004'")
    assert 12.0 in read_index(dataset).neighbours["distance_m"].to_numpy()  # the documented limit
    shutil.copyfile(tmp_path / "as_made.gpkg", gpkg)  # a layer rewritten with lon as text: converted
    locations = pyogrio.read_dataframe(gpkg, layer="locations")
    pyogrio.write_dataframe(locations.assign(lon=locations["lon"].astype(str)), gpkg, layer="locations",
                            layer_options={"OVERWRITE": "YES"})
    assert read_index(dataset).locations["lon"].dtype == np.float64


def test_the_rows_digest_follows_values_not_layout():
    frame = pd.DataFrame({"tile_id": ["a", "bb", "ccc"], "lon": [1.0, -0.0, np.nan],
                          "scale": pd.array([50, None, 100], dtype="Int64")})
    digest = rows_digest(frame, ["tile_id", "lon", "scale"])
    wider = pd.concat([frame.iloc[:0], pd.DataFrame({"tile_id": ["x"], "lon": [9.0], "scale": [1]}),
                       frame], ignore_index=True).iloc[1:]  # a slice of a larger frame
    same = wider.assign(lon=wider["lon"].abs().where(wider["lon"] != 0, 0.0),
                        scale=wider["scale"].astype("float64"))
    assert rows_digest(same, ["tile_id", "lon", "scale"]) == digest
    for changed in (frame.assign(lon=[1.0, 0.0, 2.0]), frame.assign(tile_id=["a", "b", "bccc"]),
                    frame.iloc[::-1]):
        assert rows_digest(changed, ["tile_id", "lon", "scale"]) != digest


def test_a_valid_gallery_passes_its_checks_under_either_engine_and_in_float16(edited, tmp_path):
    from g2cl.deploy.engines import load_engine
    from g2cl.search.gallery import build_gallery
    from g2cl.search.map import SearchMap

    index = read_index(edited / "small")
    gallery = read_gallery(edited / "galleries" / "good")
    meta = gallery.meta
    assert meta["model_sha256"] == meta["model_card"]["checkpoint_sha256"]
    assert len(meta["index_digest"]) == 32
    for kind in ("torch", "onnx"):  # the ONNX export's embeddings are within 1e-5 of torch's
        engine = load_engine(edited / "models" / "good.pt", kind)
        assert len(SearchMap.from_gallery(gallery, engine, index).tiles) == meta["count"]
        assert len(SearchMap.from_gallery(gallery, engine).tiles) == meta["count"]
    half = tmp_path / "half"
    build_gallery(engine, index, half, float16=True)
    SearchMap.from_gallery(read_gallery(half), engine, index)


def test_an_onnx_file_whose_card_was_edited_apart_from_its_graph_is_refused(edited, tmp_path):
    import onnx

    from g2cl.deploy.export import export_onnx
    from g2cl.deploy.onnx import OnnxEncoder

    path = tmp_path / "encoder.onnx"
    export_onnx(edited / "models" / "good.pt", path)
    assert OnnxEncoder(path).card.image_size == 32
    model = onnx.load(path)
    for prop in model.metadata_props:
        if prop.key == "model_card":
            prop.value = json.dumps({**json.loads(prop.value), "image_size": 64})
    onnx.save(model, path)
    with pytest.raises(InputError, match=r"encoder\.onnx: model card: image_size 64 is not the graph's"):
        OnnxEncoder(path)


@pytest.mark.parametrize("order", ["as written", "shuffled"])
def test_the_id_checks_find_faults_whatever_the_row_order(order):
    """The checks' shortcuts (ids in order, a location's tiles together) against the plain
    lookups they stand for: the same faults found either way."""
    from geotiles.index.validate import check_locations, check_tiles

    ids = [f"r{r:04d}c{c:04d}" for r in range(30) for c in range(30)]
    locations = pd.DataFrame({"location_id": ids, "lon": 10.0, "lat": 45.0})
    tiles = pd.DataFrame({"tile_id": [f"{i}_s{s}" for i in ids for s in range(2)],
                          "location_id": np.repeat(ids, 2), "platform": "satellite"})
    for column in ("heading_deg", "altitude_m", "gsd_m", "lon", "lat", "nodata_fraction", "time_s"):
        tiles[column] = np.nan
    tiles["scale"], tiles["sequence_id"], tiles["frame"] = 1, "", pd.NA
    if order == "shuffled":
        locations = locations.sample(frac=1.0, random_state=0)
        tiles = tiles.sample(frac=1.0, random_state=0)
    known = check_locations(locations, Path("i.gpkg"))
    check_tiles(tiles, known, Path("i.gpkg"))
    twice = tiles.copy()
    twice.iloc[-1, twice.columns.get_loc("tile_id")] = twice["tile_id"].iloc[0]
    with pytest.raises(InputError, match=r"tiles\.tile_id: '\w+' appears more than once"):
        check_tiles(twice, known, Path("i.gpkg"))
    stray = tiles.copy()
    stray.iloc[700, stray.columns.get_loc("location_id")] = "r9999c9999"
    with pytest.raises(InputError, match=rf"'r9999c9999' is not in the locations layer "
                                         rf"\(tile '{stray['tile_id'].iloc[700]}'\)"):
        check_tiles(stray, known, Path("i.gpkg"))
    doubled = pd.concat([locations, locations.iloc[[5]]])
    with pytest.raises(InputError, match=r"locations\.location_id: '\w+' appears more than once"):
        check_locations(doubled, Path("i.gpkg"))
