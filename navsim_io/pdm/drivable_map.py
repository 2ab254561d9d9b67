"""NAVSIM's PDMDrivableMap: which map polygons (strictly) contain which points, vectorized over many points.

The point-in-polygon test is compiled: GEOS's ray-crossing count (RayCrossingCounter, as its point locator runs
it for `contains_xy`) over the ring segments that span the point's y, with GEOS's floating-point orientation
filter. Where that filter cannot decide a sign (a point within rounding of an edge line), GEOS itself
(`shapely.contains_xy`) answers, so every result is the one GEOS gives.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from numba import njit

from navsim_io.pdm.world import DRIVABLE_LAYERS, LANE_LAYERS, MapPolygon

_UNDECIDED = -1
_DP_SAFE_EPSILON = 1e-15  # GEOS CGAlgorithmsDD::orientationIndexFilter


@njit(cache=True)
def _orientation(ax, ay, bx, by, cx, cy) -> int:
    """Sign of the turn a -> b -> c by GEOS's orientation filter; 2 where rounding could flip it."""
    detleft = (ax - cx) * (by - cy)
    detright = (ay - cy) * (bx - cx)
    det = detleft - detright
    if detleft > 0.0:
        if detright <= 0.0:
            return int(np.sign(det))
        detsum = detleft + detright
    elif detleft < 0.0:
        if detright >= 0.0:
            return int(np.sign(det))
        detsum = -detleft - detright
    else:
        return int(np.sign(det))
    errbound = _DP_SAFE_EPSILON * detsum
    if det >= errbound or -det >= errbound:
        return int(np.sign(det))
    return 2


@njit(cache=True)
def _locate(px, py, segments, candidates) -> int:
    """1 if (px, py) is strictly inside the polygon whose ring segments (x1, y1, x2, y2) include every one that
    spans py, `segments[candidates]`; 0 outside or on its boundary, _UNDECIDED where an orientation is within
    rounding. The count's result does not depend on the order of the segments."""
    crossings = 0
    undecided = False
    for s in candidates:
        x1, y1, x2, y2 = segments[s, 0], segments[s, 1], segments[s, 2], segments[s, 3]
        if x1 < px and x2 < px:
            continue
        if px == x2 and py == y2:
            return 0
        if y1 == py and y2 == py:
            if min(x1, x2) <= px <= max(x1, x2):
                return 0
            continue
        if (y1 > py and y2 <= py) or (y2 > py and y1 <= py):
            orient = _orientation(x1, y1, x2, y2, px, py)
            if orient == 0:
                return 0
            if orient == 2:
                undecided = True
                continue
            if y2 < y1:
                orient = -orient
            if orient == 1:
                crossings += 1
    if undecided:
        return _UNDECIDED
    return crossings % 2


@njit(cache=True)
def _band(y, y0, height, count) -> int:
    return min(max(int(math.floor((y - y0) / height)), 0), count - 1)


@njit(cache=True)
def _locate_all(points, polygons, bounds, segments, band_first, band_height, band_ptr, band_segments, out) -> None:
    """out[q, j] = _locate of point q in polygon polygons[j] (0 outside the polygon's bounding box), testing only
    the segments listed in the point's horizontal band of the polygon."""
    for j in range(polygons.shape[0]):
        i = polygons[j]
        x0, y0, x1, y1 = bounds[i, 0], bounds[i, 1], bounds[i, 2], bounds[i, 3]
        count = band_first[i + 1] - band_first[i]
        for q in range(points.shape[0]):
            px, py = points[q, 0], points[q, 1]
            if px < x0 or px > x1 or py < y0 or py > y1:
                out[q, j] = 0
            else:
                b = band_first[i] + _band(py, y0, band_height[i], count)
                out[q, j] = _locate(px, py, segments, band_segments[band_ptr[b]:band_ptr[b + 1]])


@njit(cache=True)
def _fill_bands(segments, owner, bounds, first, height):
    """CSR (band -> segment ids) of every segment in each band of its polygon that its y range meets."""
    count = np.zeros(first[-1] + 1, dtype=np.int64)
    lo = np.empty(len(owner), dtype=np.int64)
    hi = np.empty(len(owner), dtype=np.int64)
    for s in range(len(owner)):
        i = owner[s]
        bands = first[i + 1] - first[i]
        lo[s] = first[i] + _band(min(segments[s, 1], segments[s, 3]), bounds[i, 1], height[i], bands)
        hi[s] = first[i] + _band(max(segments[s, 1], segments[s, 3]), bounds[i, 1], height[i], bands)
        for band in range(lo[s], hi[s] + 1):
            count[band + 1] += 1
    ptr = np.cumsum(count)
    fill = ptr[:-1].copy()
    members = np.empty(ptr[-1], dtype=np.int64)
    for s in range(len(owner)):
        for band in range(lo[s], hi[s] + 1):
            members[fill[band]] = s
            fill[band] += 1
    return ptr, members


class _SegmentBands:
    """Every ring segment of every polygon, listed in each horizontal band (of its polygon's bounding box) that
    its y range meets: a point tests only its band's segments, about a handful instead of the whole ring."""

    SEGMENTS_PER_BAND = 2

    def __init__(self, geometries: np.ndarray):
        self.bounds = bounds = shapely.bounds(geometries)
        parts, part_of = shapely.get_parts(geometries, return_index=True)
        rings, ring_of = shapely.get_rings(parts, return_index=True)
        xy, vertex_ring = shapely.get_coordinates(rings, return_index=True)
        same_ring = vertex_ring[1:] == vertex_ring[:-1]
        self.segments = np.ascontiguousarray(np.concatenate([xy[:-1], xy[1:]], axis=1)[same_ring])
        owner = part_of[ring_of[vertex_ring[:-1][same_ring]]]
        counts = np.maximum(np.bincount(owner, minlength=len(geometries)) // self.SEGMENTS_PER_BAND, 1)
        self.first = np.concatenate([[0], np.cumsum(counts)])
        span = bounds[:, 3] - bounds[:, 1]
        self.height = np.where(span > 0, span / counts, 1.0)
        self.band_ptr, self.band_segments = _fill_bands(self.segments, owner, bounds, self.first, self.height)

    def locate(self, points: np.ndarray, polygons: np.ndarray) -> np.ndarray:
        """(Q, 2) points x (J,) polygon indices -> (Q, J) int8 of `_locate`."""
        out = np.empty((len(points), len(polygons)), dtype=np.int8)
        _locate_all(points, polygons, self.bounds, self.segments, self.first, self.height, self.band_ptr,
                    self.band_segments, out)
        return out


class DrivableMap:
    """Roadblock / intersection / carpark polygons (drivable area) and lane / lane-connector polygons."""

    def __init__(self, polygons: list[MapPolygon]):
        self.ids = [p.id for p in polygons]
        self.layers = [p.layer for p in polygons]
        self.geometries = np.array([p.polygon for p in polygons], dtype=object)
        self.bands = _SegmentBands(self.geometries) if len(polygons) else None
        self.drivable = np.array([layer in DRIVABLE_LAYERS for layer in self.layers], dtype=bool)
        self.lanes = np.array([layer in LANE_LAYERS for layer in self.layers], dtype=bool)
        self.intersections = np.array([layer == "intersection" for layer in self.layers], dtype=bool)
        self.index = {pid: i for i, pid in enumerate(self.ids)}

    def contains(self, points: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """(..., 2) points -> (..., n_polygons) bool, strict interior (a point on a boundary is outside).

        Only polygons where `mask` is True are tested; the others are reported False.
        """
        flat = np.ascontiguousarray(points.reshape(-1, 2), dtype=np.float64)
        selected = np.arange(len(self.ids)) if mask is None else np.flatnonzero(mask)
        if len(selected) == 0:
            return np.zeros(points.shape[:-1] + (len(self.ids),), dtype=bool)
        state = self.bands.locate(flat, selected)
        for q, j in zip(*np.nonzero(state == _UNDECIDED)):
            state[q, j] = shapely.contains_xy(self.geometries[selected[j]], flat[q, 0], flat[q, 1])
        out = np.zeros((len(flat), len(self.ids)), dtype=bool)
        out[:, selected] = state > 0
        return out.reshape(points.shape[:-1] + (len(self.ids),))

    def covered(self, points: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(..., 2) points -> (...) bool: strictly inside at least one polygon where `mask` is True."""
        return self.contains(points, mask).any(axis=-1)

    def polygon(self, polygon_id: str):
        return self.geometries[self.index[polygon_id]]
