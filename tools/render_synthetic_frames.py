"""Render a few frames of a (synthetic) NAVSIM dataset to PNG for checking by eye.

Each PNG: the three front cameras stitched (L0 | F0 | R0) with the annotated boxes drawn as wireframes and the
traffic lights listed, above a bird's-eye view of the merged LiDAR (64 m around the ego) with the boxes. If the
world is right, painted cars sit inside their wireframes and LiDAR returns fill the boxes.

    python tools/render_synthetic_frames.py data=<dataset root> split=test frames=4 out=exp/synthetic_frames
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from demo_cli import run_command
from navsim_io import vehicle
from navsim_io.config import ConfigError, parse_tool_args
from navsim_io.geometry import box_corners
from navsim_io.logs import read_log
from navsim_io.paths import logs_dir, sensor_blobs_dir
from navsim_io.sensors import CameraCalibration, project_points, read_jpeg, read_pcd

DEFAULTS = {"data": None, "split": "test", "log": None, "frames": 4, "stride": 8, "out": "exp/synthetic_frames",
            "preset": "default"}
CATEGORY_BGR = {"vehicle": (0, 200, 255), "pedestrian": (255, 80, 255), "bicycle": (255, 255, 0),
                "traffic_cone": (0, 128, 255), "barrier": (0, 0, 255), "czone_sign": (0, 160, 255),
                "generic_object": (200, 200, 200)}
_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def box_wireframe_points(box: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an ego-frame box [x, y, z, l, w, h, yaw]: bottom ring then top ring."""
    xy = box_corners(box[0], box[1], box[6], box[3], box[4])
    bottom = np.column_stack([xy, np.full(4, box[2] - box[5] / 2)])
    top = np.column_stack([xy, np.full(4, box[2] + box[5] / 2)])
    return np.vstack([bottom, top])


def draw_camera(image_rgb: np.ndarray, cam: dict, frame: dict) -> np.ndarray:
    img = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
    calib = CameraCalibration.from_cam_dict(cam)
    for box, name in zip(frame["anns"]["gt_boxes"], frame["anns"]["gt_names"]):
        pts = box_wireframe_points(box)
        uv, _ = project_points(pts, calib, img.shape[:2])
        p_cam = (pts - calib.sensor2lidar_translation) @ calib.sensor2lidar_rotation
        if np.any(p_cam[:, 2] < 0.5):
            continue
        for a, b in _EDGES:
            cv2.line(img, tuple(int(v) for v in uv[a]), tuple(int(v) for v in uv[b]),
                     CATEGORY_BGR.get(str(name), (255, 255, 255)), 1, cv2.LINE_AA)
    return img


def draw_bev(points: np.ndarray, frame: dict, size: int = 512, extent: float = 32.0) -> np.ndarray:
    bev = np.zeros((size, size, 3), dtype=np.uint8)
    scale = size / (2 * extent)

    def to_px(xy):  # ego x up, y left
        return np.column_stack([size / 2 - xy[:, 1] * scale, size / 2 - xy[:, 0] * scale])

    px = to_px(points[:2].T)
    ok = (px[:, 0] >= 0) & (px[:, 0] < size) & (px[:, 1] >= 0) & (px[:, 1] < size)
    z = points[2, ok]
    colour = np.clip(np.column_stack([80 + 40 * z, 120 + 20 * z, 255 - 30 * z]), 0, 255).astype(np.uint8)
    colour[z < 0.15] = (np.clip(points[3, ok][z < 0.15] * 3 + 40, 0, 255)[:, None]).astype(np.uint8)
    r, c = px[ok, 1].astype(int), px[ok, 0].astype(int)
    bev[r, c] = colour
    high = z >= 0.15  # returns from objects: 2x2 dots so they stand out from the ground rings
    bev[np.minimum(r[high] + 1, size - 1), c[high]] = colour[high]
    bev[r[high], np.minimum(c[high] + 1, size - 1)] = colour[high]
    for box, name in zip(frame["anns"]["gt_boxes"], frame["anns"]["gt_names"]):
        corners = to_px(box_corners(box[0], box[1], box[6], box[3], box[4]))
        cv2.polylines(bev, [np.round(corners).astype(np.int32)], True, CATEGORY_BGR.get(str(name), (255, 255, 255)),
                      1, cv2.LINE_AA)
    ego = to_px(box_corners(vehicle.REAR_AXLE_TO_CENTER, 0.0, 0.0, vehicle.LENGTH, vehicle.WIDTH))
    cv2.fillPoly(bev, [np.round(ego).astype(np.int32)], (60, 220, 60))
    return bev


def render_frame(data_root: Path, split: str, frame: dict) -> np.ndarray:
    blobs = sensor_blobs_dir(data_root, split)
    cams = [draw_camera(read_jpeg(blobs / frame["cams"][c]["data_path"]), frame["cams"][c], frame)
            for c in ("CAM_L0", "CAM_F0", "CAM_R0")]
    strip = np.hstack(cams)
    points = read_pcd(blobs / frame["lidar_path"])
    bev = draw_bev(points, frame, size=strip.shape[0] * 2)
    canvas = np.zeros((strip.shape[0] + bev.shape[0], max(strip.shape[1], bev.shape[1]), 3), dtype=np.uint8)
    canvas[:strip.shape[0], :strip.shape[1]] = strip
    canvas[strip.shape[0]:, :bev.shape[1]] = bev
    command = ["left", "straight", "right", "unknown"][int(np.argmax(frame["driving_command"]))]
    reds = sum(bool(r) for _, r in frame["traffic_lights"])
    v = frame["ego_dynamic_state"]
    lines = [f"token {frame['token']}", f"command {command}", f"speed {np.hypot(v[0], v[1]):.1f} m/s",
             f"lights {len(frame['traffic_lights'])} ({reds} red)", f"boxes {len(frame['anns']['gt_boxes'])}",
             f"lidar {points.shape[1]} pts"]
    for i, text in enumerate(lines):
        cv2.putText(canvas, text, (bev.shape[1] + 10, strip.shape[0] + 22 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def run(argv) -> int:
    cfg = parse_tool_args(argv, DEFAULTS, __doc__)
    if cfg["data"] is None:
        from navsim_io.synthetic import ensure_dataset
        data_root = ensure_dataset(preset=cfg["preset"])
    else:
        data_root = Path(cfg["data"])
    logs = sorted(logs_dir(data_root, cfg["split"]).glob("*.pkl"))
    if cfg["log"]:
        logs = [p for p in logs if p.stem == cfg["log"]]
    if not logs:
        raise ConfigError(f"no logs in {logs_dir(data_root, cfg['split'])}")
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    frames = read_log(logs[0])
    for k in range(int(cfg["frames"])):
        index = min(k * int(cfg["stride"]), len(frames) - 1)
        path = out / f"{logs[0].stem}_{index:03d}.png"
        cv2.imwrite(str(path), render_frame(data_root, cfg["split"], frames[index]))
        print(path)
    return 0


def main(argv=None) -> int:
    return run_command(lambda: run(argv), on_interrupt="rerun the same command")


if __name__ == "__main__":
    raise SystemExit(main())
