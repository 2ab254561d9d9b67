"""Polyline helpers for the synthetic world: resampling, lateral offsets, arc-length lookups, projection.

Lanes, connectors, sidewalks and the paths agents follow are all 2-D polylines; keeping the arc-length arithmetic
in one place makes every consumer (town builder, traffic, expert, driving command) agree on where "s metres along
a lane" is.
"""

from __future__ import annotations

import numpy as np

from navsim_io.geometry import wrap_angle


def cumulative_length(points: np.ndarray) -> np.ndarray:
    """Arc length (N,) at each vertex of a polyline (N, 2), starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(points: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Resample a polyline at (almost) uniform spacing `step`, keeping both end points."""
    s = cumulative_length(points)
    n = max(int(np.ceil(s[-1] / step)), 1)
    targets = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])], axis=1)


def headings(points: np.ndarray) -> np.ndarray:
    """Heading (N,) of a polyline at each vertex (forward difference; the last vertex repeats)."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def normals(points: np.ndarray) -> np.ndarray:
    """Left unit normals (N, 2) at each vertex, from central-difference tangents."""
    t = np.gradient(points, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset(points: np.ndarray, distance: float) -> np.ndarray:
    """Polyline shifted `distance` metres to the left (negative = right)."""
    return points + normals(points) * distance


def band_polygon(points: np.ndarray, left: float, right: float) -> np.ndarray:
    """Closed ring (M, 2) of the band between lateral offsets `left` > `right` along a polyline."""
    return np.concatenate([offset(points, left), offset(points, right)[::-1]], axis=0)


def pose_at(points: np.ndarray, s_vertices: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses (..., 3) x, y, heading at arc lengths `s` (clamped to the polyline)."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, s_vertices[-1])
    x = np.interp(s, s_vertices, points[:, 0])
    y = np.interp(s, s_vertices, points[:, 1])
    idx = np.clip(np.searchsorted(s_vertices, s, side="right") - 1, 0, len(points) - 2)
    d = points[idx + 1] - points[idx]
    return np.stack([x, y, np.arctan2(d[..., 1], d[..., 0])], axis=-1)


def project(points: np.ndarray, s_vertices: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and signed lateral offset (left positive) of points `xy` (K, 2) on the polyline.

    Each point is projected on every segment and the closest projection wins, so the answer is exact for the
    polyline (not just its vertices).
    """
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    a = points[:-1]
    d = points[1:] - a
    seg_len2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
    rel = xy[:, None, :] - a[None, :, :]
    t = np.clip(np.sum(rel * d[None], axis=2) / seg_len2[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * d[None]
    dist2 = np.sum((xy[:, None, :] - closest) ** 2, axis=2)
    best = np.argmin(dist2, axis=1)
    rows = np.arange(len(xy))
    seg_len = np.sqrt(seg_len2)
    s = s_vertices[best] + t[rows, best] * seg_len[best]
    cross = d[best, 0] * rel[rows, best, 1] - d[best, 1] * rel[rows, best, 0]
    lateral = np.sign(cross) * np.sqrt(dist2[rows, best])
    return s, lateral


def curvature(points: np.ndarray) -> np.ndarray:
    """Unsigned curvature (N,) at each vertex from heading change per metre."""
    h = headings(points)
    s = cumulative_length(points)
    dh = np.abs(wrap_angle(np.gradient(np.unwrap(h))))
    ds = np.maximum(np.gradient(s), 1e-6)
    return dh / ds


def cubic_bezier(p0, p1, p2, p3, n: int = 64) -> np.ndarray:
    """Points (n, 2) of a cubic Bezier curve."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    p0, p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (p0, p1, p2, p3))
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * (t ** 2) * p2 + (t ** 3) * p3
