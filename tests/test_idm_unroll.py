"""The compiled PDM-Closed unroll's footprint-to-object distance agrees with GEOS (shapely).

The unroll as a whole is checked end to end by the acceptance scenarios without a given reference."""

import numpy as np
import pytest
import shapely

from navsim_io.geometry import box_corners
from navsim_io.pdm.idm_unroll import polygon_distance


def _ring(polygon) -> np.ndarray:
    return np.asarray(polygon.exterior.coords)[:-1]


def _random_boxes(rng, n):
    return box_corners(rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(-np.pi, np.pi, n),
                       rng.uniform(0.5, 6.0, n), rng.uniform(0.5, 3.0, n))


def test_box_distances_match_geos():
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 400), _random_boxes(rng, 400)
    ours = np.array([polygon_distance(x, y) for x, y in zip(a, b)])
    theirs = shapely.distance(shapely.polygons(a), shapely.polygons(b))
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-9)
    assert (ours == 0).any() and (ours > 0).any()  # both touching and separated pairs were drawn


@pytest.mark.parametrize("case, expected", [
    ("contained", 0.0),  # the box lies inside the L without touching its boundary
    ("overlapping", 0.0),
    ("apart", None),  # compared with GEOS
    ("in the notch", None),  # inside the L's bounding box but outside the L
])
def test_nonconvex_polygon_cases(case, expected):
    l_shape = np.array([[0, 0], [10, 0], [10, 3], [3, 3], [3, 10], [0, 10]], dtype=float)
    boxes = {"contained": box_corners(1.5, 5.0, 0.0, 2.0, 1.0), "overlapping": box_corners(3.0, 2.0, 0.3, 4.0, 2.0),
             "apart": box_corners(20.0, -4.0, 0.7, 4.0, 2.0), "in the notch": box_corners(7.0, 7.0, 0.2, 3.0, 1.5)}
    box = boxes[case]
    ours = polygon_distance(box, l_shape)
    theirs = shapely.distance(shapely.Polygon(box), shapely.Polygon(l_shape))
    assert ours == pytest.approx(theirs, abs=1e-12)
    if expected is not None:
        assert ours == expected
    else:
        assert ours > 0


def test_lane_connector_like_polygon_matches_geos():
    # A curved connector polygon (many vertices, non-convex) against boxes around it.
    t = np.linspace(0, np.pi / 2, 25)
    outer = np.stack([12 * np.cos(t), 12 * np.sin(t)], -1)
    inner = np.stack([8 * np.cos(t[::-1]), 8 * np.sin(t[::-1])], -1)
    connector = shapely.Polygon(np.concatenate([outer, inner]))
    rng = np.random.default_rng(1)
    boxes = box_corners(rng.uniform(-5, 15, 300), rng.uniform(-5, 15, 300), rng.uniform(-np.pi, np.pi, 300), 5.176,
                        2.297)
    ours = np.array([polygon_distance(b, _ring(connector)) for b in boxes])
    theirs = shapely.distance(shapely.polygons(boxes), connector)
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-9)
