"""The results GeoPackage read back with geopandas, the plots, and all-or-nothing writing."""

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pytest
from PIL import Image
from shapely.geometry import box

from g2cl.evaluation.plots import plot_error_cdf, plot_error_map, plot_recall_curve
from g2cl.evaluation.results import results_layers, write_results_gpkg
from geotiles.geodesy import haversine_m


def predictions_table():
    return pd.DataFrame({
        "query_id": ["q1", "q2"],
        "location_id": ["L1", "L2"],
        "altitude_m": [80.0, np.nan],
        "true_lon": [7.0, 7.001],
        "true_lat": [45.0, 45.0005],
        "lon": [7.0001, 7.001],
        "lat": [45.0, 45.0004],
        "top1_tile_id": ["s1", "s3"],
        "top1_location_id": ["L1", "L3"],
        "top1_lon": [7.0, 7.002],
        "top1_lat": [45.0, 45.0],
        "error_m": [7.86, 11.1],
        "top1_error_m": [0.0, 95.0],
        "true_rank": pd.array([1, pd.NA], dtype="Int64"),
        "confidence": [0.9, 0.4],
    })


def gallery_table():
    return gpd.GeoDataFrame({
        "tile_id": ["s1", "s3"], "location_id": ["L1", "L3"], "scale": pd.array([50, 100]),
        "epoch": ["2020", "2022"], "lon": [7.0, 7.002], "lat": [45.0, 45.0],
        "location": ["a.tif", "b.tif"], "platform": ["satellite", "satellite"],
    }, geometry=[box(6.9995, 44.9995, 7.0005, 45.0005), box(7.0015, 44.999, 7.0025, 45.001)],
        crs="EPSG:4326")


def test_results_gpkg_holds_the_four_layers_a_gis_reads(tmp_path):
    path = tmp_path / "results.gpkg"
    predictions, gallery = predictions_table(), gallery_table()
    write_results_gpkg(results_layers(predictions, gallery), path)
    assert {name for name, _ in pyogrio.list_layers(path)} == {"queries", "predictions",
                                                               "errors", "gallery", "layer_styles"}
    queries = gpd.read_file(path, layer="queries")
    assert queries.crs.to_epsg() == 4326
    np.testing.assert_allclose(np.c_[queries.geometry.x, queries.geometry.y],
                               predictions[["true_lon", "true_lat"]])
    estimates = gpd.read_file(path, layer="predictions")
    np.testing.assert_allclose(np.c_[estimates.geometry.x, estimates.geometry.y],
                               predictions[["lon", "lat"]])
    assert estimates["error_m"].tolist() == [7.86, 11.1]
    assert estimates["confidence"].tolist() == [0.9, 0.4]
    assert estimates["true_rank"].iloc[0] == 1 and pd.isna(estimates["true_rank"].iloc[1])
    errors = gpd.read_file(path, layer="errors")
    for line, row in zip(errors.geometry, predictions.itertuples()):
        assert line.coords[0] == (row.true_lon, row.true_lat)
        assert line.coords[-1] == (row.lon, row.lat)
    tiles = gpd.read_file(path, layer="gallery")
    assert tiles["tile_id"].tolist() == ["s1", "s3"]
    assert all(a.equals(b) for a, b in zip(tiles.geometry, gallery.geometry))


def test_results_layers_refuse_an_incomplete_table():
    with pytest.raises(ValueError, match="confidence"):
        results_layers(predictions_table().drop(columns="confidence"), gallery_table())


def test_plots_are_png_images(tmp_path):
    predictions = predictions_table()
    plot_error_map(tmp_path / "map.png", predictions, gallery_table())  # no images: outlines
    plot_error_cdf(tmp_path / "cdf.png", {"refined": predictions["error_m"].to_numpy()})
    plot_recall_curve(tmp_path / "recall.png", {1: 0.5, 5: 0.75, 10: 1.0})
    for name in ("map.png", "cdf.png", "recall.png"):
        with Image.open(tmp_path / name) as image:
            assert image.format == "PNG" and image.size[0] > 100


def _share_near(pixels: np.ndarray, colour) -> np.ndarray:
    return (np.abs(pixels.astype(int) - colour).max(axis=-1) < 40)


def test_error_map_draws_the_tiles_under_the_top1_estimates(tmp_path):
    # two 100 m tiles side by side (blue west, yellow east) and a larger scale in red on top
    # of both, which the map must leave out: it shows the smallest scale
    colours = {"west.jpg": (20, 40, 230), "east.jpg": (235, 220, 30), "big.jpg": (230, 20, 20)}
    for name, colour in colours.items():
        Image.new("RGB", (64, 64), colour).save(tmp_path / name, quality=95)
    dlon, dlat = 100 / (111_195 * np.cos(np.radians(45))), 100 / 111_195
    gallery = gpd.GeoDataFrame({
        "tile_id": ["w", "e", "b"], "location_id": ["L1", "L2", "L1"], "scale": [0, 0, 1],
        "epoch": ["2020"] * 3, "location": ["west.jpg", "east.jpg", "big.jpg"],
    }, geometry=[box(7.0 - dlon, 45.0, 7.0, 45.0 + dlat), box(7.0, 45.0, 7.0 + dlon, 45.0 + dlat),
                 box(7.0 - dlon, 45.0, 7.0 + dlon, 45.0 + dlat)], crs="EPSG:4326")
    true_lon, true_lat = [7.0 - dlon / 2, 7.0 + dlon / 2], [45.0 + dlat / 4, 45.0 + 3 * dlat / 4]
    top1_lon, top1_lat = [7.0 - dlon / 3, 7.0 + dlon / 4], [45.0 + dlat / 2] * 2
    predictions = predictions_table().assign(
        true_lon=true_lon, true_lat=true_lat, top1_lon=top1_lon, top1_lat=top1_lat,
        top1_error_m=haversine_m(true_lon, true_lat, top1_lon, top1_lat))
    plot_error_map(tmp_path / "map.png", predictions, gallery, image_path=tmp_path.joinpath)
    plot_error_map(tmp_path / "bare.png", predictions, gallery)
    with Image.open(tmp_path / "map.png") as image:
        assert image.format == "PNG"
        pixels = np.asarray(image.convert("RGB"))
    west, east = _share_near(pixels, colours["west.jpg"]), _share_near(pixels, colours["east.jpg"])
    # each tile fills most of its half of the plot area (a third of the figure or so)
    assert west.mean() > 0.08 and east.mean() > 0.08
    assert np.argwhere(west)[:, 1].mean() < np.argwhere(east)[:, 1].mean()  # west is west
    assert _share_near(pixels, colours["big.jpg"]).mean() < 0.002  # the other scale is not drawn
    with Image.open(tmp_path / "bare.png") as image:  # without images: no imagery, outlines
        bare = np.asarray(image.convert("RGB"))
    assert _share_near(bare, colours["west.jpg"]).mean() < 0.002


def test_results_gpkg_carries_a_qgis_style_for_each_layer(tmp_path):
    """QGIS reads layer_styles: one default style a layer, valid QML whose symbol kind fits the
    layer's geometry (points, lines, polygons)."""
    import xml.etree.ElementTree as ElementTree

    from g2cl.evaluation.results import LAYER_STYLES, write_layer_styles

    path = tmp_path / "r.gpkg"
    points = gpd.GeoDataFrame({"a": [1]}, geometry=gpd.points_from_xy([0.0], [0.0]), crs="EPSG:4326")
    pyogrio.write_dataframe(points, path, layer="queries", driver="GPKG")
    write_layer_styles(path, LAYER_STYLES)
    styles = pyogrio.read_dataframe(path, layer="layer_styles", read_geometry=False)
    assert sorted(styles["f_table_name"]) == sorted(LAYER_STYLES)
    assert styles["useAsDefault"].all() and (styles["f_geometry_column"] == "geom").all()
    expected = {"queries": "marker", "predictions": "marker", "registered": "marker",
                "errors": "line", "gallery": "fill"}
    for row in styles.itertuples():
        symbol = ElementTree.fromstring(row.styleQML.split(">", 1)[1]).find(".//symbol")
        assert symbol.get("type") == expected[row.f_table_name]
    assert pyogrio.read_info(path, layer="queries")["geometry_name"] == "geom"
