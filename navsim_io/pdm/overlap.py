"""Vectorized intersection tests between convex polygons (boxes, segments) by the separating-axis theorem.

Equivalent to shapely's `intersects` on the same vertices (touching counts as intersecting) but evaluated for
millions of (ego box, object box) pairs at once, which is what makes batched scoring fast.
"""

from __future__ import annotations

import numpy as np


def _edge_normals(poly: np.ndarray) -> np.ndarray:
    """(..., K, 2) vertices -> (..., K, 2) (unnormalised) normals of the edges v_k -> v_{k+1}."""
    k = poly.shape[-2]
    edges = poly[..., (np.arange(k) + 1) % k, :] - poly
    return np.stack([-edges[..., 1], edges[..., 0]], axis=-1)


def _separated(axes: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """True where some axis of (..., K, 2) strictly separates the projections of a (..., Na, 2) and b (..., Nb, 2)."""
    pa = np.einsum("...kd,...nd->...kn", axes, a)
    pb = np.einsum("...kd,...nd->...kn", axes, b)
    return np.any((pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1)), axis=-1)


def convex_intersects(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether convex polygons a (..., Na, 2) and b (..., Nb, 2) (broadcast) intersect, boundaries included.

    A 2-vertex "polygon" is a segment: its single edge normal is tested twice, which is harmless.
    """
    lead = np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = np.broadcast_to(a, lead + a.shape[-2:])
    b = np.broadcast_to(b, lead + b.shape[-2:])
    axes = np.concatenate([_edge_normals(a), _edge_normals(b)], axis=-2)
    return ~_separated(axes, a, b)


