"""The one exception type of the maps package, so callers can catch every map-format problem at once."""


class MapFormatError(ValueError):
    """A maps root or GeoPackage that breaks the nuPlan map format; the message names file, layer, fid and column."""
