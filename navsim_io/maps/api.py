"""MapAPI: nuPlan's `NuPlanMap` query surface (as NAVSIM uses it) over our GeoPackage reader.

Semantics follow the devkit (docs/map_format.md): ids are the string form of the GPKG primary key;
proximal queries return every object whose geometry intersects the axis-aligned square around the point, whole
(lane connectors are found by their `lane_connectors` line, as in the devkit); relations come from the id columns.
Layers are read on first use and indexed with one shapely STRtree each, so a query is a tree lookup, not a scan.
Opening a map needs only the GeoPackage tables and `meta`: like the devkit, a layer is read (and validated) when a
query first needs it, so a map with only the scoring layers answers every query that does not need the others,
and a query that needs a missing layer raises MapLayerMissing naming the file and the layer.
"""

from __future__ import annotations

import functools
import os
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np
import shapely
from shapely.geometry import LineString, Point

from navsim_io.maps.errors import MapFormatError, MapLayerMissing
from navsim_io.maps.gpkg import GeoPackage, GpkgLayer
from navsim_io.maps.layers import (
    DRIVABLE_AREA_TABLES,
    LAYER_SCHEMAS,
    OBJECT_LAYER_TABLES,
    SCORING_TABLES,
    SemanticMapLayer,
    StopLineType,
)
from navsim_io.maps.roots import DEFAULT_MAP_VERSION, normalize_map_name, resolve_gpkg_path

L = SemanticMapLayer
LANE_CONNECTOR_POLYGONS = "gen_lane_connectors_scaled_width_polygons"
# What PDMDrivableMap.from_simulation queries (NAVSIM pdm_occupancy_map.py; docs/map_format.md).
DRIVABLE_MAP_LAYERS = (L.ROADBLOCK, L.ROADBLOCK_CONNECTOR, L.INTERSECTION, L.CARPARK_AREA)
# What each table is read for, for the message of a missing layer.
_TABLE_USES = {
    **{table: f"{layer.name} map objects" for layer, table in OBJECT_LAYER_TABLES.items()},
    LANE_CONNECTOR_POLYGONS: "lane connector polygons (drivable-area map, LANE_CONNECTOR point queries)",
    "baseline_paths": "baseline paths of lanes and lane connectors",
    "boundaries": "left/right boundaries of lanes and lane connectors",
    "road_segments": "is_in_layer(DRIVABLE_AREA)",
    "generic_drivable_areas": "is_in_layer(DRIVABLE_AREA)",
}


class DrivableAreaEntry(NamedTuple):
    """One polygon of NAVSIM's PDM drivable-area map: object id, its layer, its polygon."""

    id: str
    layer: SemanticMapLayer
    polygon: shapely.Polygon


def baseline_path_array(line: LineString) -> np.ndarray:
    """(N, 3) x, y, heading; heading of each point towards its successor, the last repeats the previous one
    (nuPlan utils.compute_linestring_heading)."""
    coords = np.asarray(line.coords, dtype=np.float64)[:, :2]
    heading = np.arctan2(np.diff(coords[:, 1]), np.diff(coords[:, 0]))
    path = np.column_stack([coords, np.append(heading, heading[-1])])
    path.setflags(write=False)  # cached on the map object: callers must not edit it in place
    return path


def _xy(point) -> tuple[float, float]:
    """Accept (x, y), arrays, shapely Points and nuPlan-style objects with .x/.y."""
    if hasattr(point, "x") and hasattr(point, "y"):
        return float(point.x), float(point.y)
    values = np.asarray(point, dtype=np.float64).reshape(-1)
    return float(values[0]), float(values[1])


def _square(point_xy, radius: float) -> shapely.Polygon:
    """NAVSIM's query patch: the axis-aligned square of half-side `radius` (not a disc)."""
    x, y = _xy(point_xy)
    return shapely.box(x - radius, y - radius, x + radius, y + radius)


class _Table:
    """A read layer plus its id -> row map and a lazily built STRtree."""

    def __init__(self, layer: GpkgLayer):
        self.layer = layer
        self.fids = layer.fids
        self.geometries = layer.require_geometries()
        self.row = {fid: index for index, fid in enumerate(layer.fids)}
        self._columns: dict[tuple, list] = {}

    def _column(self, read, column: str, *args) -> list:
        """A column parsed once (memoized: objects read single rows of it)."""
        key = (read.__name__, column, *args)
        if key not in self._columns:
            self._columns[key] = read(column, *args)
        return self._columns[key]

    def ids(self, column: str, required: bool = True) -> list[str | None]:
        """An id column as strings."""
        return self._column(self.layer.id_column, column, required)

    def floats(self, column: str) -> list[float | None]:
        return self._column(self.layer.float_column, column)

    def texts(self, column: str) -> list[str | None]:
        return self._column(self.layer.text_column, column)

    @cached_property
    def tree(self) -> shapely.STRtree:
        return shapely.STRtree(self.geometries)

    def intersecting(self, geometry) -> np.ndarray:
        return np.sort(self.tree.query(geometry, predicate="intersects"))

    def containing(self, point: Point) -> np.ndarray:
        return np.sort(self.tree.query(point, predicate="within"))

    def group_rows(self, column: str, required: bool = True) -> dict[str, list[str]]:
        """Value of an id column -> fids of the rows holding it, in file order."""
        groups: dict[str, list[str]] = {}
        for fid, value in zip(self.fids, self.ids(column, required)):
            if value is not None:
                groups.setdefault(value, []).append(fid)
        return groups

    def unique_rows(self, column: str, owner: str) -> dict[str, int]:
        """Value of an id column -> its single row (nuPlan asserts one match); NULLs skipped."""
        rows: dict[str, int] = {}
        for index, value in enumerate(self.ids(column, required=False)):
            if value is None:
                continue
            if value in rows:
                raise MapFormatError(
                    f"{self.layer.path}: layer '{self.layer.name}': {owner} {value} has two rows (fids "
                    f"{self.fids[rows[value]]} and {self.fids[index]}) in column '{column}'; nuPlan requires one"
                )
            rows[value] = index
        return rows


class MapObject:
    """Base of every map object: a string id, a layer and a back-reference to its MapAPI."""

    layer: SemanticMapLayer

    def __init__(self, api: MapAPI, object_id: str, layer: SemanticMapLayer):
        self._api = api
        self.id = object_id
        self.layer = layer

    def __repr__(self) -> str:
        return f"{type(self).__name__}(id={self.id!r}, layer={self.layer.name})"

    @cached_property
    def polygon(self) -> shapely.Polygon:
        table = self._api._table(OBJECT_LAYER_TABLES[self.layer])
        return table.geometries[table.row[self.id]]

    def _reference(self, column: str, layer: SemanticMapLayer) -> MapObject:
        """The object one of this row's id columns points at; a dangling id is a format error, not a KeyError."""
        table_name = OBJECT_LAYER_TABLES[self.layer]
        table = self._api._table(table_name)
        target = table.ids(column)[table.row[self.id]]
        found = self._api.get_map_object(target, layer)
        if found is None:
            raise MapFormatError(
                f"{self._api.gpkg_path}: layer '{table_name}', fid {self.id}: column '{column}' = {target} is not "
                f"a fid of layer '{OBJECT_LAYER_TABLES[layer]}'"
            )
        return found


class PolygonMapObject(MapObject):
    """Intersections, crosswalks, walkways, carpark areas: only an id and a polygon."""


class StopLine(MapObject):
    @cached_property
    def stop_line_type(self) -> StopLineType:
        table = self._api._table("stop_polygons")
        value = table.ids("stop_polygon_type_fid")[table.row[self.id]]
        return StopLineType(int(value))


class _LaneLike(MapObject):
    """Shared by lanes and lane connectors: baseline path, speed limit, boundaries, parent."""

    _table_name: str
    _baseline_key: str

    def _row(self) -> int:
        return self._api._table(self._table_name).row[self.id]

    @cached_property
    def baseline_linestring(self) -> LineString:
        api = self._api
        row = api._baseline_rows(self._baseline_key).get(self.id)
        if row is None:
            raise MapFormatError(
                f"{api.gpkg_path}: layer 'baseline_paths' has no row with {self._baseline_key} = {self.id}"
            )
        return api._table("baseline_paths").geometries[row]

    @cached_property
    def baseline_path(self) -> np.ndarray:
        """(N, 3) x, y, heading along the driving direction."""
        line = self.baseline_linestring
        if len(line.coords) < 2 or line.length <= 0:
            raise MapFormatError(
                f"{self._api.gpkg_path}: layer 'baseline_paths': baseline of {self.id} has zero length"
            )
        return baseline_path_array(line)

    @property
    def baseline_length(self) -> float:
        return float(self.baseline_linestring.length)

    @cached_property
    def speed_limit_mps(self) -> float | None:
        return self._api._table(self._table_name).floats("speed_limit_mps")[self._row()]

    def _boundary(self, table_name: str, row: int, column: str) -> LineString:
        boundary_id = self._api._table(table_name).ids(column)[row]
        boundaries = self._api._table("boundaries")
        if boundary_id not in boundaries.row:
            raise MapFormatError(
                f"{self._api.gpkg_path}: layer '{table_name}', fid {self._api._table(table_name).fids[row]}: "
                f"column '{column}' = {boundary_id} is not a fid of layer 'boundaries'"
            )
        return boundaries.geometries[boundaries.row[boundary_id]]

    def get_roadblock_id(self) -> str:
        return self.parent.id


class Lane(_LaneLike):
    _table_name = "lanes_polygons"
    _baseline_key = "lane_fid"

    @property
    def incoming_edges(self) -> list[LaneConnector]:
        fids = self._api._connectors_by("entry_lane_fid").get(self.id, [])
        return [self._api._object(L.LANE_CONNECTOR, fid) for fid in fids]

    @property
    def outgoing_edges(self) -> list[LaneConnector]:
        fids = self._api._connectors_by("exit_lane_fid").get(self.id, [])
        return [self._api._object(L.LANE_CONNECTOR, fid) for fid in fids]

    @property
    def parent(self) -> RoadBlock:
        return self._reference("lane_group_fid", L.ROADBLOCK)

    @cached_property
    def index(self) -> int:
        return int(self._api._table(self._table_name).ids("lane_index")[self._row()])

    @property
    def left_boundary(self) -> LineString:
        return self._boundary(self._table_name, self._row(), "left_boundary_fid")

    @property
    def right_boundary(self) -> LineString:
        return self._boundary(self._table_name, self._row(), "right_boundary_fid")


class LaneConnector(_LaneLike):
    _table_name = "lane_connectors"
    _baseline_key = "lane_connector_fid"

    def _polygon_row(self) -> int:
        row = self._api._connector_polygon_rows().get(self.id)
        if row is None:
            raise MapFormatError(
                f"{self._api.gpkg_path}: layer '{LANE_CONNECTOR_POLYGONS}' has no row with "
                f"lane_connector_fid = {self.id}"
            )
        return row

    @cached_property
    def polygon(self) -> shapely.Polygon:
        return self._api._table(LANE_CONNECTOR_POLYGONS).geometries[self._polygon_row()]

    @property
    def linestring(self) -> LineString:
        """The `lane_connectors` line geometry (what proximity queries test)."""
        return self._api._table(self._table_name).geometries[self._row()]

    @property
    def incoming_edges(self) -> list[Lane]:
        return [self._reference("exit_lane_fid", L.LANE)]

    @property
    def outgoing_edges(self) -> list[Lane]:
        return [self._reference("entry_lane_fid", L.LANE)]

    @property
    def parent(self) -> RoadBlockConnector:
        return self._reference("lane_group_connector_fid", L.ROADBLOCK_CONNECTOR)

    @property
    def left_boundary(self) -> LineString:
        return self._boundary(LANE_CONNECTOR_POLYGONS, self._polygon_row(), "left_boundary_fid")

    @property
    def right_boundary(self) -> LineString:
        return self._boundary(LANE_CONNECTOR_POLYGONS, self._polygon_row(), "right_boundary_fid")

    def _stop_line_text(self) -> str | None:
        return self._api._table(self._table_name).texts("traffic_light_stop_line_fids")[self._row()]

    def has_traffic_lights(self) -> bool:
        """Non-empty traffic_light_stop_line_fids (a NULL counts as none, as `bool(None)` does in the devkit)."""
        return bool(self._stop_line_text())

    @property
    def stop_lines(self) -> list[StopLine]:
        """Stop lines crossing the baseline; if none does, the one nearest to the baseline start (devkit rule)."""
        text = self._stop_line_text()
        if text is None:  # the devkit raises AttributeError here; say why instead
            raise MapFormatError(
                f"{self._api.gpkg_path}: layer 'lane_connectors', fid {self.id}: column "
                "'traffic_light_stop_line_fids' is NULL (write '' for no traffic light)"
            )
        ids = [item.strip() for item in text.split(",") if item.strip()]
        candidates = [self._api._object(L.STOP_LINE, fid) for fid in ids]
        crossing = [stop for stop in candidates if stop.polygon.intersects(self.baseline_linestring)]
        if crossing or not candidates:
            return crossing
        start = Point(self.baseline_linestring.coords[0])
        return [min(candidates, key=lambda stop: stop.polygon.distance(start))]


class RoadBlock(MapObject):
    """A lane group (`lane_groups_polygons`)."""

    @property
    def interior_edges(self) -> list[Lane]:
        return [self._api._object(L.LANE, fid) for fid in self._api._lanes_by_group().get(self.id, [])]

    @property
    def incoming_edges(self) -> list[RoadBlockConnector]:
        return [self._api._object(L.ROADBLOCK_CONNECTOR, fid)
                for fid in self._api._group_connectors_by("to_lane_group_fid").get(self.id, [])]

    @property
    def outgoing_edges(self) -> list[RoadBlockConnector]:
        return [self._api._object(L.ROADBLOCK_CONNECTOR, fid)
                for fid in self._api._group_connectors_by("from_lane_group_fid").get(self.id, [])]


class RoadBlockConnector(MapObject):
    """A lane group connector (`lane_group_connectors`)."""

    @property
    def interior_edges(self) -> list[LaneConnector]:
        return [self._api._object(L.LANE_CONNECTOR, fid)
                for fid in self._api._connectors_by("lane_group_connector_fid").get(self.id, [])]

    @property
    def incoming_edges(self) -> list[RoadBlock]:
        return [self._reference("from_lane_group_fid", L.ROADBLOCK)]

    @property
    def outgoing_edges(self) -> list[RoadBlock]:
        return [self._reference("to_lane_group_fid", L.ROADBLOCK)]

    @property
    def intersection(self) -> PolygonMapObject:
        return self._reference("intersection_fid", L.INTERSECTION)


_OBJECT_CLASSES = {
    L.LANE: Lane, L.LANE_CONNECTOR: LaneConnector, L.ROADBLOCK: RoadBlock, L.ROADBLOCK_CONNECTOR: RoadBlockConnector,
    L.STOP_LINE: StopLine, L.INTERSECTION: PolygonMapObject, L.CROSSWALK: PolygonMapObject,
    L.WALKWAYS: PolygonMapObject, L.CARPARK_AREA: PolygonMapObject,
}


class MapAPI:
    """The vector map of one location. Build it with `get_map_api` (cached) or from a gpkg path directly."""

    def __init__(self, gpkg_path, map_name: str):
        self.gpkg_path = Path(gpkg_path)
        self.map_name = normalize_map_name(map_name)
        self._gpkg = GeoPackage(self.gpkg_path)  # is it a GeoPackage at all
        self.projected_crs = self._gpkg.projected_crs()  # meta: the one thing every layer read needs
        self._tables: dict[str, _Table] = {}
        self._failed: dict[str, MapFormatError] = {}  # layers that failed to read or validate, re-raised on use
        self._objects: dict[tuple[SemanticMapLayer, str], MapObject] = {}
        self._memo: dict[tuple, object] = {}

    def __repr__(self) -> str:
        return f"MapAPI({self.map_name!r}, {str(self.gpkg_path)!r})"

    # ------------------------------------------------------------------------------------------- public queries

    def get_proximal_map_objects(self, point_xy, radius: float, layers) -> dict[SemanticMapLayer, list[MapObject]]:
        """Objects of each layer whose geometry intersects the square [x±radius] x [y±radius], kept whole."""
        patch = _square(point_xy, radius)
        result: dict[SemanticMapLayer, list[MapObject]] = {}
        for layer in layers:
            layer = self._object_layer(layer)
            table = self._table(OBJECT_LAYER_TABLES[layer])
            result[layer] = [self._object(layer, table.fids[row]) for row in table.intersecting(patch)]
        return result

    def get_map_object(self, object_id, layer) -> MapObject | None:
        """The object with this id in this layer, or None (NAVSIM relies on None to try the next layer)."""
        layer = self._object_layer(layer)
        object_id = str(object_id)
        if object_id not in self._table(OBJECT_LAYER_TABLES[layer]).row:
            return None
        return self._object(layer, object_id)

    def get_map_objects(self, layer) -> list[MapObject]:
        """Every object of a layer, in file order."""
        layer = self._object_layer(layer)
        return [self._object(layer, fid) for fid in self._table(OBJECT_LAYER_TABLES[layer]).fids]

    def get_all_map_objects(self, point_xy, layer) -> list[MapObject]:
        """Objects whose polygon contains the point (lane connectors by their polygon, as the devkit does)."""
        layer = self._object_layer(layer)
        point = Point(_xy(point_xy))
        if layer == L.LANE_CONNECTOR:
            polygons = self._table(LANE_CONNECTOR_POLYGONS)
            owners = polygons.ids("lane_connector_fid")
            return [self._object(layer, owners[row]) for row in polygons.containing(point)]
        table = self._table(OBJECT_LAYER_TABLES[layer])
        return [self._object(layer, table.fids[row]) for row in table.containing(point)]

    def is_in_layer(self, point_xy, layer) -> bool:
        """Whether a polygon of the layer contains the point (TURN_STOP: stop polygons of that type;
        DRIVABLE_AREA: road segments, intersections, generic drivable areas, carpark areas)."""
        layer = SemanticMapLayer(layer)
        point = Point(_xy(point_xy))
        if layer == L.TURN_STOP:
            table = self._table("stop_polygons")
            types = table.ids("stop_polygon_type_fid")
            return any(int(types[row]) == StopLineType.TURN_STOP for row in table.containing(point))
        if layer == L.DRIVABLE_AREA:
            return any(self._table(name).containing(point).size for name in DRIVABLE_AREA_TABLES)
        if layer == L.LANE_CONNECTOR:
            return bool(self._table(LANE_CONNECTOR_POLYGONS).containing(point).size)
        return bool(self._table(OBJECT_LAYER_TABLES[self._object_layer(layer)]).containing(point).size)

    def get_distance_to_nearest_map_object(self, point_xy, layer) -> tuple[str | None, float | None]:
        """(id, distance) of the object nearest to the point, (None, None) for an empty layer."""
        layer = self._object_layer(layer)
        table = self._table(OBJECT_LAYER_TABLES[layer])
        if not table.fids:
            return None, None
        rows, distances = table.tree.query_nearest(Point(_xy(point_xy)), return_distance=True, all_matches=True)
        best = int(np.min(rows))
        return table.fids[best], float(distances[0])

    def get_drivable_area_map(self, point_xy, radius: float) -> list[DrivableAreaEntry]:
        """NAVSIM's PDM drivable-area map around a point: roadblock polygons, the polygons of every proximal
        roadblock's lanes and roadblock connector's lane connectors, intersections and carpark areas.
        Roadblock-connector polygons themselves are not included (docs/map_format.md)."""
        entries: list[DrivableAreaEntry] = []
        proximal = self.get_proximal_map_objects(point_xy, radius, DRIVABLE_MAP_LAYERS)
        for layer in DRIVABLE_MAP_LAYERS:
            for map_object in proximal[layer]:
                if layer == L.ROADBLOCK:
                    entries.append(DrivableAreaEntry(map_object.id, layer, map_object.polygon))
                if layer in (L.ROADBLOCK, L.ROADBLOCK_CONNECTOR):
                    entries.extend(DrivableAreaEntry(edge.id, edge.layer, edge.polygon)
                                   for edge in map_object.interior_edges)
                else:
                    entries.append(DrivableAreaEntry(map_object.id, layer, map_object.polygon))
        return entries

    def get_proximal_lane_polygons(self, point_xy, radius: float) -> list[DrivableAreaEntry]:
        """Lanes and lane connectors whose POLYGON intersects the square around the point (lanes first)."""
        patch = _square(point_xy, radius)
        lanes = self._table("lanes_polygons")
        entries = [DrivableAreaEntry(lanes.fids[row], L.LANE, lanes.geometries[row])
                   for row in lanes.intersecting(patch)]
        polygons = self._table(LANE_CONNECTOR_POLYGONS)
        owners = polygons.ids("lane_connector_fid")
        entries.extend(DrivableAreaEntry(owners[row], L.LANE_CONNECTOR, polygons.geometries[row])
                       for row in polygons.intersecting(patch))
        return entries

    def get_traffic_light_lane_connectors(self) -> list[LaneConnector]:
        """Lane connectors that have traffic lights (non-empty traffic_light_stop_line_fids): the ids a frame's
        `traffic_lights` entries refer to."""
        return [connector for connector in self.get_map_objects(L.LANE_CONNECTOR) if connector.has_traffic_lights()]

    # ------------------------------------------------------------------------------------------- internals

    @staticmethod
    def _object_layer(layer) -> SemanticMapLayer:
        layer = SemanticMapLayer(layer)
        if layer not in OBJECT_LAYER_TABLES:
            known = ", ".join(name.name for name in OBJECT_LAYER_TABLES)
            raise ValueError(f"layer {layer.name} has no map objects; use one of {known}")
        return layer

    def has_layer(self, name: str) -> bool:
        """Whether the GeoPackage has this table (it is read, and validated, only when first used)."""
        return self._gpkg.has_layer(name)

    def check_layers(self, required=SCORING_TABLES) -> list[MapFormatError]:
        """Read and validate the `required` layers (default: what scoring needs) and every other nuPlan layer the
        file has; the errors found, one per failing layer (a missing required layer is a MapLayerMissing; a
        missing optional one is not an error). Layers that pass stay cached for the queries."""
        names = list(dict.fromkeys([*required, *(n for n in LAYER_SCHEMAS if self._gpkg.has_layer(n))]))
        errors = []
        for name in names:
            try:
                self._table(name)
            except MapFormatError as error:
                errors.append(error)
        return errors

    def _table(self, name: str) -> _Table:
        table = self._tables.get(name)
        if table is None:
            table = self._load(name)
        return table

    def _load(self, name: str) -> _Table:
        """First use of a layer: read, validate, index; a failure is remembered and raised again on every use."""
        error = self._failed.get(name)
        if error is None:
            try:
                if not self._gpkg.has_layer(name):
                    raise self._missing(name)
                table = _Table(self._gpkg.read_layer(name, self.projected_crs))
                if name == "lanes_polygons":
                    self._check_lane_fids(table)
                self._tables[name] = table
                return table
            except MapFormatError as failure:
                error = self._failed[name] = failure
        raise error.with_traceback(None)

    def _missing(self, name: str) -> MapLayerMissing:
        present = [layer for layer in LAYER_SCHEMAS if self._gpkg.has_layer(layer)]
        use = f"; it is needed for {_TABLE_USES[name]}" if name in _TABLE_USES else ""
        return MapLayerMissing(
            f"{self.gpkg_path}: layer '{name}' is missing (map '{self.map_name}'){use}. "
            f"The file has the layers: {', '.join(present) or 'none'}. "
            "Layers are read only when a query needs them, so queries on the others still work; add the layer "
            "(it may be empty) to answer this one.",
            self.gpkg_path, name,
        )

    def _check_lane_fids(self, table: _Table) -> None:
        for fid, lane_fid in zip(table.fids, table.ids("lane_fid")):
            if lane_fid != fid:
                raise MapFormatError(
                    f"{self.gpkg_path}: layer 'lanes_polygons', fid {fid}: column 'lane_fid' is {lane_fid}; "
                    "nuPlan requires lane_fid == fid"
                )

    def _object(self, layer: SemanticMapLayer, object_id: str) -> MapObject:
        key = (layer, object_id)
        found = self._objects.get(key)
        if found is None:
            found = self._objects[key] = _OBJECT_CLASSES[layer](self, object_id, layer)
        return found

    def _memoized(self, key: tuple, build):
        if key not in self._memo:
            self._memo[key] = build()
        return self._memo[key]

    def _connectors_by(self, column: str) -> dict[str, list[str]]:
        return self._memoized(("lc", column), lambda: self._table("lane_connectors").group_rows(column))

    def _group_connectors_by(self, column: str) -> dict[str, list[str]]:
        return self._memoized(("lgc", column), lambda: self._table("lane_group_connectors").group_rows(column))

    def _lanes_by_group(self) -> dict[str, list[str]]:
        return self._memoized(("lanes",), lambda: self._table("lanes_polygons").group_rows("lane_group_fid"))

    def _baseline_rows(self, key: str) -> dict[str, int]:
        owner = "lane" if key == "lane_fid" else "lane connector"
        return self._memoized(("baseline", key), lambda: self._table("baseline_paths").unique_rows(key, owner))

    def _connector_polygon_rows(self) -> dict[str, int]:
        return self._memoized(
            ("lc_polygon",),
            lambda: self._table(LANE_CONNECTOR_POLYGONS).unique_rows("lane_connector_fid", "lane connector"),
        )


@functools.lru_cache(maxsize=32)
def _cached_map_api(gpkg_path: str, mtime_ns: int, map_name: str) -> MapAPI:
    return MapAPI(gpkg_path, map_name)


def get_map_api(maps_root, map_name: str, map_version: str = DEFAULT_MAP_VERSION) -> MapAPI:
    """The MapAPI of a location in a nuPlan maps root (NAVSIM's `get_maps_api`), cached per file and mtime."""
    path = resolve_gpkg_path(maps_root, map_name, map_version).resolve()
    return _cached_map_api(str(path), os.stat(path).st_mtime_ns, normalize_map_name(map_name))
