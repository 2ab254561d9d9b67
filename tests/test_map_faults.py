"""Bad maps -> clear errors, at the moment the bad layer is used (issues 8 and 9).

Every bad map is the fixture town of test_maps.py written by the project's writer, then broken with sqlite3: a
layer dropped (a map from a tool that writes only some layers), a layer relabelled to a CRS its numbers are not in
(UTM metres declared EPSG:4326 reproject to infinite polygons that count as drivable everywhere), a geometry with
NaN/infinite coordinates. The table gives the error class, a message fragment and the query that hits the layer;
every message also names the file. A map holding only the scoring layers must answer the scoring queries exactly as
the full map does.
"""

from __future__ import annotations

import csv
import importlib
import pickle
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import shapely
from io_fixtures import write_dataset
from shapely.geometry import Polygon
from test_maps import VEGAS, X0, Y0, build_fixture_layers

from navsim_io.maps import (
    MapCrsError,
    MapFormatError,
    MapGeometryError,
    MapLayerMissing,
    SemanticMapLayer,
)
from navsim_io.maps.api import MapAPI
from navsim_io.maps.gpkg import encode_geometries
from navsim_io.maps.layers import LAYER_SCHEMAS, SCORING_TABLES
from navsim_io.maps.roots import resolve_gpkg_path
from navsim_io.maps.writer import write_gpkg, write_maps_root

L = SemanticMapLayer
UTM = 32611
ORIGIN = (X0, Y0)
NON_SCORING = [name for name in LAYER_SCHEMAS if name not in SCORING_TABLES and name != "traffic_lights"]


def _pt(x: float, y: float) -> tuple[float, float]:
    return (X0 + x, Y0 + y)


# ----------------------------------------------------------------------------------------------- corruptions

def drop(*layers):
    """Remove layers the way a writer that never made them would leave the file: no table, no registration."""
    def apply(connection):
        for layer in layers:
            connection.execute(f'DROP TABLE "{layer}"')
            connection.execute("DELETE FROM gpkg_geometry_columns WHERE table_name = ?", (layer,))
            connection.execute("DELETE FROM gpkg_contents WHERE table_name = ?", (layer,))
    return apply


def relabel(srs_id: int, *layers):
    """Declare another srs_id for layers without touching their numbers (the issue 9 mistake)."""
    def apply(connection):
        names = layers or [row[0] for row in connection.execute("SELECT table_name FROM gpkg_geometry_columns")]
        for layer in names:
            connection.execute("UPDATE gpkg_geometry_columns SET srs_id = ? WHERE table_name = ?", (srs_id, layer))
            connection.execute("UPDATE gpkg_contents SET srs_id = ? WHERE table_name = ?", (srs_id, layer))
    return apply


def set_geometry(layer: str, fid: int, geometry, srs_id: int = UTM):
    def apply(connection):
        blob = encode_geometries([geometry], srs_id)[0]
        connection.execute(f'UPDATE "{layer}" SET geom = ? WHERE fid = ?', (blob, fid))
    return apply


def lonlat_layer(layer: str, polygon_lonlat: Polygon):
    """Store a layer in EPSG:4326 (a correct label) with one polygon at the given lon/lat, all fids kept."""
    def apply(connection):
        relabel(4326, layer)(connection)
        blob = encode_geometries([polygon_lonlat], 4326)[0]
        connection.execute(f'UPDATE "{layer}" SET geom = ?', (blob,))
    return apply


def meta_crs(value: str):
    def apply(connection):
        connection.execute("UPDATE meta SET value = ? WHERE key = 'projectedCoordSystem'", (value,))
    return apply


def both(*corruptions):
    def apply(connection):
        for corruption in corruptions:
            corruption(connection)
    return apply


def nan_polygon() -> Polygon:
    with np.errstate(invalid="ignore"):
        return Polygon([_pt(-60, 0), _pt(-10, 0), (float("nan"), Y0 + 3), _pt(-60, 3)])


def inf_polygon() -> Polygon:
    return Polygon([_pt(-10, -10), (float("inf"), Y0 - 10), _pt(10, 10), _pt(-10, 10)])


def lonlat_box(lon: float, lat: float, size: float = 0.0002) -> Polygon:
    """A square whose first vertex is (lon, lat), the coordinate an error message quotes."""
    return Polygon([(lon, lat), (lon + size, lat), (lon + size, lat + size), (lon, lat + size)])


def broken_map(tmp_path: Path, corruption) -> Path:
    path = write_gpkg(tmp_path / "map.gpkg", build_fixture_layers(), crs_epsg=UTM)
    with sqlite3.connect(path) as connection:
        corruption(connection)
    connection.close()
    return path


TM_WITHOUT_AREA = "+proj=tmerc +lon_0=-117 +k=0.9996 +x_0=500000 +datum=WGS84 +units=m +no_defs"

# (case id, corruption, query on the opened MapAPI, error class, message fragments)
FAULTS = [
    # --- issue 8: missing layers fail when (and only when) a query needs them
    ("no-walkways", drop("walkways"), lambda a: a.get_proximal_map_objects(ORIGIN, 80.0, [L.WALKWAYS]),
     MapLayerMissing, ["layer 'walkways' is missing (map 'us-nv-las-vegas-strip'); it is needed for WALKWAYS map "
                       "objects. The file has the layers: lane_groups_polygons, "]),
    ("no-crosswalks", drop("crosswalks"), lambda a: a.get_distance_to_nearest_map_object(ORIGIN, L.CROSSWALK),
     MapLayerMissing, ["layer 'crosswalks' is missing", "for CROSSWALK map objects"]),
    ("no-stop-lines", drop("stop_polygons"), lambda a: a.get_map_object("503", L.LANE_CONNECTOR).stop_lines,
     MapLayerMissing, ["layer 'stop_polygons' is missing", "for STOP_LINE map objects"]),
    ("no-turn-stops", drop("stop_polygons"), lambda a: a.is_in_layer(_pt(-10.5, -6), L.TURN_STOP),
     MapLayerMissing, ["layer 'stop_polygons' is missing"]),
    ("no-boundaries", drop("boundaries"), lambda a: a.get_map_object("101", L.LANE).left_boundary,
     MapLayerMissing, ["layer 'boundaries' is missing", "left/right boundaries"]),
    ("no-road-segments", drop("road_segments"), lambda a: a.is_in_layer(_pt(-20, -2), L.DRIVABLE_AREA),
     MapLayerMissing, ["layer 'road_segments' is missing", "for is_in_layer(DRIVABLE_AREA)"]),
    ("no-carparks", drop("carpark_areas"), lambda a: a.get_drivable_area_map(ORIGIN, 30.0),
     MapLayerMissing, ["layer 'carpark_areas' is missing", "for CARPARK_AREA map objects"]),
    ("no-connector-polygons", drop("gen_lane_connectors_scaled_width_polygons"),
     lambda a: a.get_drivable_area_map(ORIGIN, 30.0),
     MapLayerMissing, ["layer 'gen_lane_connectors_scaled_width_polygons' is missing", "lane connector polygons"]),
    ("no-baselines", drop("baseline_paths"), lambda a: a.get_map_object("101", L.LANE).baseline_path,
     MapLayerMissing, ["layer 'baseline_paths' is missing", "baseline paths of lanes"]),
    ("no-roadblocks", drop("lane_groups_polygons"), lambda a: a.get_map_object("101", L.LANE).parent,
     MapLayerMissing, ["layer 'lane_groups_polygons' is missing", "The file has the layers: intersections,"]),
    ("no-meta", drop("meta"), lambda a: a, MapLayerMissing,
     ["layer 'meta' is missing (it holds projectedCoordSystem)"]),
    # --- issue 9: numbers that do not fit the declared CRS
    ("utm-labelled-4326-intersections", relabel(4326, "intersections"),
     lambda a: a.get_drivable_area_map(ORIGIN, 30.0), MapCrsError,
     ["layer 'intersections' declares srs_id 4326 = EPSG:4326, a geographic CRS",
      "fid 600 has the coordinate (664010, 3998990)", "is not a longitude/latitude",
      "UPDATE gpkg_geometry_columns SET srs_id = 32611 WHERE table_name = 'intersections'", "gpkg_contents"]),
    ("utm-labelled-4326-everything", relabel(4326), lambda a: a.get_drivable_area_map(ORIGIN, 30.0), MapCrsError,
     ["layer 'lane_groups_polygons' declares srs_id 4326 = EPSG:4326", "fid 100 has the coordinate (663940,",
      "the numbers look like projected metres", "EPSG:32611 (meta.projectedCoordSystem)"]),
    ("utm-labelled-4326-lanes", relabel(4326, "lanes_polygons"),
     lambda a: a.get_proximal_map_objects(ORIGIN, 30.0, [L.LANE]), MapCrsError,
     ["layer 'lanes_polygons' declares srs_id 4326", "fid 101 has the coordinate"]),
    ("lonlat-axes-swapped", lonlat_layer("carpark_areas", lonlat_box(36.12, -115.17)),
     lambda a: a.get_drivable_area_map(ORIGIN, 30.0), MapCrsError,
     ["layer 'carpark_areas' declares srs_id 4326", "(36.12, -115.17)", "is not a longitude/latitude",
      "x and y look swapped"]),
    ("lonlat-outside-utm-zone", lonlat_layer("carpark_areas", lonlat_box(10.0, 36.12)),
     lambda a: a.is_in_layer(ORIGIN, L.CARPARK_AREA), MapCrsError,
     ["fid 803 has the coordinate (10, 36.12)", "not swapped",
      "lies 124.0 degrees outside the area of use of the map's projected CRS EPSG:32611 (lon -120..-114, lat 0..84"]),
    ("lonlat-reprojects-to-infinity", both(meta_crs(TM_WITHOUT_AREA), lonlat_layer("walkways", lonlat_box(-27, 0))),
     lambda a: a.get_proximal_map_objects(ORIGIN, 10.0, [L.WALKWAYS]), MapCrsError,
     ["layer 'walkways' declares srs_id 4326", "fid 802 has the coordinate (-27, 0)",
      "becomes (inf, inf) when reprojected to +proj=tmerc"]),
    ("srs-id-undefined", relabel(0, "crosswalks"), lambda a: a.get_map_object("801", L.CROSSWALK), MapCrsError,
     ["layer 'crosswalks' has srs_id 0, which is not a defined CRS"]),
    # --- non-finite geometry never reaches a query
    ("nan-in-walkway", set_geometry("walkways", 802, nan_polygon()),
     lambda a: a.get_proximal_map_objects(ORIGIN, 80.0, [L.WALKWAYS]), MapGeometryError,
     ["layer 'walkways', fid 802: column 'geom' holds the non-finite coordinate (nan, 3999003.0)"]),
    ("inf-in-intersection", set_geometry("intersections", 600, inf_polygon()),
     lambda a: a.get_drivable_area_map(ORIGIN, 30.0), MapGeometryError,
     ["layer 'intersections', fid 600: column 'geom' holds the non-finite coordinate (inf, 3998990.0)"]),
    ("inf-in-lane-lonlat", both(lonlat_layer("lanes_polygons", lonlat_box(-115.17, 36.12)),
                               set_geometry("lanes_polygons", 102,
                                            Polygon([(-115.17, 36.12), (float("inf"), 36.12), (-115.17, 36.2)]),
                                            4326)),
     lambda a: a.get_proximal_map_objects(ORIGIN, 30.0, [L.LANE]), MapGeometryError,
     ["layer 'lanes_polygons', fid 102: column 'geom' holds the non-finite coordinate (inf, 36.12)"]),
]


@pytest.mark.parametrize("corruption, query, error_class, fragments",
                         [case[1:] for case in FAULTS], ids=[case[0] for case in FAULTS])
def test_bad_map_gives_a_clear_error_at_first_use(tmp_path, corruption, query, error_class, fragments):
    path = broken_map(tmp_path, corruption)
    with pytest.raises(error_class) as raised:
        query(MapAPI(path, VEGAS))
    message = str(raised.value)
    assert isinstance(raised.value, MapFormatError) and message.startswith(f"{path}: layer '")
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    assert raised.value.path == path and raised.value.layer in message
    again = pickle.loads(pickle.dumps(raised.value))  # process pools send errors back pickled
    assert type(again) is error_class and str(again) == message and again.layer == raised.value.layer


# ----------------------------------------------------------------------------------------------- issue 8

SCORING_QUERY_LAYERS = [L.LANE, L.LANE_CONNECTOR, L.ROADBLOCK, L.ROADBLOCK_CONNECTOR, L.INTERSECTION,
                        L.CARPARK_AREA]


def _answers(api: MapAPI) -> list:
    """What scoring asks of a map, as comparable values (ids and polygon WKB)."""
    out = []
    for point in np.random.default_rng(0).uniform(-70, 70, size=(60, 2)) + ORIGIN:
        proximal = api.get_proximal_map_objects(point, 6.0, SCORING_QUERY_LAYERS)
        out.append({layer: [o.id for o in objects] for layer, objects in proximal.items()})
        out.append([(e.id, e.layer, shapely.to_wkb(e.polygon)) for e in api.get_drivable_area_map(point, 25.0)])
        out.append([(e.id, shapely.to_wkb(e.polygon)) for e in api.get_proximal_lane_polygons(point, 6.0)])
        out.append([api.get_distance_to_nearest_map_object(point, layer) for layer in SCORING_QUERY_LAYERS])
        out.append([api.is_in_layer(point, layer) for layer in (L.LANE, L.LANE_CONNECTOR, L.INTERSECTION)])
    for lane in api.get_map_objects(L.LANE) + api.get_map_objects(L.LANE_CONNECTOR):
        out.append((lane.id, lane.baseline_path.tobytes(), lane.parent.id, lane.speed_limit_mps,
                    [e.id for e in lane.incoming_edges], [e.id for e in lane.outgoing_edges],
                    shapely.to_wkb(lane.polygon)))
    for block in api.get_map_objects(L.ROADBLOCK) + api.get_map_objects(L.ROADBLOCK_CONNECTOR):
        out.append((block.id, [e.id for e in block.interior_edges], [e.id for e in block.incoming_edges],
                    [e.id for e in block.outgoing_edges]))
    out.append([c.id for c in api.get_traffic_light_lane_connectors()])
    return out


def test_scoring_layers_only_map_answers_scoring_queries_like_the_full_map(tmp_path):
    full = MapAPI(write_gpkg(tmp_path / "full" / "map.gpkg", build_fixture_layers(), crs_epsg=UTM), VEGAS)
    (tmp_path / "scoring").mkdir()
    path = broken_map(tmp_path / "scoring", drop(*NON_SCORING))
    scoring = MapAPI(path, VEGAS)
    assert not any(scoring.has_layer(name) for name in NON_SCORING)
    assert _answers(scoring) == _answers(full)
    assert scoring.check_layers() == [] and full.check_layers() == []
    absent = [(lambda a: a.get_proximal_map_objects(ORIGIN, 30.0, [L.WALKWAYS]), "walkways"),
              (lambda a: a.get_proximal_map_objects(ORIGIN, 30.0, [L.CROSSWALK]), "crosswalks"),
              (lambda a: a.get_map_object("503", L.LANE_CONNECTOR).stop_lines, "stop_polygons"),
              (lambda a: a.get_map_object("101", L.LANE).right_boundary, "boundaries"),
              (lambda a: a.is_in_layer(ORIGIN, L.DRIVABLE_AREA), "road_segments")]
    for query, layer in absent:
        with pytest.raises(MapLayerMissing, match=rf"^{path}: layer '{layer}' is missing") as raised:
            query(scoring)
        assert raised.value.layer == layer
    assert _answers(scoring) == _answers(full)  # a failed query leaves the map usable


def test_a_layer_is_read_and_validated_only_when_used(tmp_path):
    path = broken_map(tmp_path, both(relabel(4326, "walkways"), drop("crosswalks")))
    api = MapAPI(path, VEGAS)  # opening reads neither layer
    assert api._tables == {}
    lanes = api.get_proximal_map_objects(_pt(-20, -2), 5.0, [L.LANE, L.ROADBLOCK])
    assert [o.id for o in lanes[L.LANE]] == ["101", "102"] and set(api._tables) == {"lanes_polygons",
                                                                                  "lane_groups_polygons"}
    for _ in range(2):  # the failure is kept and raised again, the layer is not re-read
        with pytest.raises(MapCrsError, match="layer 'walkways' declares srs_id 4326"):
            api.get_proximal_map_objects(ORIGIN, 80.0, [L.WALKWAYS])
    assert set(api._failed) == {"walkways"}
    table = api._table("lanes_polygons")
    api.get_proximal_map_objects(ORIGIN, 80.0, [L.LANE])
    assert api._table("lanes_polygons") is table  # reads stay cached
    errors = api.check_layers()
    assert [(type(e), e.layer) for e in errors] == [(MapCrsError, "walkways")]  # crosswalks is not required
    errors = api.check_layers(required=("crosswalks",))
    assert [(type(e), e.layer) for e in errors] == [(MapLayerMissing, "crosswalks"), (MapCrsError, "walkways")]


def test_writer_refuses_non_finite_geometry(tmp_path):
    layers = build_fixture_layers()
    layers["walkways"][0]["geometry"] = nan_polygon()
    with pytest.raises(MapGeometryError, match=r"layer 'walkways', record 0 \(fid 802\): geometry has a NaN"):
        write_gpkg(tmp_path / "map.gpkg", layers, crs_epsg=UTM)


def test_correct_lonlat_layer_still_reads(tmp_path):
    corner = (-115.17, 36.12)
    path = broken_map(tmp_path, lonlat_layer("carpark_areas", lonlat_box(*corner)))
    polygon = MapAPI(path, VEGAS).get_map_object("803", L.CARPARK_AREA).polygon
    assert np.isfinite(shapely.get_coordinates(polygon)).all()
    assert 664_000 < polygon.bounds[0] < 665_000 and 3_998_000 < polygon.bounds[1] < 4_000_000


# ----------------------------------------------------------------------------------------------- check_dataset

def _check_dataset_module():
    return importlib.import_module("tools.check_dataset")


@pytest.mark.parametrize("corruption, fragments", [
    (relabel(4326, "intersections"), ["layer 'intersections' declares srs_id 4326 = EPSG:4326",
                                      "SET srs_id = 32611 WHERE table_name = 'intersections'"]),
    (drop("carpark_areas"), ["layer 'carpark_areas' is missing"]),
    (set_geometry("walkways", 802, nan_polygon()), ["layer 'walkways', fid 802: column 'geom' holds the non-finite"]),
    (drop(*NON_SCORING), []),  # a map with only the scoring layers passes
], ids=["mislabelled-crs", "missing-scoring-layer", "non-finite", "scoring-layers-only"])
def test_check_dataset_reports_map_layer_problems(tmp_path, corruption, fragments):
    write_maps_root(tmp_path / "maps", {VEGAS: build_fixture_layers()})
    with sqlite3.connect(resolve_gpkg_path(tmp_path / "maps", VEGAS)) as connection:
        corruption(connection)
    connection.close()
    write_dataset(tmp_path, split="test", num_logs=1, num_frames=14, roadblock_ids=("100", "510"))
    report = tmp_path / "report.csv"
    code = _check_dataset_module().main([f"data_root={tmp_path}", f"report={report}", "data_split=test",
                                         "sensors=none"])
    with open(report) as f:
        rows = list(csv.DictReader(f))
    if not fragments:
        assert code == 0 and [r["status"] for r in rows] == ["ok"], rows
        return
    assert code == 1 and [r["status"] for r in rows] == ["map"]
    assert "map 'us-nv-las-vegas-strip' has bad layers: " in rows[0]["problems"]
    for fragment in fragments:
        assert fragment in rows[0]["problems"]
