"""Coordinate reference systems of GeoPackage layers, and reprojection to the map's projected CRS.

nuPlan reads every layer with `.to_crs(meta.projectedCoordSystem)` (nuplan_map.md §2.2-2.3), so the real files may
store lon/lat while the API speaks UTM metres. pyproj is imported only when a layer's CRS differs from the target,
so files stored in their projected CRS (what our writer produces) need nothing beyond the standard library.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import shapely

_EPSG_RE = re.compile(r"^\s*epsg\s*:\s*(\d+)\s*$", re.IGNORECASE)

_WGS84_GEOGCS = (
    'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
    'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],'
    'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]]'
)


def parse_epsg(text: str) -> int | None:
    """`"epsg:32611"` (any case) -> 32611; anything else -> None."""
    match = _EPSG_RE.match(text) if isinstance(text, str) else None
    return int(match.group(1)) if match else None


def is_wgs84_utm(epsg: int) -> bool:
    return 32601 <= epsg <= 32660 or 32701 <= epsg <= 32760


def srs_definition(epsg: int) -> tuple[str, str]:
    """(srs_name, WKT definition) for a gpkg_spatial_ref_sys row, built without pyproj.

    WGS 84 and its UTM zones are spelled out; any other code gets the definition "undefined", which GDAL accepts
    because it resolves the CRS from organization + organization_coordsys_id (nuplan_map.md §2.3).
    """
    if epsg == 4326:
        axes = ',AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]'
        return "WGS 84 geodetic", _WGS84_GEOGCS + axes
    if is_wgs84_utm(epsg):
        zone, north = epsg % 100, epsg < 32700
        name = f"WGS 84 / UTM zone {zone}{'N' if north else 'S'}"
        wkt = (
            f'PROJCS["{name}",{_WGS84_GEOGCS},AUTHORITY["EPSG","4326"]],PROJECTION["Transverse_Mercator"],'
            f'PARAMETER["latitude_of_origin",0],PARAMETER["central_meridian",{6 * zone - 183}],'
            f'PARAMETER["scale_factor",0.9996],PARAMETER["false_easting",500000],'
            f'PARAMETER["false_northing",{0 if north else 10000000}],UNIT["metre",1,AUTHORITY["EPSG","9001"]],'
            f'AXIS["Easting",EAST],AXIS["Northing",NORTH],AUTHORITY["EPSG","{epsg}"]]'
        )
        return name, wkt
    return f"EPSG:{epsg}", "undefined"


@dataclass(frozen=True)
class LayerCrs:
    """A CRS as a gpkg_spatial_ref_sys row declares it: an EPSG code when the organization is EPSG, else WKT."""

    epsg: int | None
    definition: str

    @classmethod
    def from_srs_row(cls, organization: str | None, coordsys_id: int | None, definition: str | None) -> LayerCrs:
        if organization is not None and organization.strip().upper() == "EPSG" and coordsys_id is not None:
            return cls(int(coordsys_id), definition or "undefined")
        return cls(None, definition or "undefined")

    @classmethod
    def from_meta_value(cls, value: str) -> LayerCrs:
        """The `meta.projectedCoordSystem` value: `"epsg:NNNNN"` or anything pyproj accepts."""
        return cls(parse_epsg(value), value)

    def same_as(self, other: LayerCrs) -> bool:
        if self.epsg is not None and other.epsg is not None:
            return self.epsg == other.epsg
        return _pyproj_crs(self) == _pyproj_crs(other)


def _pyproj_crs(crs: LayerCrs):
    try:
        import pyproj
    except ImportError as error:  # only reached for a layer stored in a CRS other than the map's projected CRS
        raise ImportError(
            "this map stores a layer in a CRS other than meta.projectedCoordSystem; reprojecting it needs pyproj "
            "(pip install pyproj)"
        ) from error
    return pyproj.CRS.from_epsg(crs.epsg) if crs.epsg is not None else pyproj.CRS.from_user_input(crs.definition)


def reproject(geometries: np.ndarray, source: LayerCrs, target: LayerCrs) -> np.ndarray:
    """Transform an array of shapely geometries (None allowed) from `source` to `target`, x = easting/longitude."""
    if source.same_as(target):
        return geometries
    import pyproj

    transformer = pyproj.Transformer.from_crs(_pyproj_crs(source), _pyproj_crs(target), always_xy=True)

    def transform_xy(coords: np.ndarray) -> np.ndarray:
        x, y = transformer.transform(coords[:, 0], coords[:, 1])
        return np.column_stack([x, y])

    return shapely.transform(geometries, transform_xy)
