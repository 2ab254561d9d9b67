"""The nuPlan maps-root layout: `<map_version>.json`, `<location>/<version>/map.gpkg`, location names and aliases.

nuplan-devkit resolves a map through the JSON's per-location "version" (docs/map_format.md); NAVSIM hard-codes the
map version "nuplan-maps-v1.0" and the four location names, and its scenario code maps "las_vegas" to the Vegas map.
"""

from __future__ import annotations

import json
from pathlib import Path

from navsim_io.maps.errors import MapFormatError

DEFAULT_MAP_VERSION = "nuplan-maps-v1.0"

MAP_LOCATIONS = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")

# NavSimScenario's remap (navsim_scenario.py:61).
MAP_LOCATION_ALIASES = {"las_vegas": "us-nv-las-vegas-strip"}

# meta.projectedCoordSystem of the real maps (docs/map_format.md, 'Coordinate reference systems').
LOCATION_UTM_EPSG = {
    "sg-one-north": 32648,
    "us-ma-boston": 32619,
    "us-nv-las-vegas-strip": 32611,
    "us-pa-pittsburgh-hazelwood": 32617,
}


def normalize_map_name(map_name: str) -> str:
    """Canonical location name: strips a ".gpkg" suffix like the devkit, resolves NAVSIM's alias, validates."""
    name = str(map_name).replace(".gpkg", "")
    name = MAP_LOCATION_ALIASES.get(name, name)
    if name not in MAP_LOCATIONS:
        raise MapFormatError(
            f"unknown map name {map_name!r}: expected one of {', '.join(MAP_LOCATIONS)} "
            f"(or an alias: {', '.join(MAP_LOCATION_ALIASES)})"
        )
    return name


def metadata_path(maps_root, map_version: str = DEFAULT_MAP_VERSION) -> Path:
    return Path(maps_root) / f"{map_version}.json"


def read_maps_metadata(maps_root, map_version: str = DEFAULT_MAP_VERSION) -> dict:
    """The parsed `<map_version>.json` of a maps root."""
    path = metadata_path(maps_root, map_version)
    if not path.is_file():
        raise FileNotFoundError(
            f"maps metadata not found: {path} (a nuPlan maps root holds {map_version}.json; set NUPLAN_MAPS_ROOT "
            "or pass maps_root)"
        )
    try:
        metadata = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise MapFormatError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(metadata, dict):
        raise MapFormatError(f"{path}: expected a JSON object keyed by location, got {type(metadata).__name__}")
    return metadata


def location_version(maps_root, map_name: str, map_version: str = DEFAULT_MAP_VERSION) -> str:
    """The per-location version folder name recorded in the JSON (e.g. "9.15.1915")."""
    location = normalize_map_name(map_name)
    path = metadata_path(maps_root, map_version)
    entry = read_maps_metadata(maps_root, map_version).get(location)
    if not isinstance(entry, dict) or not isinstance(entry.get("version"), str) or not entry["version"]:
        raise MapFormatError(f"{path}: location '{location}' has no \"version\" string")
    return entry["version"]


def resolve_gpkg_path(maps_root, map_name: str, map_version: str = DEFAULT_MAP_VERSION) -> Path:
    """`<maps_root>/<location>/<version>/map.gpkg`, checked to exist."""
    location = normalize_map_name(map_name)
    version = location_version(maps_root, location, map_version)
    path = Path(maps_root) / location / version / "map.gpkg"
    if not path.is_file():
        raise FileNotFoundError(
            f"map file not found: {path} ({metadata_path(maps_root, map_version)} gives version '{version}' "
            f"for '{location}')"
        )
    return path
