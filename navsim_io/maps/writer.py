"""nuPlan GeoPackage writer (no GDAL): maps that our reader, nuplan-devkit and NAVSIM all accept.

It follows every writer rule of docs/map_format.md and refuses input that breaks one, naming the layer,
the record and the column. Output is deterministic: same input -> byte-identical file (fixed timestamps, fixed
page size, rows in input order, one transaction).

``write_gpkg(path, layers, crs_epsg=32631)``
    ``layers`` maps a GeoPackage layer name to a list of record dicts. Every record holds ``"geometry"`` (a 2D
    shapely geometry in the projected CRS ``crs_epsg``, metres) and optionally ``"fid"`` (int). Records without a
    fid get one after the largest given fid (fids are unique across ALL layers, as real maps appear to be and as
    NAVSIM needs between lanes/connectors and lane groups/connectors). A referenced object (lane, lane group,
    boundary, ...) therefore needs an explicit fid. Layers left out are written empty (the mandatory set always
    exists). Per layer (R = required non-NULL int that must be a fid of the named layer; D = default if omitted):

    lane_groups_polygons (Polygon; ROADBLOCK): no columns; the polygon must contain its lanes' polygons.
    intersections (Polygon): no columns.
    lane_group_connectors (Polygon; ROADBLOCK_CONNECTOR): from_lane_group_fid R lane_groups_polygons,
        to_lane_group_fid R lane_groups_polygons, intersection_fid R intersections. The polygon must be covered by
        intersections / lane groups / carpark areas (NAVSIM's drivable-area compliance does not count it).
    boundaries (LineString): no columns (left/right edges of lanes and connectors).
    lanes_polygons (Polygon; LANE): lane_fid D = fid (must equal it), lane_group_fid R lane_groups_polygons,
        lane_index required int (0 = leftmost), left_boundary_fid / right_boundary_fid R boundaries,
        speed_limit_mps D NULL (float m/s).
    stop_polygons (Polygon; STOP_LINE): stop_polygon_type_fid required int (StopLineType, 2 = traffic light).
    lane_connectors (LineString; LANE_CONNECTOR): exit_lane_fid R lanes_polygons (the lane it leaves),
        entry_lane_fid R lanes_polygons (the lane it enters), lane_group_connector_fid R lane_group_connectors
        (its from/to lane groups must be the exit/entry lanes' groups), traffic_light_stop_line_fids D ""
        (list of stop_polygons fids or "a,b" text; non-empty = the connector has a traffic light; a frame's
        traffic_lights ids are connector fids), speed_limit_mps D NULL, geometry D = its baseline path.
    gen_lane_connectors_scaled_width_polygons (Polygon; the connector's area): lane_connector_fid R
        lane_connectors (exactly one row per connector), left_boundary_fid / right_boundary_fid R boundaries.
    baseline_paths (LineString; centerlines): lane_fid (lanes_polygons) or lane_connector_fid (lane_connectors),
        exactly one of the two per row and exactly one row per lane and per connector. Points run in the driving
        direction without repeats; lane end -> connector start -> next lane start must meet within 0.1 m.
    crosswalks, walkways, carpark_areas, generic_drivable_areas, road_segments (Polygon): no columns.
    traffic_lights (Point; optional layer): no columns.

    Extra nuPlan columns listed in ``navsim_io.maps.layers.LAYER_SCHEMAS`` (e.g. ``lane_type_fid``,
    ``boundary_type_fid``) may be given; they are written when any record of the layer has them. Unknown columns
    are an error (it catches typos). Polygons must be single, valid Polygons (TransFuser calls ``.exterior``);
    every coordinate must be finite.
    A ``meta`` table gets ``projectedCoordSystem = epsg:<crs_epsg>`` and ``geographicCoordSystem = epsg:4326``.

``write_maps_root(maps_root, maps, version="9.17.1964", crs_epsg=None)``
    ``maps`` maps a location name (or NAVSIM alias) to its ``layers``; writes ``nuplan-maps-v1.0.json`` with all
    four locations, ``<location>/<version>/map.gpkg`` for each (stubs = ``meta`` + empty ``lane_connectors`` for
    the ones not given, which the devkit loads at start-up) and ``.maplocks/``. ``crs_epsg=None`` uses each
    location's real UTM zone.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from navsim_io.maps.crs import srs_definition
from navsim_io.maps.errors import MapFormatError, MapGeometryError
from navsim_io.maps.gpkg import encode_geometries
from navsim_io.maps.layers import LAYER_SCHEMAS, MANDATORY_LAYERS, REQUIRED, SELF_FID, Column, LayerSchema
from navsim_io.maps.roots import (
    DEFAULT_MAP_VERSION,
    LOCATION_UTM_EPSG,
    MAP_LOCATIONS,
    metadata_path,
    normalize_map_name,
)

GEOMETRY_COLUMN = "geom"
CONNECTIVITY_TOLERANCE_M = 0.1
_LAST_CHANGE = "2000-01-01T00:00:00.000Z"  # fixed so that the same input gives the same bytes
_GPKG_APPLICATION_ID = 0x47504B47
_GPKG_USER_VERSION = 10200
_SHAPELY_TYPE = {"POLYGON": "Polygon", "LINESTRING": "LineString", "POINT": "Point"}


@dataclass
class _Table:
    schema: LayerSchema
    columns: list[Column]
    rows: list[dict]  # normalized: "fid", "geometry", column values


def write_gpkg(path, layers: dict[str, list[dict]], crs_epsg: int = 32631) -> Path:
    """Write one location's map.gpkg after checking every writer rule; see the module docstring."""
    path = Path(path)
    unknown = sorted(set(layers) - set(LAYER_SCHEMAS))
    if unknown:
        raise MapFormatError(f"{path}: unknown layer(s) {unknown}; known layers: {sorted(LAYER_SCHEMAS)}")
    names = [name for name in LAYER_SCHEMAS if name in MANDATORY_LAYERS or name in layers]
    tables = _normalize(path, {name: list(layers.get(name, [])) for name in names})
    _check_references(path, tables)
    _check_lane_graph(path, tables)
    _check_geometry(path, tables)
    _check_continuity(path, tables)
    _check_containment(path, tables)
    _write_file(path, list(tables.values()), crs_epsg)
    return path


def write_stub_gpkg(path, crs_epsg: int) -> Path:
    """The minimum the devkit needs for a location nobody drives in: `meta` + an empty `lane_connectors`."""
    schema = LAYER_SCHEMAS["lane_connectors"]
    _write_file(Path(path), [_Table(schema, [c for c in schema.columns if c.core], [])], crs_epsg)
    return Path(path)


def write_maps_root(maps_root, maps: dict[str, dict[str, list[dict]]], version: str = "9.17.1964",
                    crs_epsg: int | None = None) -> Path:
    """Write a complete nuPlan maps root (JSON + the four locations); returns the JSON path."""
    root = Path(maps_root)
    by_location: dict[str, dict] = {}
    for name, layers in maps.items():
        location = normalize_map_name(name)
        if location in by_location:
            raise MapFormatError(f"{root}: location '{location}' given twice (as {name!r})")
        by_location[location] = layers
    for location in MAP_LOCATIONS:
        epsg = crs_epsg if crs_epsg is not None else LOCATION_UTM_EPSG[location]
        gpkg_path = root / location / version / "map.gpkg"
        if location in by_location:
            write_gpkg(gpkg_path, by_location[location], crs_epsg=epsg)
        else:
            write_stub_gpkg(gpkg_path, epsg)
    (root / ".maplocks").mkdir(exist_ok=True)  # GPKGMapsDB creates it; pre-creating allows read-only roots
    json_path = metadata_path(root, DEFAULT_MAP_VERSION)
    metadata = {location: {"version": version, "layers": {}} for location in MAP_LOCATIONS}
    json_path.write_text(json.dumps(metadata, indent=2, sort_keys=True) + "\n")
    return json_path


# ----------------------------------------------------------------------------------------------- normalization

def _where(path: Path, layer: str, index: int, fid=None) -> str:
    return f"{path}: layer '{layer}', record {index}" + ("" if fid is None else f" (fid {fid})")


def _as_int(value) -> int | None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        return None
    return int(value)


def _normalize(path: Path, layers: dict[str, list[dict]]) -> dict[str, _Table]:
    """Check record keys and value types, assign missing fids, fill defaults."""
    used: dict[int, str] = {}
    for name, records in layers.items():
        for index, record in enumerate(records):
            if not isinstance(record, dict):
                raise MapFormatError(f"{_where(path, name, index)}: expected a dict, got {type(record).__name__}")
            if record.get("fid") is None:
                continue
            fid = _as_int(record["fid"])
            if fid is None or fid < 1:
                raise MapFormatError(
                    f"{_where(path, name, index)}: 'fid' must be a positive int, got {record['fid']!r}"
                )
            if fid in used:
                raise MapFormatError(
                    f"{_where(path, name, index)}: fid {fid} is already used in layer '{used[fid]}' "
                    "(fids must be unique across all layers)"
                )
            used[fid] = name
    next_fid = max(used, default=0) + 1
    tables: dict[str, _Table] = {}
    for name, records in layers.items():
        schema = LAYER_SCHEMAS[name]
        allowed = {column.name for column in schema.columns} | {"fid", "geometry"}
        rows = []
        for index, record in enumerate(records):
            unknown = sorted(set(record) - allowed)
            if unknown:
                raise MapFormatError(
                    f"{_where(path, name, index)}: unknown column(s) {unknown}; allowed: {sorted(allowed)}"
                )
            fid = _as_int(record.get("fid")) if record.get("fid") is not None else None
            if fid is None:
                fid, next_fid = next_fid, next_fid + 1
            row = {"fid": fid, "geometry": record.get("geometry")}
            for column in schema.columns:
                row[column.name] = _column_value(path, name, index, fid, column, record)
            rows.append(row)
        present = [c for c in schema.columns if c.core or any(r.get(c.name) is not None for r in records)]
        tables[name] = _Table(schema, present, rows)
    return tables


def _column_value(path: Path, layer: str, index: int, fid: int, column: Column, record: dict):
    value = record.get(column.name)
    where = f"{_where(path, layer, index, fid)}: column '{column.name}'"
    if value is None:
        if column.default is REQUIRED:
            raise MapFormatError(f"{where} is missing or None; it must be a non-NULL integer (docs/map_format.md)")
        return fid if column.default is SELF_FID else column.default
    if column.ref_list:
        items = [item.strip() for item in value.split(",") if item.strip()] if isinstance(value, str) else list(value)
        ids = [int(item) if isinstance(item, str) and item.isdigit() else _as_int(item) for item in items]
        if any(item is None for item in ids):
            raise MapFormatError(f"{where} must list integer fids, got {value!r}")
        return ",".join(str(item) for item in ids)
    if column.sql_type == "INTEGER":
        number = _as_int(value)
        if number is None:
            raise MapFormatError(f"{where} must be an int, got {value!r} ({type(value).__name__})")
        if column.default is SELF_FID and number != fid:
            raise MapFormatError(f"{where} is {number} but must equal the fid {fid} (nuPlan looks lanes up by both)")
        return number
    if column.sql_type == "REAL":
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise MapFormatError(f"{where} must be a number, got {value!r}")
        return None if math.isnan(float(value)) else float(value)
    if not isinstance(value, str):
        raise MapFormatError(f"{where} must be a str, got {value!r}")
    return value


# ----------------------------------------------------------------------------------------------- rule checks

def _check_references(path: Path, tables: dict[str, _Table]) -> None:
    fids = {name: {row["fid"] for row in table.rows} for name, table in tables.items()}
    for name, table in tables.items():
        for index, row in enumerate(table.rows):
            for column in table.columns:
                if column.ref is None or row[column.name] is None:
                    continue
                targets = [int(v) for v in row[column.name].split(",") if v] if column.ref_list else [row[column.name]]
                for target in targets:
                    if target not in fids[column.ref]:
                        raise MapFormatError(
                            f"{_where(path, name, index, row['fid'])}: column '{column.name}' = {target} is not "
                            f"a fid of layer '{column.ref}'"
                        )


def _check_lane_graph(path: Path, tables: dict[str, _Table]) -> None:
    """One baseline per lane / connector, one polygon per connector, connectors consistent with group connectors."""
    lanes = {row["fid"]: row for row in tables["lanes_polygons"].rows}
    connectors = {row["fid"]: row for row in tables["lane_connectors"].rows}
    baselines: dict[tuple[str, int], dict] = {}
    for index, row in enumerate(tables["baseline_paths"].rows):
        if (row["lane_fid"] is None) == (row["lane_connector_fid"] is None):
            raise MapFormatError(
                f"{_where(path, 'baseline_paths', index, row['fid'])}: exactly one of 'lane_fid' / "
                f"'lane_connector_fid' must be set, got {row['lane_fid']} / {row['lane_connector_fid']}"
            )
        owner = _baseline_owner(row)
        if owner in baselines:
            raise MapFormatError(
                f"{_where(path, 'baseline_paths', index, row['fid'])}: second baseline path for "
                f"{owner[0]} {owner[1]} (nuPlan requires exactly one)"
            )
        baselines[owner] = row
    owners = (("lane_fid", lanes, "lanes_polygons"), ("lane_connector_fid", connectors, "lane_connectors"))
    for key, objects, layer in owners:
        for fid in objects:
            if (key, fid) not in baselines:
                raise MapFormatError(f"{path}: layer '{layer}', fid {fid} has no row in 'baseline_paths' ({key})")
    polygon_count: dict[int, int] = {}
    for row in tables["gen_lane_connectors_scaled_width_polygons"].rows:
        polygon_count[row["lane_connector_fid"]] = polygon_count.get(row["lane_connector_fid"], 0) + 1
    group_connectors = {row["fid"]: row for row in tables["lane_group_connectors"].rows}
    for index, row in enumerate(tables["lane_connectors"].rows):
        where = _where(path, "lane_connectors", index, row["fid"])
        if polygon_count.get(row["fid"], 0) != 1:
            raise MapFormatError(
                f"{where}: has {polygon_count.get(row['fid'], 0)} rows in "
                "'gen_lane_connectors_scaled_width_polygons' (exactly one required)"
            )
        group_connector = group_connectors[row["lane_group_connector_fid"]]
        ends = (("exit_lane_fid", "from_lane_group_fid"), ("entry_lane_fid", "to_lane_group_fid"))
        for lane_column, group_column in ends:
            lane_group = lanes[row[lane_column]]["lane_group_fid"]
            if lane_group != group_connector[group_column]:
                raise MapFormatError(
                    f"{where}: {lane_column} {row[lane_column]} is in lane group {lane_group}, but its lane group "
                    f"connector {group_connector['fid']} has {group_column} {group_connector[group_column]}"
                )
        if row["geometry"] is None:
            row["geometry"] = baselines[("lane_connector_fid", row["fid"])]["geometry"]


def _baseline_owner(row: dict) -> tuple[str, int]:
    if row["lane_fid"] is not None:
        return "lane_fid", row["lane_fid"]
    return "lane_connector_fid", row["lane_connector_fid"]


def _check_continuity(path: Path, tables: dict[str, _Table]) -> None:
    """Lane end -> connector start -> next lane start, so NAVSIM's concatenated centerline has no jumps."""
    baselines = {_baseline_owner(row): row for row in tables["baseline_paths"].rows}
    for row in tables["lane_connectors"].rows:
        start, end = _ends(baselines[("lane_connector_fid", row["fid"])]["geometry"])
        exit_end = _ends(baselines[("lane_fid", row["exit_lane_fid"])]["geometry"])[1]
        entry_start = _ends(baselines[("lane_fid", row["entry_lane_fid"])]["geometry"])[0]
        gaps = ((np.hypot(*(start - exit_end)), f"start is away from the end of exit lane {row['exit_lane_fid']}"),
                (np.hypot(*(end - entry_start)), f"end is away from the start of entry lane {row['entry_lane_fid']}"))
        for gap, what in gaps:
            if gap > CONNECTIVITY_TOLERANCE_M:
                raise MapFormatError(
                    f"{path}: layer 'baseline_paths': lane connector {row['fid']}'s baseline {what} by {gap:.3f} m "
                    f"(> {CONNECTIVITY_TOLERANCE_M} m; NAVSIM concatenates baselines into its centerline)"
                )


def _ends(line) -> tuple[np.ndarray, np.ndarray]:
    coords = np.asarray(line.coords)
    return coords[0, :2], coords[-1, :2]


def _check_geometry(path: Path, tables: dict[str, _Table]) -> None:
    for name, table in tables.items():
        expected = _SHAPELY_TYPE[table.schema.geometry_type]
        for index, row in enumerate(table.rows):
            geometry, where = row["geometry"], f"{_where(path, name, index, row['fid'])}: geometry"
            if not isinstance(geometry, shapely.Geometry):
                raise MapFormatError(f"{where} must be a shapely {expected}, got {type(geometry).__name__}")
            if geometry.geom_type != expected:
                raise MapFormatError(f"{where} is a {geometry.geom_type}; layer '{name}' holds single {expected}s")
            if geometry.is_empty or geometry.has_z:
                raise MapFormatError(f"{where} must be non-empty and 2D")
            if not np.isfinite(shapely.get_coordinates(geometry)).all():
                raise MapGeometryError(f"{where} has a NaN or infinite coordinate", path, name)
            if expected == "Polygon" and not geometry.is_valid:
                raise MapFormatError(f"{where} is an invalid polygon ({shapely.is_valid_reason(geometry)})")
            if expected == "LineString":
                steps = np.hypot(*np.diff(np.asarray(geometry.coords), axis=0).T)
                if not np.all(steps > 0):
                    raise MapFormatError(f"{where} has repeated consecutive points (headings would be undefined)")


def _check_containment(path: Path, tables: dict[str, _Table]) -> None:
    """Lanes inside their lane group; lane group connectors on drivable area (PDM drivable-area compliance)."""
    groups = {row["fid"]: row["geometry"] for row in tables["lane_groups_polygons"].rows}
    for index, row in enumerate(tables["lanes_polygons"].rows):
        if not groups[row["lane_group_fid"]].buffer(CONNECTIVITY_TOLERANCE_M).contains(row["geometry"]):
            raise MapFormatError(
                f"{_where(path, 'lanes_polygons', index, row['fid'])}: polygon is not inside its lane group "
                f"{row['lane_group_fid']}"
            )
    cover_layers = ("intersections", "lane_groups_polygons", "carpark_areas")
    cover = shapely.union_all([row["geometry"] for layer in cover_layers for row in tables[layer].rows])
    cover = cover.buffer(CONNECTIVITY_TOLERANCE_M)
    for index, row in enumerate(tables["lane_group_connectors"].rows):
        if not cover.contains(row["geometry"]):
            raise MapFormatError(
                f"{_where(path, 'lane_group_connectors', index, row['fid'])}: polygon is not covered by "
                "intersections / lane groups / carpark areas, so NAVSIM would score driving on it as off-road"
            )


# ----------------------------------------------------------------------------------------------- sqlite output

_GPKG_DDL = (
    "CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY, "
    "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, "
    "description TEXT)",
    "CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, "
    "identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME NOT NULL, min_x DOUBLE, "
    "min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, srs_id INTEGER, "
    "CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id))",
    "CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
    "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL, "
    "CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name), "
    "CONSTRAINT uk_gc_table_name UNIQUE (table_name), "
    "CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name), "
    "CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id))",
)


def _write_file(path: Path, tables: list[_Table], crs_epsg: int) -> None:
    """Write to a temporary file in one transaction, then rename: a reader never sees half a map."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    temporary.unlink(missing_ok=True)
    connection = sqlite3.connect(temporary, isolation_level=None)
    try:
        connection.execute("PRAGMA page_size = 4096")
        connection.execute(f"PRAGMA application_id = {_GPKG_APPLICATION_ID}")
        connection.execute(f"PRAGMA user_version = {_GPKG_USER_VERSION}")
        connection.execute("BEGIN")
        for statement in _GPKG_DDL:
            connection.execute(statement)
        srs_rows = [
            ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", "undefined cartesian coordinate reference system"),
            ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"),
        ]
        for epsg in sorted({4326, crs_epsg}):
            name, definition = srs_definition(epsg)
            srs_rows.append((name, epsg, "EPSG", epsg, definition, None))
        connection.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)", srs_rows)
        for table in tables:
            _write_table(connection, table, crs_epsg)
        connection.execute(
            'CREATE TABLE "meta" (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "key" TEXT, "value" TEXT)'
        )
        connection.executemany('INSERT INTO "meta" ("key", "value") VALUES (?, ?)',
                               [("projectedCoordSystem", f"epsg:{crs_epsg}"), ("geographicCoordSystem", "epsg:4326")])
        connection.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier, description, last_change, srs_id) "
            "VALUES ('meta', 'attributes', 'meta', '', ?, NULL)", (_LAST_CHANGE,)
        )
        connection.execute("COMMIT")
    finally:
        connection.close()
    os.replace(temporary, path)


def _write_table(connection: sqlite3.Connection, table: _Table, srs_id: int) -> None:
    name = table.schema.name
    column_sql = "".join(f', "{column.name}" {column.sql_type}' for column in table.columns)
    connection.execute(
        f'CREATE TABLE "{name}" (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, '
        f'"{GEOMETRY_COLUMN}" {table.schema.geometry_type}{column_sql})'
    )
    names = ["fid", GEOMETRY_COLUMN, *(column.name for column in table.columns)]
    quoted = ", ".join('"' + column + '"' for column in names)
    placeholders = ", ".join("?" for _ in names)
    connection.executemany(
        f'INSERT INTO "{name}" ({quoted}) VALUES ({placeholders})',
        [(row["fid"], blob, *(row[c.name] for c in table.columns))
         for row, blob in zip(table.rows, encode_geometries([row["geometry"] for row in table.rows], srs_id))],
    )
    bounds = shapely.total_bounds([row["geometry"] for row in table.rows]) if table.rows else [None] * 4
    connection.execute(
        "INSERT INTO gpkg_contents VALUES (?, 'features', ?, '', ?, ?, ?, ?, ?, ?)",
        (name, name, _LAST_CHANGE, *(None if v is None else float(v) for v in bounds), srs_id),
    )
    connection.execute("INSERT INTO gpkg_geometry_columns VALUES (?, ?, ?, ?, 0, 0)",
                       (name, GEOMETRY_COLUMN, table.schema.geometry_type, srs_id))
