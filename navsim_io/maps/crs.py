"""Coordinate reference systems of GeoPackage layers, and reprojection to the map's projected CRS.

nuPlan reads every layer with `.to_crs(meta.projectedCoordSystem)` (docs/map_format.md), so the real files may
store lon/lat while the API speaks UTM metres. pyproj is imported only when a layer's CRS differs from the target,
so files stored in their projected CRS (what our writer produces) need nothing beyond the standard library.

Reprojection also checks that the numbers fit the CRS the layer declares: a layer labelled EPSG:4326 that really
holds UTM metres would otherwise turn into infinite polygons (which contain every point, so everything looks
drivable). `reproject` raises `CoordinateProblem` naming the geometry and one offending coordinate.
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
    because it resolves the CRS from organization + organization_coordsys_id (docs/map_format.md).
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


# How far (degrees) lon/lat may lie outside the area of use of the map's projected CRS. UTM stays usable a few
# degrees beyond its zone; a point further away means a wrong label (or swapped axes), not a map at a zone edge.
AREA_OF_USE_MARGIN_DEG = 3.0


class CoordinateProblem(ValueError):
    """A coordinate that does not fit the layer's declared CRS: `index` of the geometry, the stored `xy`, and
    `reason` (a phrase that completes "the coordinate ...")."""

    def __init__(self, index: int, xy: tuple[float, float], reason: str, geographic: bool):
        super().__init__(f"geometry {index}: ({xy[0]!r}, {xy[1]!r}) {reason}")
        self.index = index
        self.xy = xy
        self.reason = reason
        self.geographic = geographic  # the declared CRS is lon/lat


def crs_label(crs: LayerCrs) -> str:
    """`EPSG:4326`, or the start of the WKT definition for a CRS without an EPSG code."""
    if crs.epsg is not None:
        return f"EPSG:{crs.epsg}"
    text = " ".join(crs.definition.split())
    return text if len(text) <= 60 else text[:57] + "..."


def _coordinates(geometries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) coordinates of all geometries and, per coordinate, the index of its geometry."""
    return shapely.get_coordinates(geometries, return_index=True)


def first_non_finite(geometries: np.ndarray) -> tuple[int, tuple[float, float]] | None:
    """(geometry index, (x, y)) of the first NaN/infinite coordinate, or None when all are finite."""
    coords = shapely.get_coordinates(geometries)
    if np.isfinite(coords).all():
        return None
    coords, index = _coordinates(geometries)
    bad = int(np.flatnonzero(~np.isfinite(coords).all(axis=1))[0])
    return int(index[bad]), (float(coords[bad, 0]), float(coords[bad, 1]))


def _degrees_outside(lon: np.ndarray, lat: np.ndarray, bounds: tuple[float, float, float, float]) -> np.ndarray:
    """How many degrees each lon/lat lies outside (west, south, east, north); 0 inside. West > east crosses 180."""
    west, south, east, north = bounds
    dlat = np.maximum(np.maximum(south - lat, lat - north), 0.0)
    if west <= east:
        dlon = np.maximum(np.maximum(west - lon, lon - east), 0.0)
    else:
        inside = (lon >= west) | (lon <= east)
        dlon = np.where(inside, 0.0, np.minimum(west - lon, lon - east))
    return np.maximum(dlon, dlat)


def reproject(geometries: np.ndarray, source: LayerCrs, target: LayerCrs) -> np.ndarray:
    """Transform an array of shapely geometries (None allowed) from `source` to `target`, x = easting/longitude.

    Before: a geographic source must hold |lon| <= 180, |lat| <= 90, within AREA_OF_USE_MARGIN_DEG of the area
    of use of the target CRS (when pyproj knows one). After: every coordinate must be finite. A violation raises
    CoordinateProblem for the first offending coordinate.
    """
    if source.same_as(target):
        return geometries
    import pyproj

    source_crs, target_crs = _pyproj_crs(source), _pyproj_crs(target)
    geographic = bool(source_crs.is_geographic)
    coords, index = _coordinates(geometries)
    if geographic and len(coords):
        lon, lat = coords[:, 0], coords[:, 1]
        out_of_range = ~((np.abs(lon) <= 180.0) & (np.abs(lat) <= 90.0))
        if out_of_range.any():
            bad = int(np.flatnonzero(out_of_range)[0])
            raise CoordinateProblem(int(index[bad]), (float(lon[bad]), float(lat[bad])),
                                    "is not a longitude/latitude (a geographic CRS needs |lon| <= 180, |lat| <= 90)",
                                    geographic)
        area = target_crs.area_of_use
        if area is not None:
            outside = _degrees_outside(lon, lat, area.bounds)
            if (outside > AREA_OF_USE_MARGIN_DEG).any():
                bad = int(np.flatnonzero(outside > AREA_OF_USE_MARGIN_DEG)[0])
                west, south, east, north = area.bounds
                raise CoordinateProblem(
                    int(index[bad]), (float(lon[bad]), float(lat[bad])),
                    f"lies {outside[bad]:.1f} degrees outside the area of use of the map's projected CRS "
                    f"{crs_label(target)} (lon {west:g}..{east:g}, lat {south:g}..{north:g}; "
                    f"{AREA_OF_USE_MARGIN_DEG:g} degrees tolerated)", geographic)
    transformer = pyproj.Transformer.from_crs(source_crs, target_crs, always_xy=True)
    x, y = transformer.transform(coords[:, 0], coords[:, 1])
    moved = np.column_stack([x, y]) if len(coords) else coords
    finite = np.isfinite(moved).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise CoordinateProblem(int(index[bad]), (float(coords[bad, 0]), float(coords[bad, 1])),
                                f"becomes ({moved[bad, 0]}, {moved[bad, 1]}) when reprojected to {crs_label(target)}",
                                geographic)
    return shapely.transform(geometries, lambda _: moved)  # same coordinate order as get_coordinates
