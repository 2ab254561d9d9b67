"""Intersection tests between convex polygons (boxes, segments) by the separating-axis theorem, compiled.

Equivalent to shapely's `intersects` on the same vertices (touching counts as intersecting) but evaluated for
millions of (ego box, object box) pairs at once, which is what makes batched scoring fast. `box_hit_mask` also
does the candidate search of the collision and TTC checks in the same pass, so no (pose x object) distance
table is ever built.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _separated_by_edges(edges_of, a, b) -> bool:
    """Whether the normal of some edge of polygon `edges_of` strictly separates the projections of a and b."""
    k = edges_of.shape[0]
    for i in range(k):
        j = (i + 1) % k
        nx, ny = -(edges_of[j, 1] - edges_of[i, 1]), edges_of[j, 0] - edges_of[i, 0]
        a_min, a_max = np.inf, -np.inf
        for v in range(a.shape[0]):
            p = nx * a[v, 0] + ny * a[v, 1]
            a_min, a_max = min(a_min, p), max(a_max, p)
        b_min, b_max = np.inf, -np.inf
        for v in range(b.shape[0]):
            p = nx * b[v, 0] + ny * b[v, 1]
            b_min, b_max = min(b_min, p), max(b_max, p)
        if a_max < b_min or b_max < a_min:
            return True
    return False


@njit(cache=True)
def _intersects(a, b) -> bool:
    """Convex polygons a (Na, 2) and b (Nb, 2) intersect (boundaries included); a 2-vertex polygon is a segment
    (its edge normal is tested twice, harmlessly)."""
    return not (_separated_by_edges(a, a, b) or _separated_by_edges(b, a, b))


@njit(cache=True)
def _intersects_pairs(a, b, out) -> None:
    for m in range(a.shape[0]):
        out[m] = _intersects(a[m], b[m])


def convex_intersects(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether convex polygons a (..., Na, 2) and b (..., Nb, 2) (broadcast) intersect, boundaries included."""
    lead = np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = np.ascontiguousarray(np.broadcast_to(a, lead + a.shape[-2:]), dtype=np.float64).reshape((-1,) + a.shape[-2:])
    b = np.ascontiguousarray(np.broadcast_to(b, lead + b.shape[-2:]), dtype=np.float64).reshape((-1,) + b.shape[-2:])
    out = np.empty(len(a), dtype=bool)
    _intersects_pairs(a, b, out)
    return out.reshape(lead)


@njit(cache=True)
def _box_hit_mask(ego_corners, ego_centres, ego_radius, frames, present, centres, radius, corners, out) -> None:
    for p in range(ego_corners.shape[0]):
        for k in range(ego_corners.shape[1]):
            f = frames[k]
            cx, cy = ego_centres[p, k, 0], ego_centres[p, k, 1]
            for n in range(present.shape[1]):
                out[p, k, n] = False
                if present[f, n]:
                    dx, dy = cx - centres[f, n, 0], cy - centres[f, n, 1]
                    if math.sqrt(dx * dx + dy * dy) <= ego_radius + radius[f, n] + 1e-6:
                        out[p, k, n] = _intersects(ego_corners[p, k], corners[f, n])


def box_hit_mask(ego_corners: np.ndarray, ego_centres: np.ndarray, ego_radius: float, frames: np.ndarray,
                 present: np.ndarray, centres: np.ndarray, radius: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(P, K, N) bool: ego polygon (P, K, 4, 2) intersects object n's box at frame frames[k].

    Objects are tested only where present (T, N) and where their centres (T, N, 2) are within the sum of the
    circumscribed radii (ego_radius, radius (T, N)) plus 1 um of the ego centres (P, K, 2).
    """
    out = np.empty(ego_corners.shape[:2] + (present.shape[1],), dtype=bool)
    _box_hit_mask(np.ascontiguousarray(ego_corners), np.ascontiguousarray(ego_centres), float(ego_radius),
                  np.ascontiguousarray(frames, dtype=np.int64), np.ascontiguousarray(present),
                  np.ascontiguousarray(centres), np.ascontiguousarray(radius), np.ascontiguousarray(corners), out)
    return out
