"""Maps: writer rules, reader (own and foreign GeoPackages), maps root, MapAPI queries and lane graph.

The fixture town (local metres, shifted by a Las Vegas-like UTM offset):

    north arm: lane 301 (northbound, x=2), lane group 300                     y
                         |                                                  ^
    walkway 802 (y 0..3) |                                                  |
    west arm, group 100  | intersection 600 [-10,10]^2 | east arm, group 200 +--> x
      lane 101 (y=-2) ---+--- connector 501 straight ---+--- lane 201
      lane 102 (y=-6) ---+--- connector 502 straight ---+--- lane 202
                          101 -> 301: connector 503 (left turn, traffic light, stop line 701)
                          102 -> 401: connector 504 (right turn); lane 401 southbound (x=-2), group 400
    crosswalk 801 on the west arm x -14..-11, carpark 803 at x -60..-30, y -30..-14
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import struct
import subprocess
import sys

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon, box

from navsim_io.maps import MapFormatError, MapLayerMissing, SemanticMapLayer, get_map_api
from navsim_io.maps.api import MapAPI
from navsim_io.maps.gpkg import GeoPackage
from navsim_io.maps.roots import MAP_LOCATIONS, resolve_gpkg_path
from navsim_io.maps.writer import write_gpkg, write_maps_root

L = SemanticMapLayer
X0, Y0 = 664_000.0, 3_999_000.0
HALF_WIDTH = 2.0


def _pt(x: float, y: float) -> tuple[float, float]:
    return (X0 + x, Y0 + y)


def _line(*points) -> LineString:
    return LineString([_pt(x, y) for x, y in points])


def _bezier(p0, p1, p2, n: int = 9) -> LineString:
    t = np.linspace(0.0, 1.0, n)[:, None]
    p0, p1, p2 = (np.array(p) for p in (p0, p1, p2))
    curve = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2
    return _line(*curve)


def _box(x0, y0, x1, y1) -> Polygon:
    return box(*_pt(x0, y0), *_pt(x1, y1))


def build_fixture_layers() -> dict[str, list[dict]]:
    intersection = _box(-10, -10, 10, 10)
    lanes = {  # fid: (group, index, baseline, speed)
        101: (100, 0, _line((-60, -2), (-10, -2)), 13.41),
        102: (100, 1, _line((-60, -6), (-10, -6)), 13.41),
        201: (200, 0, _line((10, -2), (60, -2)), 15.65),
        202: (200, 1, _line((10, -6), (60, -6)), None),
        301: (300, 0, _line((2, 10), (2, 60)), 11.0),
        401: (400, 0, _line((-2, -10), (-2, -60)), 11.0),
    }
    connectors = {  # fid: (exit lane, entry lane, group connector, baseline, stop lines)
        501: (101, 201, 510, _line((-10, -2), (10, -2)), [701]),
        502: (102, 202, 510, _line((-10, -6), (10, -6)), []),
        503: (101, 301, 520, _bezier((-10, -2), (2, -2), (2, 10)), [701]),
        504: (102, 401, 530, _bezier((-10, -6), (-2, -6), (-2, -10)), []),
    }
    layers: dict[str, list[dict]] = {name: [] for name in (
        "lane_groups_polygons", "intersections", "lane_group_connectors", "boundaries", "lanes_polygons",
        "stop_polygons", "lane_connectors", "gen_lane_connectors_scaled_width_polygons", "baseline_paths",
        "crosswalks", "walkways", "carpark_areas", "road_segments")}
    boundary_fid = 1000
    baseline_fid = 2000

    def boundaries_of(line: LineString) -> tuple[int, int]:
        nonlocal boundary_fid
        fids = []
        for offset in (HALF_WIDTH, -HALF_WIDTH):  # positive offset = left of the driving direction
            boundary_fid += 1
            layers["boundaries"].append({"fid": boundary_fid, "geometry": line.offset_curve(offset),
                                         "boundary_type_fid": 2})
            fids.append(boundary_fid)
        return fids[0], fids[1]

    def add_baseline(line: LineString, key: str, fid: int) -> None:
        nonlocal baseline_fid
        baseline_fid += 1
        layers["baseline_paths"].append({"fid": baseline_fid, key: fid, "geometry": line})

    group_lanes: dict[int, list[Polygon]] = {}
    for fid, (group, index, line, speed) in lanes.items():
        left, right = boundaries_of(line)
        polygon = line.buffer(HALF_WIDTH, cap_style="flat")
        group_lanes.setdefault(group, []).append(polygon)
        layers["lanes_polygons"].append({"fid": fid, "lane_group_fid": group, "lane_index": index,
                                         "left_boundary_fid": left, "right_boundary_fid": right,
                                         "speed_limit_mps": speed, "geometry": polygon})
        add_baseline(line, "lane_fid", fid)
    for group, polygons in group_lanes.items():
        layers["lane_groups_polygons"].append({"fid": group, "geometry": shapely.union_all(polygons).envelope})
    layers["intersections"].append({"fid": 600, "geometry": intersection})
    group_connector_polygons: dict[int, list[Polygon]] = {}
    for fid, (exit_lane, entry_lane, group_connector, line, stops) in connectors.items():
        left, right = boundaries_of(line)
        polygon = line.buffer(HALF_WIDTH, cap_style="flat")
        group_connector_polygons.setdefault(group_connector, []).append(polygon)
        layers["lane_connectors"].append({"fid": fid, "exit_lane_fid": exit_lane, "entry_lane_fid": entry_lane,
                                          "lane_group_connector_fid": group_connector,
                                          "traffic_light_stop_line_fids": stops, "speed_limit_mps": 8.0})
        layers["gen_lane_connectors_scaled_width_polygons"].append(
            {"fid": fid + 50, "lane_connector_fid": fid, "left_boundary_fid": left, "right_boundary_fid": right,
             "geometry": polygon})
        add_baseline(line, "lane_connector_fid", fid)
    ends = {510: (100, 200), 520: (100, 300), 530: (100, 400)}
    for fid, polygons in group_connector_polygons.items():
        area = shapely.union_all(polygons).convex_hull.intersection(intersection)
        layers["lane_group_connectors"].append({"fid": fid, "from_lane_group_fid": ends[fid][0],
                                                "to_lane_group_fid": ends[fid][1], "intersection_fid": 600,
                                                "geometry": area})
    layers["stop_polygons"].append({"fid": 701, "stop_polygon_type_fid": 2, "geometry": _box(-11, -4, -10, 0)})
    layers["stop_polygons"].append({"fid": 702, "stop_polygon_type_fid": 3, "geometry": _box(-11, -8, -10, -4)})
    layers["crosswalks"].append({"fid": 801, "geometry": _box(-14, -8, -11, 0)})
    layers["walkways"].append({"fid": 802, "geometry": _box(-60, 0, -10, 3)})
    layers["carpark_areas"].append({"fid": 803, "geometry": _box(-60, -30, -30, -14)})
    layers["road_segments"].append({"fid": 804, "geometry": _box(-60, -8, -10, 0)})
    return layers


VEGAS = "us-nv-las-vegas-strip"


@pytest.fixture(scope="module")
def maps_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("maps")
    write_maps_root(root, {VEGAS: build_fixture_layers()}, version="9.15.1915")
    return root


@pytest.fixture(scope="module")
def api(maps_root) -> MapAPI:
    return get_map_api(maps_root, VEGAS)


def _ids(objects) -> list[str]:
    return [o.id for o in objects]


# ----------------------------------------------------------------------------------------------- writer / layout

def test_round_trip_identical_content(maps_root):
    layers = build_fixture_layers()
    gpkg = GeoPackage(resolve_gpkg_path(maps_root, VEGAS))
    assert gpkg.meta() == {"projectedCoordSystem": "epsg:32611", "geographicCoordSystem": "epsg:4326"}
    for name, records in layers.items():
        read = gpkg.read_layer(name)
        assert read.fids == [str(r["fid"]) for r in records], name
        for record, geometry in zip(records, read.geometries):
            expected = record.get("geometry")
            if name == "lane_connectors":  # the writer defaults the connector line to its baseline
                expected = next(b["geometry"] for b in layers["baseline_paths"]
                                if b.get("lane_connector_fid") == record["fid"])
            assert shapely.equals_exact(geometry, expected, tolerance=0.0), (name, record["fid"])
        for column, values in read.columns.items():
            for record, value in zip(records, values):
                given = record.get(column)
                if column == "traffic_light_stop_line_fids":
                    given = ",".join(str(v) for v in given)
                elif column == "lane_fid" and name == "lanes_polygons":
                    given = record["fid"]
                assert value == given, (name, record["fid"], column)
    lanes = gpkg.read_layer("lanes_polygons")
    assert set(lanes.columns) == {"lane_fid", "lane_group_fid", "lane_index", "left_boundary_fid",
                                  "right_boundary_fid", "speed_limit_mps"}
    assert gpkg.read_layer("generic_drivable_areas").fids == []  # mandatory layer written empty
    assert not gpkg.has_layer("traffic_lights")


def test_gpkg_tables_follow_the_geopackage_spec(maps_root):
    path = resolve_gpkg_path(maps_root, VEGAS)
    with sqlite3.connect(path) as connection:
        assert connection.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
        srs = {row[0]: row[1:] for row in connection.execute(
            "SELECT srs_id, organization, organization_coordsys_id FROM gpkg_spatial_ref_sys")}
        assert srs == {-1: ("NONE", -1), 0: ("NONE", 0), 4326: ("EPSG", 4326), 32611: ("EPSG", 32611)}
        geometry_columns = dict(connection.execute("SELECT table_name, geometry_type_name FROM gpkg_geometry_columns"))
        assert geometry_columns["lanes_polygons"] == "POLYGON" and geometry_columns["baseline_paths"] == "LINESTRING"
        assert len(geometry_columns) == 14
        contents = {row[0]: row[1:] for row in connection.execute(
            "SELECT table_name, data_type, min_x, min_y, max_x, max_y, srs_id FROM gpkg_contents")}
        assert contents["meta"][0] == "attributes"
        assert contents["intersections"] == ("features", X0 - 10, Y0 - 10, X0 + 10, Y0 + 10, 32611)
        types = {row[1]: row[2] for row in connection.execute('PRAGMA table_info("lanes_polygons")')}
        assert types["fid"] == "INTEGER" and types["lane_group_fid"] == "INTEGER" and types["speed_limit_mps"] == "REAL"
        blob = connection.execute("SELECT geom FROM intersections").fetchone()[0]
    assert blob[:4] == b"GP\x00\x03" and struct.unpack("<i", blob[4:8])[0] == 32611  # xy envelope, like GDAL
    assert struct.unpack("<4d", blob[8:40]) == (X0 - 10, X0 + 10, Y0 - 10, Y0 + 10)


def test_writer_is_deterministic(tmp_path):
    first, second = tmp_path / "a" / "map.gpkg", tmp_path / "b" / "map.gpkg"
    write_gpkg(first, build_fixture_layers(), crs_epsg=32611)
    write_gpkg(second, build_fixture_layers(), crs_epsg=32611)
    assert first.read_bytes() == second.read_bytes()
    assert not list(tmp_path.rglob("*.tmp"))


def test_maps_root_layout_and_stubs(maps_root):
    metadata = json.loads((maps_root / "nuplan-maps-v1.0.json").read_text())
    assert metadata == {location: {"version": "9.15.1915", "layers": {}} for location in MAP_LOCATIONS}
    assert (maps_root / ".maplocks").is_dir()
    for location in MAP_LOCATIONS:
        path = maps_root / location / "9.15.1915" / "map.gpkg"
        gpkg = GeoPackage(path)
        assert gpkg.read_layer("lane_connectors").geometries.size == (4 if location == VEGAS else 0)
        assert gpkg.projected_crs().epsg == {"sg-one-north": 32648, "us-ma-boston": 32619, VEGAS: 32611,
                                             "us-pa-pittsburgh-hazelwood": 32617}[location]
    assert get_map_api(maps_root, "las_vegas") is get_map_api(maps_root, VEGAS + ".gpkg")  # alias, cached
    with pytest.raises(MapFormatError, match="unknown map name 'boston'"):
        get_map_api(maps_root, "boston")
    stub = get_map_api(maps_root, "sg-one-north")  # a stub opens, as in the devkit: layers are read on use
    assert stub.get_proximal_map_objects(_pt(0, 0), 50.0, [L.LANE_CONNECTOR]) == {L.LANE_CONNECTOR: []}
    missing = r"sg-one-north/9.15.1915/map.gpkg: layer 'lane_groups_polygons' is missing \(map 'sg-one-north'\)"
    with pytest.raises(MapLayerMissing, match=missing):
        stub.get_map_object("100", L.ROADBLOCK)
    assert [error.layer for error in stub.check_layers()] == [
        "lane_groups_polygons", "lane_group_connectors", "lanes_polygons",
        "gen_lane_connectors_scaled_width_polygons", "baseline_paths", "intersections", "carpark_areas"]


def test_map_api_cache_follows_the_file(tmp_path):
    write_maps_root(tmp_path, {VEGAS: build_fixture_layers()})
    first = get_map_api(tmp_path, VEGAS)
    assert get_map_api(tmp_path, VEGAS) is first
    layers = build_fixture_layers()
    layers["walkways"][0]["geometry"] = _box(-60, 0, -10, 4)
    path = write_gpkg(resolve_gpkg_path(tmp_path, VEGAS), layers, crs_epsg=32611)
    os.utime(path, ns=(os.stat(path).st_mtime_ns + 10**9,) * 2)  # a rewrite within the same clock tick
    second = get_map_api(tmp_path, VEGAS)
    assert second is not first and second.get_map_object("802", L.WALKWAYS).polygon.area == 200


def test_pyproj_is_only_imported_to_reproject(maps_root):
    code = (
        "import sys\n"
        "from navsim_io.maps import SemanticMapLayer, get_map_api\n"
        f"api = get_map_api({str(maps_root)!r}, {VEGAS!r})\n"
        f"assert api.get_proximal_map_objects(({X0}, {Y0}), 50, [SemanticMapLayer.LANE])[SemanticMapLayer.LANE]\n"
        "assert 'pyproj' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_version_and_files_are_named(tmp_path):
    write_maps_root(tmp_path, {})
    (tmp_path / "nuplan-maps-v1.0.json").write_text(json.dumps({VEGAS: {"layers": {}}}))
    no_version = r"nuplan-maps-v1.0.json: location 'us-nv-las-vegas-strip' has no \"version\""
    with pytest.raises(MapFormatError, match=no_version):
        get_map_api(tmp_path, VEGAS)
    (tmp_path / "nuplan-maps-v1.0.json").write_text(json.dumps({VEGAS: {"version": "1.2.3"}}))
    with pytest.raises(FileNotFoundError, match=r"us-nv-las-vegas-strip/1.2.3/map.gpkg"):
        get_map_api(tmp_path, VEGAS)
    with pytest.raises(FileNotFoundError, match="nuplan-maps-v9.json"):
        get_map_api(tmp_path, VEGAS, map_version="nuplan-maps-v9")


def _broken(layers, layer, target, **changes):
    for record in layers[layer]:
        if record["fid"] == target:
            record.update(changes)
    return layers


@pytest.mark.parametrize("mutate, message", [
    (lambda layers: _broken(layers, "lanes_polygons", 102, lane_group_fid=None),
     r"layer 'lanes_polygons', record 1 \(fid 102\): column 'lane_group_fid' is missing or None"),
    (lambda layers: _broken(layers, "lanes_polygons", 102, lane_fid=101),
     r"column 'lane_fid' is 101 but must equal the fid 102"),
    (lambda layers: _broken(layers, "walkways", 802, fid=101), r"fid 101 is already used in layer 'lanes_polygons'"),
    (lambda layers: _broken(layers, "lane_connectors", 504, lane_group_connector_fid=510),
     r"entry_lane_fid 401 is in lane group 400, but its lane group connector 510 has to_lane_group_fid 200"),
    (lambda layers: _broken(layers, "lanes_polygons", 101, left_boundary_fid=999),
     r"column 'left_boundary_fid' = 999 is not a fid of layer 'boundaries'"),
    (lambda layers: _broken(layers, "baseline_paths", 2002, lane_fid=101), r"second baseline path for lane_fid 101"),
    (lambda layers: _broken(layers, "walkways", 802,
                            geometry=shapely.MultiPolygon([_box(0, 20, 1, 21), _box(3, 20, 4, 21)])),
     r"layer 'walkways', record 0 \(fid 802\): geometry is a MultiPolygon"),
    (lambda layers: _broken(layers, "crosswalks", 801, is_markd=1), r"unknown column\(s\) \['is_markd'\]"),
    (lambda layers: _broken(layers, "baseline_paths", 2001, geometry=_line((-60, -2), (-11, -2))),
     r"lane connector 501's baseline start is away from the end of exit lane 101 by 1.000 m"),
    (lambda layers: {**layers, "intersections": [{"fid": 600, "geometry": _box(-10, -10, 0, 10)}]},
     r"layer 'lane_group_connectors', record 0 \(fid 510\): polygon is not covered"),
])
def test_writer_rejects_rule_breaks(tmp_path, mutate, message):
    with pytest.raises(MapFormatError, match=message):
        write_gpkg(tmp_path / "map.gpkg", mutate(build_fixture_layers()), crs_epsg=32611)
    assert not (tmp_path / "map.gpkg").exists()


# ----------------------------------------------------------------------------------------------- queries

ALL_OBJECT_LAYERS = [L.LANE, L.LANE_CONNECTOR, L.ROADBLOCK,
                     L.ROADBLOCK_CONNECTOR, L.INTERSECTION, L.STOP_LINE,
                     L.CROSSWALK, L.WALKWAYS, L.CARPARK_AREA]


def test_proximal_square_keeps_objects_whole(api):
    found = api.get_proximal_map_objects(_pt(-20, -2), 5.0, ALL_OBJECT_LAYERS)
    # square x -25..-15, y -7..3: both west lanes, their roadblock, the walkway and the road; nothing else.
    assert {layer: _ids(objects) for layer, objects in found.items() if objects} == {
        L.LANE: ["101", "102"], L.ROADBLOCK: ["100"], L.WALKWAYS: ["802"]}
    lane = found[L.LANE][0]
    assert lane.polygon.area == pytest.approx(50 * 4)  # whole lane, not clipped to the square
    # crosswalk 801 starts at x = -14: the square's edge x = -20 + r reaches it at r = 6 (square, not circle).
    assert _ids(api.get_proximal_map_objects(_pt(-20, 6), 6.001, [L.CROSSWALK])[L.CROSSWALK]) == ["801"]
    assert api.get_proximal_map_objects(_pt(-20, 6), 5.999, [L.CROSSWALK])[L.CROSSWALK] == []


def test_lane_connectors_are_found_by_their_line(api):
    near = lambda r: _ids(api.get_proximal_map_objects(_pt(0, -4), r, [L.LANE_CONNECTOR])[L.LANE_CONNECTOR])
    assert near(1.5) == []  # the connector polygons reach y = -4 but their lines are at y = -2 and y = -6
    assert near(2.0) == ["501", "502"]
    assert [(e.id, e.layer) for e in api.get_proximal_lane_polygons(_pt(0, -4), 1.5)] == [
        ("501", L.LANE_CONNECTOR), ("502", L.LANE_CONNECTOR)]
    with pytest.raises(ValueError, match="BASELINE_PATHS has no map objects"):
        api.get_proximal_map_objects(_pt(0, 0), 1.0, [L.BASELINE_PATHS])


def test_get_map_object_and_point_queries(api):
    assert isinstance(api.get_map_object("101", L.LANE), type(api.get_map_object(102, L.LANE)))
    assert api.get_map_object("101", L.ROADBLOCK) is None
    assert api.get_map_object(100, L.ROADBLOCK).id == "100"
    assert api.is_in_layer(_pt(-20, -2), L.LANE)
    assert not api.is_in_layer(_pt(-20, 5), L.LANE)
    assert api.is_in_layer(_pt(0, 0), L.INTERSECTION)
    assert api.is_in_layer(_pt(-40, -20), L.DRIVABLE_AREA)  # carpark
    assert api.is_in_layer(_pt(-20, -2), L.DRIVABLE_AREA)  # road segment
    assert not api.is_in_layer(_pt(-40, 40), L.DRIVABLE_AREA)
    assert api.is_in_layer(_pt(-10.5, -6), L.TURN_STOP)  # stop 702 is a turn stop
    assert not api.is_in_layer(_pt(-10.5, -2), L.TURN_STOP)  # stop 701 is a traffic-light stop
    assert api.is_in_layer(_pt(0, -2), L.LANE_CONNECTOR)
    assert _ids(api.get_all_map_objects(_pt(0, -2), L.LANE_CONNECTOR)) == ["501"]
    assert _ids(api.get_all_map_objects(Point(_pt(-20, -5)), L.LANE)) == ["102"]
    crosswalk, distance = api.get_distance_to_nearest_map_object(_pt(-20, 20), L.CROSSWALK)
    assert crosswalk == "801" and distance == pytest.approx(math.hypot(6, 20))


def test_lane_graph(api):
    lane = lambda fid: api.get_map_object(fid, L.LANE)
    connector = lambda fid: api.get_map_object(fid, L.LANE_CONNECTOR)
    assert _ids(lane("101").outgoing_edges) == ["501", "503"] and lane("101").incoming_edges == []
    assert _ids(lane("201").incoming_edges) == ["501"] and lane("201").outgoing_edges == []
    assert _ids(connector("504").incoming_edges) == ["102"] and _ids(connector("504").outgoing_edges) == ["401"]
    assert lane("102").parent.id == "100" and lane("102").get_roadblock_id() == "100"
    assert connector("503").parent.id == "520" and connector("503").get_roadblock_id() == "520"
    assert (lane("101").index, lane("102").index) == (0, 1)
    speeds = (lane("101").speed_limit_mps, lane("202").speed_limit_mps, connector("501").speed_limit_mps)
    assert speeds == (13.41, None, 8.0)
    roadblock = api.get_map_object("100", L.ROADBLOCK)
    assert _ids(roadblock.interior_edges) == ["101", "102"]
    assert _ids(roadblock.outgoing_edges) == ["510", "520", "530"] and roadblock.incoming_edges == []
    assert _ids(api.get_map_object("300", L.ROADBLOCK).incoming_edges) == ["520"]
    group_connector = api.get_map_object("510", L.ROADBLOCK_CONNECTOR)
    assert _ids(group_connector.interior_edges) == ["501", "502"]
    assert _ids(group_connector.incoming_edges) == ["100"] and _ids(group_connector.outgoing_edges) == ["200"]
    assert group_connector.intersection.id == "600"
    assert _ids(api.get_traffic_light_lane_connectors()) == ["501", "503"]
    assert _ids(connector("503").stop_lines) == ["701"] and connector("502").stop_lines == []
    assert connector("501").polygon.area == pytest.approx(20 * 4)
    assert lane("101").left_boundary.coords[0] == _pt(-60, 0)  # offset to the left of an eastbound lane


def test_baseline_path_headings(api):
    east = api.get_map_object("101", L.LANE).baseline_path
    np.testing.assert_allclose(east, [[X0 - 60, Y0 - 2, 0.0], [X0 - 10, Y0 - 2, 0.0]])
    south = api.get_map_object("401", L.LANE).baseline_path
    np.testing.assert_allclose(south[:, 2], [-math.pi / 2] * 2)
    turn = api.get_map_object("503", L.LANE_CONNECTOR).baseline_path
    assert turn.shape == (9, 3)
    # first segment (-10,-2) -> (-7.1875,-1.8125); last (1.8125,7.1875) -> (2,10), repeated on the last point
    assert turn[0, 2] == pytest.approx(math.atan2(0.1875, 2.8125))
    assert turn[-1, 2] == turn[-2, 2] == pytest.approx(math.atan2(2.8125, 0.1875))


def test_drivable_area_map_matches_navsim_layers(api):
    entries = api.get_drivable_area_map(_pt(0, 0), 30.0)
    assert [(e.id, e.layer.name) for e in entries] == [
        ("100", "ROADBLOCK"), ("101", "LANE"), ("102", "LANE"), ("200", "ROADBLOCK"), ("201", "LANE"),
        ("202", "LANE"), ("300", "ROADBLOCK"), ("301", "LANE"), ("400", "ROADBLOCK"), ("401", "LANE"),
        ("501", "LANE_CONNECTOR"), ("502", "LANE_CONNECTOR"), ("503", "LANE_CONNECTOR"), ("504", "LANE_CONNECTOR"),
        ("600", "INTERSECTION"), ("803", "CARPARK_AREA")]  # no roadblock-connector polygons, as in NAVSIM
    assert entries[0].polygon.equals(api.get_map_object("100", L.ROADBLOCK).polygon)


# ----------------------------------------------------------------------------------------------- foreign files

def utm_from_lonlat(lon_deg: float, lat_deg: float, zone: int) -> tuple[float, float]:
    """Transverse Mercator forward by Krueger's series (Karney 2011, to n^4: sub-millimetre), WGS 84, north."""
    a, f, k0 = 6378137.0, 1 / 298.257223563, 0.9996
    n = f / (2 - f)
    big_a = a / (1 + n) * (1 + n**2 / 4 + n**4 / 64)
    alpha = [n / 2 - 2 * n**2 / 3 + 5 * n**3 / 16 + 41 * n**4 / 180,
             13 * n**2 / 48 - 3 * n**3 / 5 + 557 * n**4 / 1440,
             61 * n**3 / 240 - 103 * n**4 / 140,
             49561 * n**4 / 161280]
    phi, lam = math.radians(lat_deg), math.radians(lon_deg - (6 * zone - 183))
    c = 2 * math.sqrt(n) / (1 + n)
    t = math.sinh(math.atanh(math.sin(phi)) - c * math.atanh(c * math.sin(phi)))
    xi, eta = math.atan2(t, math.cos(lam)), math.atanh(math.sin(lam) / math.sqrt(1 + t * t))
    easting = eta + sum(al * math.cos(2 * j * xi) * math.sinh(2 * j * eta) for j, al in enumerate(alpha, 1))
    northing = xi + sum(al * math.sin(2 * j * xi) * math.cosh(2 * j * eta) for j, al in enumerate(alpha, 1))
    return 500000.0 + k0 * big_a * easting, k0 * big_a * northing


def _foreign_blob(geometry, srs_id: int, envelope: int, big_endian_header: bool, big_endian_wkb: bool) -> bytes:
    """A GeoPackage blob written independently of our encoder: any envelope type, either byte order."""
    order = ">" if big_endian_header else "<"
    flags = (0 if big_endian_header else 1) | (envelope << 1)
    min_x, min_y, max_x, max_y = geometry.bounds
    doubles = {0: (), 1: (min_x, max_x, min_y, max_y), 2: (min_x, max_x, min_y, max_y, 0.0, 0.0),
               4: (min_x, max_x, min_y, max_y, 0.0, 0.0, 0.0, 0.0)}[envelope]
    header = b"GP" + bytes([0, flags]) + struct.pack(order + "i", srs_id)
    header += struct.pack(order + f"{len(doubles)}d", *doubles)
    return header + shapely.to_wkb(geometry, byte_order=0 if big_endian_wkb else 1)


LON0, LAT0 = -115.17, 36.12  # Las Vegas strip, UTM zone 11N


def write_foreign_gpkg(path) -> None:
    """A lon/lat (EPSG:4326) map with a UTM meta entry, written like a third-party tool would: different column
    names and types, envelopes of several kinds, big-endian headers, meta as a plain table."""
    d = 0.0005  # about 45 m east, 55 m north
    lane_polygon = Polygon([(LON0, LAT0), (LON0 + d, LAT0), (LON0 + d, LAT0 + 0.00004), (LON0, LAT0 + 0.00004)])
    baseline = LineString([(LON0, LAT0 + 0.00002), (LON0 + d / 2, LAT0 + 0.00002), (LON0 + d, LAT0 + 0.00003)])
    with sqlite3.connect(path) as connection:
        connection.executescript("""
            CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT, srs_id INTEGER PRIMARY KEY, organization TEXT,
                organization_coordsys_id INTEGER, definition TEXT, description TEXT);
            INSERT INTO gpkg_spatial_ref_sys VALUES ('WGS 84', 4326, 'epsg', 4326, 'undefined', NULL);
            CREATE TABLE gpkg_contents (table_name TEXT PRIMARY KEY, data_type TEXT, identifier TEXT,
                description TEXT, last_change TEXT, min_x REAL, min_y REAL, max_x REAL, max_y REAL, srs_id INTEGER);
            CREATE TABLE gpkg_geometry_columns (table_name TEXT, column_name TEXT, geometry_type_name TEXT,
                srs_id INTEGER, z INTEGER, m INTEGER);
            CREATE TABLE meta (key TEXT, value TEXT);
            INSERT INTO meta VALUES ('projectedCoordSystem', 'EPSG:32611'), ('geographicCoordSystem', 'epsg:4326');
        """)
        tables = {
            "lanes_polygons": ("POLYGON", "lane_fid MEDIUMINT, lane_group_fid REAL, lane_index INTEGER, "
                               "left_boundary_fid INTEGER, right_boundary_fid INTEGER, speed_limit_mps REAL"),
            "lane_groups_polygons": ("POLYGON", "creator_id TEXT"),
            "baseline_paths": ("LINESTRING", "lane_fid INTEGER, lane_connector_fid INTEGER"),
            "boundaries": ("LINESTRING", "boundary_type_fid INTEGER"),
            "lane_connectors": ("LINESTRING", "exit_lane_fid INTEGER, entry_lane_fid INTEGER"),
        }
        for name in ("gen_lane_connectors_scaled_width_polygons", "lane_group_connectors", "intersections",
                     "stop_polygons", "crosswalks", "walkways", "carpark_areas", "generic_drivable_areas",
                     "road_segments"):  # present but empty
            tables[name] = ("POLYGON", "creator_id TEXT")
        for name, (geometry_type, columns) in tables.items():
            connection.execute(f'CREATE TABLE "{name}" (ogc_fid INTEGER PRIMARY KEY, geometry BLOB, {columns})')
            connection.execute(
                "INSERT INTO gpkg_contents (table_name, data_type, srs_id) VALUES (?, 'features', 4326)", (name,))
            connection.execute(
                "INSERT INTO gpkg_geometry_columns VALUES (?, 'geometry', ?, 4326, 0, 0)", (name, geometry_type))
        connection.execute("INSERT INTO lanes_polygons VALUES (101, ?, 101, 100.0, 0, 11, 12, NULL)",
                           (_foreign_blob(lane_polygon, 4326, 1, False, True),))
        connection.execute("INSERT INTO lane_groups_polygons VALUES (100, ?, 'x')",
                           (_foreign_blob(lane_polygon, 4326, 4, True, False),))
        connection.execute("INSERT INTO baseline_paths VALUES (7, ?, 101, NULL)",
                           (_foreign_blob(baseline, 4326, 0, False, False),))
        for fid, offset in ((11, 0.00004), (12, 0.0)):
            edge = LineString([(LON0, LAT0 + offset), (LON0 + d, LAT0 + offset)])
            connection.execute("INSERT INTO boundaries VALUES (?, ?, 2)",
                               (fid, _foreign_blob(edge, 4326, 2, True, True)))


def test_reads_foreign_lonlat_gpkg_with_envelopes(tmp_path):
    path = tmp_path / "map.gpkg"
    write_foreign_gpkg(path)
    api = MapAPI(path, "las_vegas")
    lane = api.get_map_object("101", L.LANE)
    expected = np.array([utm_from_lonlat(x, y, 11) for x, y in lane_baseline_lonlat()])
    np.testing.assert_allclose(lane.baseline_path[:, :2], expected, atol=1e-3)
    assert 664_000 < expected[0, 0] < 666_000 and 3_997_000 < expected[0, 1] < 4_000_000
    headings = np.arctan2(np.diff(expected[:, 1]), np.diff(expected[:, 0]))
    np.testing.assert_allclose(lane.baseline_path[:, 2], [headings[0], headings[1], headings[1]], atol=1e-6)
    corner = utm_from_lonlat(LON0, LAT0, 11)
    assert min(Point(corner).distance(Point(c)) for c in lane.polygon.exterior.coords) < 1e-3
    assert lane.parent.id == "100" and lane.speed_limit_mps is None  # REAL 100.0 read as id "100"
    assert lane.left_boundary.length == pytest.approx(lane.right_boundary.length, rel=1e-4)
    assert _ids(api.get_proximal_map_objects(corner, 1.0, [L.LANE])[L.LANE]) == ["101"]


def lane_baseline_lonlat():
    d = 0.0005
    return [(LON0, LAT0 + 0.00002), (LON0 + d / 2, LAT0 + 0.00002), (LON0 + d, LAT0 + 0.00003)]


# ----------------------------------------------------------------------------------------------- bad files

@pytest.fixture
def broken_copy(maps_root, tmp_path):
    path = tmp_path / "map.gpkg"
    path.write_bytes(resolve_gpkg_path(maps_root, VEGAS).read_bytes())

    def run(sql: str, params=()) -> MapAPI:
        with sqlite3.connect(path) as connection:
            connection.execute(sql, params)
        return MapAPI(path, VEGAS)

    return path, run


def test_null_id_is_a_clear_error(broken_copy):
    path, run = broken_copy
    api = run("UPDATE lanes_polygons SET lane_group_fid = NULL WHERE fid = 102")
    message = rf"{path}: layer 'lanes_polygons', fid 102: column 'lane_group_fid' is NULL"
    with pytest.raises(MapFormatError, match=message):
        _ = api.get_map_object("101", L.LANE).parent
    api = run("UPDATE lane_connectors SET exit_lane_fid = NULL WHERE fid = 503")
    with pytest.raises(MapFormatError, match=r"layer 'lane_connectors', fid 503: column 'exit_lane_fid' is NULL"):
        _ = api.get_map_object("102", L.LANE).outgoing_edges


def test_null_primary_key_is_a_clear_error(tmp_path):
    path = tmp_path / "map.gpkg"
    write_foreign_gpkg(path)
    with sqlite3.connect(path) as connection:  # an INTEGER PRIMARY KEY cannot hold NULL: rebuild as a plain column
        connection.executescript("""
            CREATE TABLE lanes_copy AS SELECT NULL AS fid, geometry, lane_fid, lane_group_fid, lane_index,
                left_boundary_fid, right_boundary_fid, speed_limit_mps FROM lanes_polygons;
            DROP TABLE lanes_polygons;
            ALTER TABLE lanes_copy RENAME TO lanes_polygons;
        """)
    with pytest.raises(MapFormatError, match=rf"{path}: layer 'lanes_polygons', row 0: id column 'fid' is NULL"):
        MapAPI(path, VEGAS).get_map_object("101", L.LANE)


@pytest.mark.parametrize("sql, params, call, message", [
    ("DROP TABLE walkways", (), lambda a: a.get_proximal_map_objects(_pt(0, 0), 1.0, [L.WALKWAYS]),
     r"layer 'walkways' is missing \(map 'us-nv-las-vegas-strip'\); it is needed for WALKWAYS"),
    ("UPDATE crosswalks SET geom = ? WHERE fid = 801", (b"GP\x00\x0b\x00\x00\x00\x00",),
     lambda a: a.get_map_object("801", L.CROSSWALK),
     r"layer 'crosswalks', fid 801: column 'geom': invalid envelope type 5"),
    ("UPDATE crosswalks SET geom = ? WHERE fid = 801", (b"GP\x00\x01\x00\x00\x00\x00" + b"\x01\x03\x00\x00\xff",),
     lambda a: a.get_map_object("801", L.CROSSWALK), r"layer 'crosswalks', fid 801: column 'geom': invalid WKB"),
    ("UPDATE crosswalks SET geom = ? WHERE fid = 801", (b"XY\x00\x01\x00\x00\x00\x00\x01",),
     lambda a: a.get_map_object("801", L.CROSSWALK), r"fid 801: column 'geom': not a GeoPackage geometry blob"),
    ("UPDATE gpkg_geometry_columns SET srs_id = 0 WHERE table_name = 'crosswalks'", (),
     lambda a: a.get_map_object("801", L.CROSSWALK), r"layer 'crosswalks' has srs_id 0, which is not a defined CRS"),
    ("UPDATE lane_connectors SET entry_lane_fid = 999 WHERE fid = 504", (),
     lambda a: a.get_map_object("504", L.LANE_CONNECTOR).outgoing_edges,
     r"layer 'lane_connectors', fid 504: column 'entry_lane_fid' = 999 is not a fid of layer 'lanes_polygons'"),
    ("UPDATE lanes_polygons SET lane_fid = 7 WHERE fid = 101", (),
     lambda a: a.get_map_object("101", L.LANE), r"fid 101: column 'lane_fid' is 7; nuPlan requires lane_fid == fid"),
    ("UPDATE baseline_paths SET lane_fid = 101 WHERE lane_fid = 102", (),
     lambda a: a.get_map_object("101", L.LANE).baseline_path, r"lane 101 has two rows \(fids 2001 and 2002\)"),
    ("UPDATE lane_connectors SET traffic_light_stop_line_fids = NULL WHERE fid = 501", (),
     lambda a: (a.get_map_object("501", L.LANE_CONNECTOR).has_traffic_lights()  # NULL = no light, as in the devkit
                or a.get_map_object("501", L.LANE_CONNECTOR).stop_lines),
     r"fid 501: column 'traffic_light_stop_line_fids' is NULL \(write '' for no traffic light\)"),
    ("DELETE FROM meta WHERE key = 'projectedCoordSystem'", (), lambda a: a,
     r"layer 'meta' has no 'projectedCoordSystem' row"),
])
def test_bad_files_give_clear_errors(broken_copy, sql, params, call, message):
    path, run = broken_copy
    with pytest.raises(MapFormatError, match=message) as error:
        call(run(sql, params))
    assert str(path) in str(error.value)
