"""nuPlan's semantic layer enum and the GeoPackage layer schemas (docs/map_format.md).

The writer and the reader share these tables so that a column the writer guarantees is exactly a column the reader
relies on: one list of layers, geometry types, id columns and what each id column points at.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class SemanticMapLayer(IntEnum):
    """nuPlan's `SemanticMapLayer` (names and values identical, nuplan maps_datatypes.py)."""

    LANE = 0
    INTERSECTION = 1
    STOP_LINE = 2
    TURN_STOP = 3
    CROSSWALK = 4
    DRIVABLE_AREA = 5
    YIELD = 6
    TRAFFIC_LIGHT = 7
    STOP_SIGN = 8
    EXTENDED_PUDO = 9
    SPEED_BUMP = 10
    LANE_CONNECTOR = 11
    BASELINE_PATHS = 12
    BOUNDARIES = 13
    WALKWAYS = 14
    CARPARK_AREA = 15
    PUDO = 16
    ROADBLOCK = 17
    ROADBLOCK_CONNECTOR = 18


class StopLineType(IntEnum):
    """Values of `stop_polygons.stop_polygon_type_fid` (nuPlan `StopLineType`)."""

    PED_CROSSING = 0
    STOP_SIGN = 1
    TRAFFIC_LIGHT = 2
    TURN_STOP = 3
    YIELD = 4
    UNKNOWN = 5


REQUIRED = object()  # sentinel: the column has no default, every record must give a non-NULL value
SELF_FID = object()  # sentinel: the column defaults to the record's own fid (lanes_polygons.lane_fid)


@dataclass(frozen=True)
class Column:
    """One attribute column of a layer.

    `default` is REQUIRED (non-NULL value must be given), SELF_FID, or a value written when the record omits it
    (None = NULL). `ref` names the layer whose fid the value must be; `ref_list` marks a comma-separated TEXT list
    of such fids. `core` columns are always written; the others only when some record of the layer gives them.
    """

    name: str
    sql_type: str
    default: object = None
    ref: str | None = None
    ref_list: bool = False
    core: bool = True


def _extra(name: str, sql_type: str) -> Column:
    return Column(name, sql_type, default=None, core=False)


@dataclass(frozen=True)
class LayerSchema:
    name: str
    geometry_type: str  # GeoPackage geometry_type_name
    columns: tuple[Column, ...]


_INT, _REAL, _TEXT = "INTEGER", "REAL", "TEXT"

# Layers that the devkit's NuPlanMap needs in a used location (docs/map_format.md), in writing order.
LAYER_SCHEMAS: dict[str, LayerSchema] = {
    schema.name: schema
    for schema in (
        LayerSchema("lane_groups_polygons", "POLYGON", (
            _extra("left_boundary_fid", _INT), _extra("right_boundary_fid", _INT),
            _extra("from_edge_fid", _INT), _extra("to_edge_fid", _INT), _extra("creator_id", _TEXT),
        )),
        LayerSchema("intersections", "POLYGON", (
            _extra("intersection_type_fid", _INT), _extra("is_mini", _INT), _extra("creator_id", _TEXT),
        )),
        LayerSchema("lane_group_connectors", "POLYGON", (
            Column("from_lane_group_fid", _INT, REQUIRED, ref="lane_groups_polygons"),
            Column("to_lane_group_fid", _INT, REQUIRED, ref="lane_groups_polygons"),
            Column("intersection_fid", _INT, REQUIRED, ref="intersections"),
            _extra("left_boundary_fid", _INT), _extra("right_boundary_fid", _INT),
            _extra("from_edge_fid", _INT), _extra("to_edge_fid", _INT), _extra("creator_id", _TEXT),
        )),
        LayerSchema("boundaries", "LINESTRING", (
            _extra("boundary_type_fid", _INT), _extra("boundary_segment_fids", _TEXT),
            _extra("has_reflectors", _INT), _extra("creator_id", _TEXT),
        )),
        LayerSchema("lanes_polygons", "POLYGON", (
            Column("lane_fid", _INT, SELF_FID, ref="lanes_polygons"),
            Column("lane_group_fid", _INT, REQUIRED, ref="lane_groups_polygons"),
            Column("lane_index", _INT, REQUIRED),
            Column("left_boundary_fid", _INT, REQUIRED, ref="boundaries"),
            Column("right_boundary_fid", _INT, REQUIRED, ref="boundaries"),
            Column("speed_limit_mps", _REAL, None),
            _extra("lane_type_fid", _INT), _extra("from_edge_fid", _INT), _extra("to_edge_fid", _INT),
            _extra("width", _REAL), _extra("name", _TEXT), _extra("creator_id", _TEXT),
        )),
        LayerSchema("stop_polygons", "POLYGON", (
            Column("stop_polygon_type_fid", _INT, REQUIRED),
            _extra("lane_group_fid", _INT), _extra("lane_fids", _TEXT), _extra("lane_connector_fids", _TEXT),
            _extra("traffic_light_fids", _TEXT), _extra("crosswalk_fids", _TEXT), _extra("creator_id", _TEXT),
        )),
        LayerSchema("lane_connectors", "LINESTRING", (
            Column("exit_lane_fid", _INT, REQUIRED, ref="lanes_polygons"),
            Column("entry_lane_fid", _INT, REQUIRED, ref="lanes_polygons"),
            Column("lane_group_connector_fid", _INT, REQUIRED, ref="lane_group_connectors"),
            Column("traffic_light_stop_line_fids", _TEXT, "", ref="stop_polygons", ref_list=True),
            Column("speed_limit_mps", _REAL, None),
            _extra("intersection_fid", _INT), _extra("exit_lane_group_fid", _INT),
            _extra("entry_lane_group_fid", _INT), _extra("turn_type_fid", _INT), _extra("creator_id", _TEXT),
        )),
        LayerSchema("gen_lane_connectors_scaled_width_polygons", "POLYGON", (
            Column("lane_connector_fid", _INT, REQUIRED, ref="lane_connectors"),
            Column("left_boundary_fid", _INT, REQUIRED, ref="boundaries"),
            Column("right_boundary_fid", _INT, REQUIRED, ref="boundaries"),
            _extra("baseline_path_fid", _INT), _extra("from_edge_fid", _INT), _extra("to_edge_fid", _INT),
        )),
        LayerSchema("baseline_paths", "LINESTRING", (
            Column("lane_fid", _INT, None, ref="lanes_polygons"),
            Column("lane_connector_fid", _INT, None, ref="lane_connectors"),
            _extra("path_type_fid", _INT), _extra("creator_id", _TEXT),
        )),
        LayerSchema("crosswalks", "POLYGON", (
            _extra("intersection_fids", _TEXT), _extra("lane_fids", _TEXT), _extra("is_marked", _INT),
            _extra("creator_id", _TEXT),
        )),
        LayerSchema("walkways", "POLYGON", (_extra("creator_id", _TEXT),)),
        LayerSchema("carpark_areas", "POLYGON", (_extra("heading", _REAL), _extra("creator_id", _TEXT))),
        LayerSchema("generic_drivable_areas", "POLYGON", (_extra("creator_id", _TEXT),)),
        LayerSchema("road_segments", "POLYGON", (_extra("lane_group_fids", _TEXT), _extra("creator_id", _TEXT))),
        LayerSchema("traffic_lights", "POINT", (_extra("ori_mean_yaw", _REAL), _extra("creator_id", _TEXT))),
    )
}

# traffic_lights is harmless when missing (docs/map_format.md); the writer always writes every other schema layer.
# The reader needs none of them up front: a layer is read when a query first needs it.
OPTIONAL_LAYERS = frozenset({"traffic_lights"})
MANDATORY_LAYERS = tuple(name for name in LAYER_SCHEMAS if name not in OPTIONAL_LAYERS)

# The layers NAVSIM scoring reads (navsim_io.pdm: route roadblocks and their correction, lanes and centerline,
# PDM drivable-area map with lane-connector polygons, intersections and carpark areas). A map holding only these
# can be scored; tools/check_dataset.py requires them.
SCORING_TABLES = (
    "lane_groups_polygons", "lane_group_connectors", "lanes_polygons", "lane_connectors",
    "gen_lane_connectors_scaled_width_polygons", "baseline_paths", "intersections", "carpark_areas",
)

# nuPlan NuPlanMap._vector_layer_mapping for the layers that have map objects (get_map_object / proximal).
OBJECT_LAYER_TABLES: dict[SemanticMapLayer, str] = {
    SemanticMapLayer.LANE: "lanes_polygons",
    SemanticMapLayer.LANE_CONNECTOR: "lane_connectors",
    SemanticMapLayer.ROADBLOCK: "lane_groups_polygons",
    SemanticMapLayer.ROADBLOCK_CONNECTOR: "lane_group_connectors",
    SemanticMapLayer.INTERSECTION: "intersections",
    SemanticMapLayer.STOP_LINE: "stop_polygons",
    SemanticMapLayer.CROSSWALK: "crosswalks",
    SemanticMapLayer.WALKWAYS: "walkways",
    SemanticMapLayer.CARPARK_AREA: "carpark_areas",
}

# Layers that make up the vector DRIVABLE_AREA pseudo-layer (nuplan_map.py:432-443).
DRIVABLE_AREA_TABLES = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")
