"""Rendering: projection geometry against hand-computed pixels, and drawings that change exactly the expected pixels."""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from e2e.features import stitch_cameras
from e2e.render import (BACKGROUND, GT_COLOR, MODE_COLOR, PLAN_COLOR, BevScene, BevView, Plan, grid, render_bev,
                        render_camera, render_front_stitch, select_best_worst, write_png)
from navsim_io.scene import Camera
from navsim_io.sensors import CameraCalibration, project_points

# A forward camera 1.5 m ahead of the rear axle, 1.5 m above the ground, f = 100 px, principal point (200, 100).
# Optical frame: z forward = ego x, x right = -ego y, y down = -ego z.
K = np.array([[100.0, 0.0, 200.0], [0.0, 100.0, 100.0], [0.0, 0.0, 1.0]])
R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: camera axes in the ego frame
CALIB = CameraCalibration(intrinsics=K, sensor2lidar_rotation=R, sensor2lidar_translation=[1.5, 0.0, 1.5],
                          distortion=np.zeros(5))
H, W = 200, 400


def expected_pixel(x: float, y: float) -> tuple[float, float]:
    """Hand projection of the ground point (x, y, 0): depth x - 1.5, u = 200 - 100 y / d, v = 100 + 150 / d."""
    depth = x - 1.5
    return 200.0 - 100.0 * y / depth, 100.0 + 150.0 / depth


def test_known_point_projects_to_expected_pixel():
    uv, valid = project_points(np.array([[11.5, 0.0, 0.0], [11.5, 2.0, 0.0], [-5.0, 0.0, 0.0]]), CALIB, (H, W))
    np.testing.assert_allclose(uv[:2], [[200.0, 115.0], [180.0, 115.0]], atol=1e-9)
    assert valid.tolist() == [True, True, False]  # behind the camera


def _straight(y: float, xs=np.arange(4.0, 41.0, 4.0)) -> np.ndarray:
    return np.column_stack([xs, np.full(len(xs), y), np.zeros(len(xs))])


def _expected_mask(poses: np.ndarray, thickness: int) -> np.ndarray:
    """Band around the analytically projected path (from x = 3 m, where it enters the image bottom)."""
    xs = np.linspace(3.0, poses[-1, 0], 400)
    ys = np.interp(xs, np.r_[0.0, poses[:, 0]], np.r_[0.0, poses[:, 1]])
    pix = np.array([expected_pixel(x, y) for x, y in zip(xs, ys)])
    mask = np.zeros((H, W), np.uint8)
    cv2.polylines(mask, [np.round(pix).astype(np.int32)], False, 1, thickness + 4)
    return mask.astype(bool)


def test_camera_render_changes_exactly_the_trajectory_pixels():
    image = np.full((H, W, 3), 128, np.uint8)
    poses = _straight(2.0)
    out = render_camera(image, CALIB, Plan(poses), thickness=3)
    changed = np.any(out != image, axis=-1)
    assert image.min() == 128 and image.max() == 128  # the input is untouched
    assert changed.sum() > 100
    assert not (changed & ~_expected_mask(poses, 3)).any()  # nothing drawn off the path
    for x in (6.0, 11.5, 30.0):  # the path passes through its hand-projected pixels, in the plan colour
        u, v = expected_pixel(x, 2.0)
        assert tuple(out[int(round(v)), int(round(u))]) == PLAN_COLOR


def test_modes_faded_best_bold_and_gt_drawn():
    image = np.full((H, W, 3), 128, np.uint8)
    plan = Plan(_straight(2.0), modes=np.stack([_straight(-3.0), _straight(2.0)]), scores=np.array([0.1, 2.0]))
    out = render_camera(image, CALIB, plan, gt=_straight(0.0), thickness=3, mode_alpha=0.5)
    u, v = (int(round(c)) for c in expected_pixel(11.5, 2.0))
    assert tuple(out[v, u]) == PLAN_COLOR  # the best mode is the plan, drawn opaque
    u, v = (int(round(c)) for c in expected_pixel(11.5, -3.0))
    faded = out[v, u].astype(int)
    np.testing.assert_allclose(faded, 0.5 * np.array(MODE_COLOR) + 0.5 * 128, atol=2)
    u, v = (int(round(c)) for c in expected_pixel(11.5, 0.0))
    assert tuple(out[v, u]) == GT_COLOR


def test_front_stitch_uses_features_stitch_and_draws_on_the_centre():
    rng = np.random.default_rng(0)
    images = {n: rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for n in ("cam_l0", "cam_f0", "cam_r0")}
    cams = SimpleNamespace(**{n: Camera(image=im, sensor2lidar_rotation=R, sensor2lidar_translation=[1.5, 0, 1.5],
                                        intrinsics=K, distortion=np.zeros(5)) for n, im in images.items()})
    plain = render_front_stitch(cams, None, width=512, height=128)
    assert np.array_equal(plain, stitch_cameras(images["cam_l0"], images["cam_f0"], images["cam_r0"], 512, 128))
    drawn = render_front_stitch(cams, Plan(_straight(0.0)), width=512, height=128)
    assert drawn.shape == plain.shape and np.any(drawn != plain)
    cams.cam_r0 = Camera()
    with pytest.raises(ValueError, match="cam_r0 was not loaded"):
        render_front_stitch(cams, None)


def test_bev_pixels_of_plan_and_boxes():
    view = BevView(x_min=-16.0, x_max=48.0, y_half=32.0, ppm=8.0)
    np.testing.assert_allclose(view.to_pixel([10.0, 0.0]), [256.0, 304.0])
    np.testing.assert_allclose(view.to_pixel([0.0, 4.0]), [224.0, 384.0])  # left of the car is left in the image
    bev = BevScene(polygons=[("ROADBLOCK", np.array([[-10, -5], [40, -5], [40, 5], [-10, 5]], float))],
                   lane_lines=[], boxes=np.array([[20.0, 12.0, 0.0, 4.0, 2.0]]), box_names=["vehicle"])
    image = render_bev(Plan(np.array([[5.0, 0, 0], [10.0, 0, 0]])), gt=np.array([[5.0, 1.5, 0], [10, 3, 0]]), bev=bev,
                       view=view)
    assert image.shape == (512, 512, 3)
    assert tuple(image[304, 256]) == PLAN_COLOR  # waypoint (10, 0)
    col, row = np.round(view.to_pixel([10.0, 3.0])).astype(int)
    assert tuple(image[row, col]) == GT_COLOR
    col, row = np.round(view.to_pixel([20.0, 12.0])).astype(int)
    assert tuple(image[row, col]) == BACKGROUND  # inside the (outlined) box, off the road polygon
    col, row = np.round(view.to_pixel([22.0, 12.0])).astype(int)  # front edge of the box
    assert tuple(image[row, col]) != BACKGROUND
    col, row = np.round(view.to_pixel([30.0, -3.0])).astype(int)
    assert tuple(image[row, col]) != BACKGROUND  # road polygon filled


def test_report_helpers(tmp_path):
    rows = [{"token": t, "valid": v, "score": s} for t, v, s in
            [("a", True, 0.9), ("b", True, 0.2), ("c", False, math.nan), ("d", True, 0.5), ("e", True, 0.9)]]
    best, worst = select_best_worst(rows, 2)
    assert [r["token"] for r in best] == ["a", "e"] and [r["token"] for r in worst] == ["b", "d"]
    tiles = [np.full((10, 20, 3), 200, np.uint8), np.full((12, 8, 3), 100, np.uint8), np.zeros((5, 5, 3), np.uint8)]
    out = grid(tiles, columns=2, pad=2)
    assert out.shape == (2 * (12 + 2) + 2, 2 * (20 + 2) + 2, 3)
    assert np.all(out[2:12, 2:22] == 200) and np.all(out[2:14, 24:32] == 100)
    path = write_png(tmp_path / "sub" / "grid.png", out)
    assert np.array_equal(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB), out)
