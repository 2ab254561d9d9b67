"""A path over the lane graph: a sequence of lanes / connectors joined into one polyline with arc length.

Vehicles (traffic and ego) move by arc length along such a path; lights, stop lines and the lanes a vehicle will
use are all found by arc length, so look-ahead questions ("is the connector I enter in 30 m red?") are one lookup.
"""

from __future__ import annotations

from bisect import bisect_right
from math import atan2

import numpy as np

from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.town import Town


class LanePath:
    def __init__(self, town: Town, lanes: list[int]):
        self.town = town
        self.lanes: list[int] = []
        self.lane_start: list[float] = []
        self.points = np.zeros((0, 2))
        for fid in lanes:
            self.append(fid)

    def append(self, fid: int) -> None:
        pts = self.town.lanes[fid].centerline
        start = 0.0 if not self.lanes else float(self.s[-1])
        if len(self.points):
            gap = np.linalg.norm(self.points[-1] - pts[0])
            pts = pts[1:] if gap < 1e-6 else pts
        self.lanes.append(fid)
        self.lane_start.append(start)
        self.points = np.concatenate([self.points, pts], axis=0)
        self.s = pl.cumulative_length(self.points)
        self.kappa = pl.curvature(self.points)
        self.h = pl.headings(self.points)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def lane_end(self, index: int) -> float:
        return self.lane_start[index + 1] if index + 1 < len(self.lanes) else self.length

    def lane_index_at(self, s: float) -> int:
        return min(max(bisect_right(self.lane_start, s) - 1, 0), len(self.lanes) - 1)

    def pose(self, s) -> np.ndarray:
        """Pose (x, y, heading) at arc length s; scalars take a fast path (called per vehicle per step)."""
        if np.ndim(s):
            return pl.pose_at(self.points, self.s, s)
        n = len(self.s)
        i = int(np.searchsorted(self.s, s, side="right")) - 1
        i = min(max(i, 0), n - 2)
        s0, s1 = self.s[i], self.s[i + 1]
        a = min(max((s - s0) / max(s1 - s0, 1e-9), 0.0), 1.0)
        p0, p1 = self.points[i], self.points[i + 1]
        return np.array([p0[0] + a * (p1[0] - p0[0]), p0[1] + a * (p1[1] - p0[1]),
                         atan2(p1[1] - p0[1], p1[0] - p0[0])])

    def vertices_ahead(self, s: float, distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc lengths, points and headings of the (1 m spaced) vertices from `s` to `s + distance`."""
        i0 = int(np.searchsorted(self.s, s))
        i1 = int(np.searchsorted(self.s, s + distance, side="right"))
        i0 = min(i0, len(self.s) - 1)
        i1 = max(i1, i0 + 1)
        return self.s[i0:i1], self.points[i0:i1], self.h[i0:i1]

    def curve_speed(self, s: float, v_max: float, lat_acc: float, decel: float, horizon: float = 60.0) -> float:
        """Highest speed that lets the vehicle slow down (at `decel`) for every curve within `horizon`."""
        mask = (self.s >= s) & (self.s <= s + horizon)
        if not np.any(mask):
            return v_max
        kappa = np.maximum(self.kappa[mask], 1e-4)
        v_curve = np.sqrt(lat_acc / kappa)
        dist = self.s[mask] - s
        return float(min(v_max, np.min(np.sqrt(v_curve ** 2 + 2 * decel * dist))))
