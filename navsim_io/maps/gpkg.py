"""GeoPackage reading without GDAL: sqlite3 for the tables, the GeoPackage geometry header by hand, WKB by shapely.

This mirrors what nuplan-devkit gets from pyogrio (docs/map_format.md): the primary key becomes a string id, every
geometry is reprojected from its layer's srs_id to `meta.projectedCoordSystem`, and integer columns are read as
nullable so that a NULL never turns ids into floats like "501.0". The header encoder lives here too, so the
writer and the reader agree on one byte layout.

Opening a file checks only that it is a GeoPackage; each layer is validated when it is read: a missing table raises
MapLayerMissing, a NaN/infinite coordinate MapGeometryError, coordinates that do not fit the declared CRS (or
become non-finite when reprojected) MapCrsError.
"""

from __future__ import annotations

import math
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from navsim_io.maps.crs import CoordinateProblem, LayerCrs, crs_label, first_non_finite, reproject
from navsim_io.maps.errors import MapCrsError, MapFormatError, MapGeometryError, MapLayerMissing

GPKG_MAGIC = b"GP"
# Envelope type (flag bits 1-3) -> number of doubles: none, xy, xyz, xym, xyzm.
_ENVELOPE_DOUBLES = {0: 0, 1: 4, 2: 6, 3: 6, 4: 8}
_FLAG_LITTLE_ENDIAN = 0x01
_FLAG_EMPTY = 0x10
_FLAG_EXTENDED = 0x20


def encode_geometries(geometries, srs_id: int) -> list[bytes]:
    """GeoPackage blobs as GDAL writes them: little-endian header, xy envelope (none for points and empty
    geometries), ISO WKB 2D. Vectorized over a sequence of shapely geometries."""
    geometries = np.asarray(geometries, dtype=object)
    wkbs = shapely.to_wkb(geometries, output_dimension=2, byte_order=1, flavor="iso")
    bounds = shapely.bounds(geometries)
    srs = struct.pack("<i", srs_id)
    blobs = []
    for geometry, wkb, (min_x, min_y, max_x, max_y) in zip(geometries, wkbs, bounds):
        if geometry.is_empty:
            blobs.append(GPKG_MAGIC + bytes([0, _FLAG_LITTLE_ENDIAN | _FLAG_EMPTY]) + srs + wkb)
        elif geometry.geom_type == "Point":
            blobs.append(GPKG_MAGIC + bytes([0, _FLAG_LITTLE_ENDIAN]) + srs + wkb)
        else:
            envelope = struct.pack("<4d", min_x, max_x, min_y, max_y)
            blobs.append(GPKG_MAGIC + bytes([0, _FLAG_LITTLE_ENDIAN | (1 << 1)]) + srs + envelope + wkb)
    return blobs


def wkb_offset(blob: bytes) -> int:
    """Byte offset of the WKB inside a GeoPackage geometry blob; ValueError says what is wrong with the header."""
    if len(blob) < 8 or blob[:2] != GPKG_MAGIC:
        raise ValueError(f"not a GeoPackage geometry blob (starts with {bytes(blob[:4])!r}, expected b'GP')")
    if blob[2] != 0:
        raise ValueError(f"unsupported GeoPackage blob version {blob[2]} (expected 0)")
    flags = blob[3]
    if flags & _FLAG_EXTENDED:
        raise ValueError("extended GeoPackage geometry (flag bit 5) is not supported")
    envelope = (flags >> 1) & 0x07
    if envelope not in _ENVELOPE_DOUBLES:
        raise ValueError(f"invalid envelope type {envelope} in GeoPackage header flags 0x{flags:02x}")
    offset = 8 + 8 * _ENVELOPE_DOUBLES[envelope]
    if len(blob) <= offset:
        raise ValueError(f"blob of {len(blob)} bytes ends inside its {offset}-byte header")
    return offset


@dataclass
class GpkgLayer:
    """One feature table, reprojected: string fids, shapely geometries (None for NULL), raw column values."""

    path: Path
    name: str
    fids: list[str]
    geometries: np.ndarray
    columns: dict[str, list]

    def __len__(self) -> int:
        return len(self.fids)

    def _values(self, column: str) -> list:
        if column not in self.columns:
            raise MapFormatError(
                f"{self.path}: layer '{self.name}' has no column '{column}' (columns: {sorted(self.columns)})"
            )
        return self.columns[column]

    def id_column(self, column: str, required: bool = True) -> list[str | None]:
        """Foreign-key values as nuPlan ids: int 501, float 501.0 and text '501' all become '501'; NULL -> None."""
        out: list[str | None] = []
        for fid, value in zip(self.fids, self._values(column)):
            ident = _as_id(value)
            if ident is None and (required or value is not None):
                what = "is NULL" if value is None or value != value else f"holds {value!r}, not an integer id"
                raise MapFormatError(f"{self.path}: layer '{self.name}', fid {fid}: column '{column}' {what}")
            out.append(ident)
        return out

    def float_column(self, column: str) -> list[float | None]:
        """REAL values with NULL and NaN as None (nuPlan: NaN speed limit -> None)."""
        out: list[float | None] = []
        for fid, value in zip(self.fids, self._values(column)):
            if value is None:
                out.append(None)
                continue
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise MapFormatError(
                    f"{self.path}: layer '{self.name}', fid {fid}: column '{column}' holds {value!r}, not a number"
                ) from None
            out.append(None if math.isnan(number) else number)
        return out

    def text_column(self, column: str) -> list[str | None]:
        return [None if value is None else str(value) for value in self._values(column)]

    def require_geometries(self) -> np.ndarray:
        """The geometry array, after checking no row has a NULL geometry."""
        for fid, geometry in zip(self.fids, self.geometries):
            if geometry is None:
                raise MapFormatError(f"{self.path}: layer '{self.name}', fid {fid}: geometry is NULL")
        return self.geometries


def _as_id(value) -> str | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else None
    if isinstance(value, str) and value.strip().lstrip("-").isdigit():
        return str(int(value))
    return None


class GeoPackage:
    """Read-only access to one map.gpkg: its layers, its `meta` table and its projected CRS."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"GeoPackage not found: {self.path}")
        with self._connect() as connection:
            try:
                self._tables = {
                    row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")
                }
            except sqlite3.DatabaseError as error:
                raise MapFormatError(f"{self.path}: not an SQLite/GeoPackage file ({error})") from None
        for table in ("gpkg_geometry_columns", "gpkg_spatial_ref_sys"):
            if table not in self._tables:
                raise MapFormatError(f"{self.path}: not a GeoPackage: table '{table}' is missing")

    def _connect(self) -> sqlite3.Connection:
        # A fresh read-only connection per read keeps the object safe to use after fork (process pools).
        return sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True)

    def has_layer(self, name: str) -> bool:
        return name in self._tables

    def meta(self) -> dict[str, str]:
        """The `meta` key/value table (registered as attributes or a plain table; both occur)."""
        if "meta" not in self._tables:
            raise MapLayerMissing(f"{self.path}: layer 'meta' is missing (it holds projectedCoordSystem)",
                                  self.path, "meta")
        with self._connect() as connection:
            try:
                rows = connection.execute("SELECT key, value FROM meta").fetchall()
            except sqlite3.DatabaseError as error:
                raise MapFormatError(f"{self.path}: layer 'meta' needs columns key, value ({error})") from None
        return {str(key): str(value) for key, value in rows if key is not None and value is not None}

    def projected_crs(self) -> LayerCrs:
        value = self.meta().get("projectedCoordSystem")
        if value is None:
            raise MapFormatError(f"{self.path}: layer 'meta' has no 'projectedCoordSystem' row")
        return LayerCrs.from_meta_value(value)

    def read_layer(self, name: str, target_crs: LayerCrs | None = None) -> GpkgLayer:
        """Read a feature table; geometries reprojected to `target_crs` (default: the meta projected CRS)."""
        if name not in self._tables:
            raise MapLayerMissing(f"{self.path}: layer '{name}' is missing", self.path, name)
        target_crs = target_crs or self.projected_crs()
        with self._connect() as connection:
            geometry_column, srs_id, layer_crs = self._geometry_column(connection, name)
            table_info = connection.execute(f'PRAGMA table_info("{name}")').fetchall()
            primary_key = self._primary_key(name, table_info)
            attributes = [row[1] for row in table_info if row[1] not in (primary_key, geometry_column)]
            selected = ", ".join(f'"{column}"' for column in [primary_key, geometry_column, *attributes])
            rows = connection.execute(f'SELECT {selected} FROM "{name}"').fetchall()
        fids = self._fids(name, primary_key, rows)
        geometries = self._decode(name, geometry_column, fids, [row[1] for row in rows])
        bad = first_non_finite(geometries)
        if bad is not None:
            raise MapGeometryError(
                f"{self.path}: layer '{name}', fid {fids[bad[0]]}: column '{geometry_column}' holds the non-finite "
                f"coordinate {bad[1]}; every coordinate of a map geometry must be a finite number", self.path, name)
        try:
            geometries = reproject(geometries, layer_crs, target_crs)
        except CoordinateProblem as problem:
            raise MapCrsError(self._crs_message(name, fids[problem.index], problem, srs_id, layer_crs, target_crs),
                              self.path, name) from None
        columns = {column: [row[2 + i] for row in rows] for i, column in enumerate(attributes)}
        return GpkgLayer(self.path, name, fids, geometries, columns)

    def _crs_message(self, name: str, fid: str, problem: CoordinateProblem, srs_id, declared: LayerCrs,
                     target: LayerCrs) -> str:
        kind = "a geographic CRS (lon/lat degrees)" if problem.geographic else "a projected CRS"
        x, y = problem.xy
        message = (f"{self.path}: layer '{name}' declares srs_id {srs_id} = {crs_label(declared)}, {kind}, but "
                   f"fid {fid} has the coordinate ({x:.10g}, {y:.10g}), which {problem.reason}. ")
        if problem.geographic and (abs(x) > 180 or abs(y) > 90) and abs(x) <= 90 and abs(y) <= 180:
            what = ("x and y look swapped: GeoPackage stores x = longitude, y = latitude; rewrite the geometries "
                    "in that order")
        elif problem.geographic and (abs(x) > 180 or abs(y) > 90):
            what = ("the numbers look like projected metres: if they are in the map's projected CRS "
                    f"{crs_label(target)} (meta.projectedCoordSystem), set the layer's srs_id to ")
            if target.epsg is not None:
                what += (f"{target.epsg}: UPDATE gpkg_geometry_columns SET srs_id = {target.epsg} WHERE table_name = "
                         f"'{name}'; and the same in gpkg_contents (gpkg_spatial_ref_sys needs a row for it)")
            else:
                what += "that CRS's srs_id in gpkg_geometry_columns and gpkg_contents"
        elif problem.geographic:
            what = ("check that x is the longitude and y the latitude (not swapped), and that the layer's srs_id in "
                    "gpkg_geometry_columns / gpkg_contents is the CRS the numbers are really in")
        else:
            what = (f"fix the layer's srs_id (now {srs_id}) in gpkg_geometry_columns / gpkg_contents to the CRS "
                    "the numbers are really in")
        return message + "Probably the layer is mislabelled; " + what + "."

    def _geometry_column(self, connection: sqlite3.Connection, name: str) -> tuple[str, int, LayerCrs]:
        row = connection.execute(
            "SELECT column_name, srs_id FROM gpkg_geometry_columns WHERE table_name = ?", (name,)
        ).fetchone()
        if row is None:
            raise MapFormatError(f"{self.path}: layer '{name}' is not registered in gpkg_geometry_columns")
        column, srs_id = row
        srs = connection.execute(
            "SELECT organization, organization_coordsys_id, definition FROM gpkg_spatial_ref_sys WHERE srs_id = ?",
            (srs_id,),
        ).fetchone()
        crs = None if srs is None else LayerCrs.from_srs_row(*srs)
        if srs_id in (0, -1) or crs is None or (crs.epsg is None and crs.definition.strip().lower() == "undefined"):
            raise MapCrsError(
                f"{self.path}: layer '{name}' has srs_id {srs_id}, which is not a defined CRS in "
                "gpkg_spatial_ref_sys (nuplan-devkit fails on it with 'Cannot transform naive geometries')",
                self.path, name,
            )
        return column, srs_id, crs

    def _primary_key(self, name: str, table_info: list) -> str:
        keys = [row[1] for row in table_info if row[5]]
        if len(keys) == 1:
            return keys[0]
        if any(row[1] == "fid" for row in table_info):
            return "fid"
        raise MapFormatError(f"{self.path}: layer '{name}' has no single primary-key column and no 'fid' column")

    def _fids(self, name: str, primary_key: str, rows: list) -> list[str]:
        fids: list[str] = []
        seen: set[str] = set()
        for index, row in enumerate(rows):
            fid = _as_id(row[0])
            if fid is None:
                what = "is NULL" if row[0] is None else f"holds {row[0]!r}, not an integer"
                raise MapFormatError(f"{self.path}: layer '{name}', row {index}: id column '{primary_key}' {what}")
            if fid in seen:
                raise MapFormatError(f"{self.path}: layer '{name}': id {fid} appears twice in '{primary_key}'")
            seen.add(fid)
            fids.append(fid)
        return fids

    def _decode(self, name: str, column: str, fids: list[str], blobs: list) -> np.ndarray:
        wkbs = np.empty(len(blobs), dtype=object)
        for index, blob in enumerate(blobs):
            if blob is None:
                continue
            try:
                if not isinstance(blob, (bytes, memoryview)):
                    raise ValueError(f"stored as {type(blob).__name__}, not a BLOB")
                wkbs[index] = bytes(blob[wkb_offset(blob):])
            except ValueError as error:
                raise MapFormatError(
                    f"{self.path}: layer '{name}', fid {fids[index]}: column '{column}': {error}"
                ) from None
        try:
            with np.errstate(invalid="ignore"):  # NaN coordinates are reported by read_layer, with their fid
                return shapely.from_wkb(wkbs)
        except shapely.errors.GEOSException:
            for index, wkb in enumerate(wkbs):  # find the first bad one for the message
                try:
                    shapely.from_wkb(wkb)
                except shapely.errors.GEOSException as error:
                    raise MapFormatError(
                        f"{self.path}: layer '{name}', fid {fids[index]}: column '{column}': invalid WKB ({error})"
                    ) from None
            raise
