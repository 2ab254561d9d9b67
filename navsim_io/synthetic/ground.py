"""Ground raster of a town: one surface class per 10 cm cell (grass, road, sidewalk, markings, ...).

The world is flat, so what a camera pixel or a LiDAR beam sees on the ground only depends on where it meets z = 0;
looking that point up in one raster gives camera colour and LiDAR intensity from the same source as the map
polygons, which is why painted lanes in the images line up with the lanes in the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.town import Town

GRASS, ROAD, WALKWAY, CARPARK, WHITE, YELLOW, CROSSWALK = range(7)

# RGB colour and LiDAR intensity (0-255 scale, markings are retro-reflective) per surface class.
SURFACE_RGB = np.array([
    [92, 116, 70],     # grass / verge
    [72, 72, 76],      # asphalt
    [158, 154, 146],   # sidewalk
    [88, 86, 90],      # car park
    [228, 228, 224],   # white paint
    [226, 182, 46],    # yellow paint
    [222, 222, 218],   # crosswalk stripes
], dtype=np.uint8)
SURFACE_INTENSITY = np.array([12.0, 8.0, 18.0, 9.0, 70.0, 55.0, 65.0], dtype=np.float32)

RESOLUTION = 0.1
DASH_ON, DASH_OFF = 3.0, 6.0
LINE_WIDTH = 0.15


@dataclass
class GroundRaster:
    """Surface classes on a regular grid; cell (r, c) covers x = x0 + c*res, y = y0 + r*res."""

    classes: np.ndarray
    x0: float
    y0: float
    resolution: float = RESOLUTION

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Surface class of global points (..., 2); GRASS outside the raster."""
        c = np.floor((xy[..., 0] - self.x0) / self.resolution).astype(np.int64)
        r = np.floor((xy[..., 1] - self.y0) / self.resolution).astype(np.int64)
        h, w = self.classes.shape
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        out = np.full(xy.shape[:-1], GRASS, dtype=np.uint8)
        out[inside] = self.classes[r[inside], c[inside]]
        return out


def _fill(canvas: np.ndarray, ring: np.ndarray, value: int, x0: float, y0: float, res: float) -> None:
    pts = np.round(np.column_stack([(ring[:, 0] - x0) / res, (ring[:, 1] - y0) / res]) * 4).astype(np.int32)
    cv2.fillPoly(canvas, [pts], int(value), lineType=cv2.LINE_8, shift=2)


def _polyline_band(line: np.ndarray, width: float) -> np.ndarray:
    return pl.band_polygon(line, width / 2, -width / 2)


def _dashes(line: np.ndarray) -> list[np.ndarray]:
    s = pl.cumulative_length(line)
    out = []
    start = DASH_OFF / 2
    while start + DASH_ON < s[-1]:
        ss = np.linspace(start, start + DASH_ON, 4)
        out.append(pl.pose_at(line, s, ss)[:, :2])
        start += DASH_ON + DASH_OFF
    return out


def build_ground(town: Town, resolution: float = RESOLUTION) -> GroundRaster:
    """Rasterise the town's surfaces, later layers painting over earlier ones."""
    x0, y0, x1, y1 = town.bounds
    h = int(np.ceil((y1 - y0) / resolution))
    w = int(np.ceil((x1 - x0) / resolution))
    canvas = np.full((h, w), GRASS, dtype=np.uint8)
    args = (x0, y0, resolution)
    for poly in town.walkways.values():
        _fill(canvas, np.asarray(poly.exterior.coords), WALKWAY, *args)
    for poly in town.carparks.values():
        _fill(canvas, np.asarray(poly.exterior.coords), CARPARK, *args)
    for g in town.groups.values():
        if not g.is_connector:
            _fill(canvas, np.asarray(g.polygon.exterior.coords), ROAD, *args)
    for poly in town.intersections.values():
        _fill(canvas, np.asarray(poly.exterior.coords), ROAD, *args)
    for line, kind in town.markings:
        if kind == "dashed":
            for dash in _dashes(line):
                _fill(canvas, _polyline_band(dash, LINE_WIDTH), WHITE, *args)
        elif kind == "edge":
            _fill(canvas, _polyline_band(line, LINE_WIDTH), WHITE, *args)
        elif kind == "center":
            _fill(canvas, _polyline_band(line, LINE_WIDTH), YELLOW, *args)
    for poly in town.crosswalks.values():
        _zebra(canvas, poly, *args)
    for poly in town.stop_lines.values():
        _fill(canvas, np.asarray(poly.exterior.coords), WHITE, *args)
    return GroundRaster(canvas, x0, y0, resolution)


def _zebra(canvas: np.ndarray, poly, x0: float, y0: float, res: float) -> None:
    """Crosswalk stripes: 0.5 m bars parallel to the road, clipped to the crosswalk polygon."""
    mask = np.zeros_like(canvas)
    _fill(mask, np.asarray(poly.exterior.coords), 1, x0, y0, res)
    rect = poly.minimum_rotated_rectangle
    corners = np.asarray(rect.exterior.coords)[:4]
    edges = np.diff(np.vstack([corners, corners[:1]]), axis=0)
    lengths = np.linalg.norm(edges, axis=1)
    long_axis = edges[int(np.argmax(lengths))] / lengths.max()  # across the road
    stripes = np.zeros_like(canvas)
    centre = corners.mean(axis=0)
    half = lengths.max() / 2 + 1.0
    along = np.array([-long_axis[1], long_axis[0]])
    for k in np.arange(-half, half, 1.0):
        a = centre + long_axis * k
        b = centre + long_axis * (k + 0.5)
        ring = np.array([a - along * 5, b - along * 5, b + along * 5, a + along * 5])
        _fill(stripes, ring, 1, x0, y0, res)
    canvas[(mask == 1) & (stripes == 1)] = CROSSWALK
