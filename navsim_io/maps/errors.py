"""Exception types of the maps package: one base class, so callers can catch every map-format problem at once,
and subclasses for the problems a caller may want to tell apart (a layer that is not there, coordinates that do
not fit their CRS, geometry that is not finite). Every message names the map file and the layer."""

from __future__ import annotations


class MapFormatError(ValueError):
    """A maps root or GeoPackage that breaks the nuPlan map format; the message names file, layer, fid and column."""


class _LayerError(MapFormatError):
    """A problem of one layer of one file; `path` and `layer` are kept for callers (and survive pickling)."""

    def __init__(self, message: str, path=None, layer: str | None = None):
        super().__init__(message)
        self.path = path
        self.layer = layer


class MapLayerMissing(_LayerError):
    """A layer that a query (or the caller) needs is not in the GeoPackage. Raised when the layer is first used,
    not when the map is opened: maps holding only some layers answer every query that does not need the others."""


class MapCrsError(_LayerError):
    """A layer's coordinates do not fit the CRS it declares (e.g. UTM metres in a layer labelled EPSG:4326), so
    reprojecting them would give wrong or infinite geometry."""


class MapGeometryError(_LayerError):
    """A geometry with NaN or infinite coordinates (an infinite polygon would count as drivable everywhere)."""
