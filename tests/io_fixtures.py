"""Builders of small NAVSIM-format datasets for the navsim_io tests (and the scene-loading benchmark).

Everything is written with the project's own writers (`make_frame`, `write_log`, `write_jpeg`, `write_pcd`), so a
round trip through the readers checks both sides.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navsim_io.logs import CAMERA_CHANNELS, link_frames, make_frame, write_log
from navsim_io.sensors import CameraCalibration, write_jpeg, write_pcd

# Camera yaw in the ego frame (rad) and horizontal field of view (deg), roughly NAVSIM's rig.
_CAMERA_YAW = {"CAM_F0": 0.0, "CAM_L0": 0.96, "CAM_L1": 1.57, "CAM_L2": 2.36, "CAM_R0": -0.96,
               "CAM_R1": -1.57, "CAM_R2": -2.36, "CAM_B0": 3.14159}
MAP_NAME = "us-nv-las-vegas-strip"


def camera_rig(width: int = 192, height: int = 108, fov_deg: float = 64.0) -> dict[str, CameraCalibration]:
    """Eight pinhole cameras at 1.6 m height, optical frame z forward / x right / y down."""
    focal = width / 2.0 / np.tan(np.radians(fov_deg) / 2.0)
    intrinsics = np.array([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]])
    rig = {}
    for channel, yaw in _CAMERA_YAW.items():
        c, s = np.cos(yaw), np.sin(yaw)
        # columns: camera x (right), y (down), z (forward) expressed in the ego frame
        rotation = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
        translation = np.array([1.5 * c, 1.5 * s, 1.6])
        rig[channel] = CameraCalibration(intrinsics=intrinsics, sensor2lidar_rotation=rotation,
                                         sensor2lidar_translation=translation,
                                         distortion=np.array([-0.3, 0.1, 0.0, 0.0, 0.0]))
    return rig


def arc_poses(num_frames: int, speed: float = 5.0, yaw_rate: float = 0.1, start=(100.0, -50.0, 0.7)) -> np.ndarray:
    """Global (x, y, heading) at 2 Hz of an ego driving a circular arc (exact, closed form)."""
    t = np.arange(num_frames) * 0.5
    x0, y0, h0 = start
    heading = h0 + yaw_rate * t
    if yaw_rate == 0.0:
        x, y = x0 + speed * t * np.cos(h0), y0 + speed * t * np.sin(h0)
    else:
        radius = speed / yaw_rate
        x = x0 + radius * (np.sin(heading) - np.sin(h0))
        y = y0 - radius * (np.cos(heading) - np.cos(h0))
    return np.stack([x, y, heading], axis=1)


def build_log_frames(log_name: str, num_frames: int, poses: np.ndarray | None = None, num_boxes: int = 3,
                     route_free: tuple[int, ...] = (), rig: dict[str, CameraCalibration] | None = None,
                     seed: int = 0, roadblock_ids: tuple[str, ...] = ("1001", "1002")) -> list[dict]:
    """Complete frames of one log; frames whose index is in `route_free` get no route roadblocks."""
    rng = np.random.default_rng(seed)
    poses = arc_poses(num_frames) if poses is None else poses
    rig = camera_rig() if rig is None else rig
    frames = []
    for i in range(num_frames):
        boxes = np.column_stack([rng.uniform(-30, 30, (num_boxes, 2)), np.full(num_boxes, 0.8),
                                 np.tile([4.5, 1.9, 1.6], (num_boxes, 1)),
                                 rng.uniform(-4.0, 4.0, num_boxes)])  # yaw deliberately beyond [-pi, pi]
        frames.append(make_frame(
            token=f"{log_name[-4:]}{i:012x}", log_name=log_name, timestamp=1_600_000_000_000_000 + i * 500_000,
            ego_pose=poses[i], ego_velocity=(5.0, 0.1 * i), ego_acceleration=(0.2, -0.01 * i), cameras=rig,
            map_location=MAP_NAME, roadblock_ids=[] if i in route_free else list(roadblock_ids),
            driving_command=i % 4, boxes=boxes, box_names=["vehicle"] * num_boxes,
            box_velocities=rng.normal(size=(num_boxes, 3)), track_tokens=[f"trk{k:013d}" for k in range(num_boxes)],
            traffic_lights=[(42, bool(i % 2))], frame_idx=i, ego_z=0.3, yaw_rate=0.1))
    link_frames(frames)
    return frames


def write_dataset(root: Path, split: str = "mini", num_logs: int = 2, num_frames: int = 20,
                  sensors: bool = False, image_hw: tuple[int, int] = (108, 192), num_points: int = 1000,
                  channels: tuple[str, ...] = CAMERA_CHANNELS, route_free: tuple[int, ...] = (),
                  seed: int = 0, roadblock_ids: tuple[str, ...] = ("1001", "1002")) -> dict[str, list[dict]]:
    """Write `num_logs` logs (+ sensor blobs of `channels` and LiDAR if `sensors`) under the NAVSIM tree."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    rig = camera_rig(width=image_hw[1], height=image_hw[0])
    logs = {}
    for k in range(num_logs):
        log_name = f"2021.05.12.22.00.38_veh-35_{k:05d}_{k + 1:05d}"
        poses = arc_poses(num_frames, start=(100.0 * k, -50.0, 0.7 + k))
        frames = build_log_frames(log_name, num_frames, poses, route_free=route_free, rig=rig, seed=seed + k,
                                  roadblock_ids=roadblock_ids)
        write_log(root / "navsim_logs" / split / f"{log_name}.pkl", frames)
        if sensors:
            blobs = root / "sensor_blobs" / split
            yy, xx = np.mgrid[0:image_hw[0], 0:image_hw[1]]
            base = np.stack([xx * 200 // image_hw[1], yy * 200 // image_hw[0], (xx + yy) % 97], axis=-1)
            for frame in frames:
                for channel in channels:
                    # a smooth scene plus sensor-like noise: JPEG size and decode cost close to camera images
                    image = (base + rng.integers(0, 24, (*image_hw, 3))).astype(np.uint8)
                    write_jpeg(blobs / frame["cams"][channel]["data_path"], image)
                points = np.vstack([rng.uniform(-50, 50, (3, num_points)), rng.uniform(0, 255, (1, num_points)),
                                    rng.integers(0, 64, (1, num_points)), rng.integers(0, 5, (1, num_points))])
                write_pcd(blobs / frame["lidar_path"], points.astype(np.float32))
        logs[log_name] = frames
    return logs


def assert_same(a, b, where: str = "") -> None:
    """Deep equality of frame-like structures, including numpy dtypes and shapes."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), where
        assert a.dtype == b.dtype and a.shape == b.shape, f"{where}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
        assert np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{where}: keys differ"
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), f"{where}: {type(a)} len {len(a)} vs {type(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"
