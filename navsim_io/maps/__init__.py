"""nuPlan maps without GDAL: GeoPackage reader and writer, maps-root layout, and NAVSIM's MapAPI."""

from navsim_io.maps.api import (
    DrivableAreaEntry,
    Lane,
    LaneConnector,
    MapAPI,
    MapObject,
    PolygonMapObject,
    RoadBlock,
    RoadBlockConnector,
    StopLine,
    get_map_api,
)
from navsim_io.maps.errors import MapCrsError, MapFormatError, MapGeometryError, MapLayerMissing
from navsim_io.maps.layers import SemanticMapLayer, StopLineType
from navsim_io.maps.roots import (
    DEFAULT_MAP_VERSION,
    LOCATION_UTM_EPSG,
    MAP_LOCATION_ALIASES,
    MAP_LOCATIONS,
    normalize_map_name,
    resolve_gpkg_path,
)

__all__ = [
    "DEFAULT_MAP_VERSION", "DrivableAreaEntry", "LOCATION_UTM_EPSG", "Lane", "LaneConnector", "MAP_LOCATIONS",
    "MAP_LOCATION_ALIASES", "MapAPI", "MapCrsError", "MapFormatError", "MapGeometryError", "MapLayerMissing",
    "MapObject", "PolygonMapObject", "RoadBlock", "RoadBlockConnector", "SemanticMapLayer", "StopLine",
    "StopLineType", "get_map_api", "normalize_map_name", "resolve_gpkg_path",
]
