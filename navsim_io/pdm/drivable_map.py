"""NAVSIM's PDMDrivableMap: which map polygons (strictly) contain which points, vectorized over many points."""

from __future__ import annotations

import numpy as np
import shapely

from navsim_io.pdm.world import DRIVABLE_LAYERS, LANE_LAYERS, MapPolygon


class DrivableMap:
    """Roadblock / intersection / carpark polygons (drivable area) and lane / lane-connector polygons."""

    def __init__(self, polygons: list[MapPolygon]):
        self.ids = [p.id for p in polygons]
        self.layers = [p.layer for p in polygons]
        self.geometries = np.array([p.polygon for p in polygons], dtype=object)
        shapely.prepare(self.geometries)
        self.bounds = shapely.bounds(self.geometries).reshape(-1, 4) if len(polygons) else np.zeros((0, 4))
        layers = np.array(self.layers, dtype=object)
        self.drivable = np.isin(layers, DRIVABLE_LAYERS) if len(polygons) else np.zeros(0, bool)
        self.lanes = np.isin(layers, LANE_LAYERS) if len(polygons) else np.zeros(0, bool)
        self.intersections = layers == "intersection" if len(polygons) else np.zeros(0, bool)
        self.index = {pid: i for i, pid in enumerate(self.ids)}

    def contains(self, points: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """(..., 2) points -> (..., n_polygons) bool, strict interior (a point on a boundary is outside).

        Only polygons where `mask` is True are tested; the others are reported False.
        """
        flat = points.reshape(-1, 2)
        out = np.zeros((len(flat), len(self.ids)), dtype=bool)
        for i, geom in enumerate(self.geometries):
            if mask is not None and not mask[i]:
                continue
            x0, y0, x1, y1 = self.bounds[i]
            near = np.flatnonzero((flat[:, 0] >= x0) & (flat[:, 0] <= x1) & (flat[:, 1] >= y0) & (flat[:, 1] <= y1))
            if len(near):
                out[near, i] = shapely.contains_xy(geom, flat[near, 0], flat[near, 1])
        return out.reshape(points.shape[:-1] + (len(self.ids),))

    def covered(self, points: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(..., 2) points -> (...) bool: strictly inside at least one polygon where `mask` is True.

        `contains(points, mask).any(-1)` without testing a point again once a polygon is found to contain it.
        """
        flat = points.reshape(-1, 2)
        out = np.zeros(len(flat), dtype=bool)
        for i in np.flatnonzero(mask):
            x0, y0, x1, y1 = self.bounds[i]
            near = np.flatnonzero(~out & (flat[:, 0] >= x0) & (flat[:, 0] <= x1) & (flat[:, 1] >= y0)
                                  & (flat[:, 1] <= y1))
            if len(near):
                out[near] = shapely.contains_xy(self.geometries[i], flat[near, 0], flat[near, 1])
        return out.reshape(points.shape[:-1])

    def in_intersection(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) -> (...) bool: strictly inside some INTERSECTION polygon (nuPlan `is_in_layer`, 'within')."""
        return self.covered(points, self.intersections)

    def polygon(self, polygon_id: str):
        return self.geometries[self.index[polygon_id]]
