"""Feature and target builders against hand-computed values: camera crops, LiDAR bins, status order, boxes, BEV map.

The dataset fixture (`write_e2e_dataset`) is also used by the cache, encoder-training and agent tests: one log driving
east along lane 101 of the maps test town, written with the project's own log, sensor and map writers.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from io_fixtures import MAP_NAME, build_log_frames, camera_rig
from test_maps import X0, Y0, build_fixture_layers

from e2e.agents.transfuser.features import (TransfuserFeatureBuilder, TransfuserTargetBuilder, bev_semantic_map,
                                            coords_to_pixel, lidar_histogram, nearest_vehicle_boxes)
from e2e.agents.transfuser.model import transfuser_config
from e2e.features import EgoStatusFeatureBuilder, TrajectoryTargetBuilder, stitch_cameras, status_vector
from navsim_io.logs import write_log
from navsim_io.maps import get_map_api
from navsim_io.maps.writer import write_maps_root
from navsim_io.scene import EgoStatus, SceneFilter, SceneLoader, SensorConfig
from navsim_io.sensors import write_jpeg, write_pcd

FRONT = ("CAM_F0", "CAM_L0", "CAM_R0")


def write_e2e_dataset(root: Path, num_frames: int = 16, image_hw=(108, 192), num_points: int = 2000,
                      seed: int = 0) -> dict[str, Path]:
    """One log (ego driving east at 5 m/s along lane 101 from local x=-50), front cameras + LiDAR, maps root."""
    rng = np.random.default_rng(seed)
    maps_root = root / "maps"
    write_maps_root(maps_root, {MAP_NAME: build_fixture_layers()})
    t = np.arange(num_frames) * 0.5
    poses = np.stack([X0 - 50.0 + 5.0 * t, np.full_like(t, Y0 - 2.0), np.zeros_like(t)], axis=1)
    log_name = "2021.05.12.22.00.38_veh-35_00001_00002"
    frames = build_log_frames(log_name, num_frames, poses, num_boxes=4,
                              rig=camera_rig(width=image_hw[1], height=image_hw[0]), seed=seed)
    logs = root / "navsim_logs" / "mini"
    blobs = root / "sensor_blobs" / "mini"
    write_log(logs / f"{log_name}.pkl", frames)
    for frame in frames:
        for channel in FRONT:
            write_jpeg(blobs / frame["cams"][channel]["data_path"],
                       rng.integers(0, 256, (*image_hw, 3), dtype=np.uint8))
        # points on the boxes' centres (above the split height) plus a random ground/air cloud
        boxes = frame["anns"]["gt_boxes"]
        on_boxes = np.repeat(boxes[:, :3], 20, axis=0) + rng.normal(0, 0.3, (len(boxes) * 20, 3))
        cloud = np.vstack([rng.uniform(-40, 40, (2, num_points)), rng.uniform(-0.5, 3.0, (1, num_points))]).T
        xyz = np.vstack([on_boxes, cloud]).T
        extra = np.vstack([rng.uniform(0, 255, xyz.shape[1]), rng.integers(0, 64, xyz.shape[1]),
                           rng.integers(0, 5, xyz.shape[1])])
        write_pcd(blobs / frame["lidar_path"], np.vstack([xyz, extra]).astype(np.float32))
    return {"logs": logs, "blobs": blobs, "maps": maps_root}


def scene_loader(paths: dict[str, Path], sensor_config: SensorConfig, frame_interval: int = 1) -> SceneLoader:
    return SceneLoader(paths["logs"], paths["blobs"], SceneFilter(frame_interval=frame_interval),
                       sensor_config=sensor_config, maps_root=paths["maps"])


# ------------------------------------------------------------------------------------------------------ camera
def test_camera_stitch_at_1920x1080_equals_navsim_slices():
    rng = np.random.default_rng(1)
    l0, f0, r0 = (rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8) for _ in range(3))
    navsim = np.concatenate([l0[28:-28, 416:-416], f0[28:-28], r0[28:-28, 416:-416]], axis=1)
    assert navsim.shape == (1024, 4096, 3)
    assert np.array_equal(stitch_cameras(l0, f0, r0, 4096, 1024), navsim)  # resize to its own size: identity
    assert np.array_equal(stitch_cameras(l0, f0, r0, 1024, 256), cv2.resize(navsim, (1024, 256)))


def test_camera_crop_scales_with_resolution():
    # 108 x 192: rows round(108 * 28/1080) = 3 cut top and bottom, side columns round(192 * 416/1920) = 42
    l0 = np.zeros((108, 192, 3), np.uint8)
    f0 = np.full((108, 192, 3), 100, np.uint8)
    r0 = np.full((108, 192, 3), 200, np.uint8)
    l0[3:-3, 42:-42] = 50
    out = stitch_cameras(l0, f0, r0, 108 + 192 + 108, 102)
    assert out.shape == (102, 408, 3)
    assert (out[:, :108] == 50).all() and (out[:, 108:300] == 100).all() and (out[:, 300:] == 200).all()


# ------------------------------------------------------------------------------------------------------- lidar
def _cloud(xyz) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float32).T
    return np.vstack([xyz, np.zeros((3, xyz.shape[1]), np.float32)])


def test_lidar_point_lands_in_its_bin_with_navsim_orientation_and_clipping():
    config = transfuser_config()
    points = [(0.1, 0.1, 1.0),            # -> i = floor(32.1 / 0.25) = 128, j = 128
              (-31.9, 31.9, 0.5),         # behind-left corner -> i = 0, j = 255
              (10.0, -5.0, 0.1),          # below the split height (0.2): ground, not in the "above" channel
              (5.0, 5.0, 150.0),          # above max_height_lidar: dropped
              (40.0, 0.0, 1.0),           # outside the square: dropped
              (32.0, 0.0, 1.0)]           # on the upper edge: numpy puts it in the last bin (i = 255, j = 128)
    points += [(20.1, -7.9, 1.0)] * 7     # 7 hits, clipped at 5 -> 1.0; i = 208, j = floor(24.1/0.25) = 96
    points += [(-0.2, 0.3, 2.0)] * 2      # 2 hits -> 0.4; i = 127, j = 129
    hist = lidar_histogram(_cloud(points), config)
    assert hist.shape == (1, 256, 256) and hist.dtype == np.float32
    expected = np.zeros((256, 256), np.float32)
    expected[128, 128] = expected[0, 255] = expected[255, 128] = 0.2
    expected[208, 96] = 1.0
    expected[127, 129] = 0.4
    assert np.array_equal(hist[0], expected)
    ground = lidar_histogram(_cloud(points), {**config, "use_ground_plane": True})
    assert ground.shape == (2, 256, 256)
    assert ground[0].sum() == pytest.approx(0.2) and ground[0, 168, 108] == pytest.approx(0.2)
    assert np.array_equal(ground[1], expected)


def test_status_vector_orders():
    status = EgoStatus(ego_pose=np.zeros(3), ego_velocity=np.array([1.0, 2.0], np.float32),
                       ego_acceleration=np.array([3.0, 4.0], np.float32), driving_command=np.array([0, 0, 1, 0]))
    assert status_vector(status, "cmd_v_a").tolist() == [0, 0, 1, 0, 1, 2, 3, 4]
    assert status_vector(status, "v_a_cmd").tolist() == [1, 2, 3, 4, 0, 0, 1, 0]
    with pytest.raises(ValueError, match="unknown status order"):
        status_vector(status, "a_v")


# ------------------------------------------------------------------------------------------------------ boxes
def test_nearest_vehicle_boxes_keeps_30_nearest_inside_the_square():
    config = transfuser_config()
    distances = np.arange(40, 0, -1) * 0.7  # 40 vehicles, listed farthest first
    boxes = np.zeros((44, 7))
    boxes[:40, 0] = distances
    boxes[:40, 3:6] = (4.5, 2.0, 1.5)
    boxes[:40, 6] = 4.0                                  # yaw beyond pi is kept raw
    boxes[40] = (0.5, 0.5, 0, 1, 1, 1, 0)                # a pedestrian, nearer than every vehicle
    boxes[41] = (10.0, 32.5, 0, 4, 2, 1, 0)              # a vehicle just outside |y| <= 32
    boxes[42] = (-32.0, 0.0, 0, 4, 2, 1, 1.0)            # on the edge: inside
    boxes[43] = (0.0, 0.0, 0, 4, 2, 1, 0)                # a bicycle
    names = ["vehicle"] * 40 + ["pedestrian", "vehicle", "vehicle", "bicycle"]
    states, labels = nearest_vehicle_boxes(boxes, names, config)
    assert states.shape == (30, 5) and labels.all()
    assert states[0].tolist() == pytest.approx([0.7, 0, 4.0, 4.5, 2.0])
    assert states[:, 0] == pytest.approx(0.7 * np.arange(1, 31))  # nearest first; 21.7 .. 28 m and 32 m dropped
    few_states, few_labels = nearest_vehicle_boxes(boxes[40:], names[40:], config)
    assert few_labels.tolist() == [True] + [False] * 29
    assert few_states[0].tolist() == [-32.0, 0.0, 1.0, 4.0, 2.0] and not few_states[1:].any()


# ----------------------------------------------------------------------------------------------------- BEV map
def test_coords_to_pixel_truncates_like_navsim():
    config = transfuser_config()
    assert coords_to_pixel(np.array([[10.1, -1.0], [-0.1, 0.0]]), config).tolist() == [[40, 124], [0, 128]]


def test_bev_semantic_map_paints_map_and_boxes_in_navsim_layout(tmp_path):
    write_maps_root(tmp_path, {MAP_NAME: build_fixture_layers()})
    map_api = get_map_api(tmp_path, MAP_NAME)
    config = transfuser_config()
    ego = (X0 - 40.0, Y0 - 2.0, 0.0)  # on lane 101's centreline, facing east (the intersection starts 30 m ahead)
    boxes = np.array([[20.0, 10.0, 0.0, 4.0, 2.0, 1.5, 0.0],     # vehicle left-ahead
                      [20.0, -1.0, 0.0, 0.8, 0.8, 1.8, 0.0],     # pedestrian on lane 101 (overwrites road)
                      [15.0, -9.0, 0.0, 0.5, 0.5, 1.0, 0.0],     # traffic cone
                      [-10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],     # vehicle behind: outside the front-half map
                      [12.0, 20.0, 0.0, 2.0, 1.0, 1.0, 0.0]])    # bicycle: in no class
    names = ["vehicle", "pedestrian", "traffic_cone", "vehicle", "bicycle"]
    bev = bev_semantic_map(map_api, ego, boxes, names, config)
    assert bev.shape == (128, 256) and bev.dtype == np.int64
    # bev[i, j]: i = x / 0.25 ahead, j = y / 0.25 + 128 (left positive)
    assert bev[40, 124] == 1          # x 10, y -1: lane 101 polygon (local y in [-2, 2])
    assert bev[40, 116] == 1          # x 10, y -3: lane 102 polygon
    assert bev[40, 128] == 3          # lane 101 centreline at y = 0
    assert bev[40, 112] == 3          # lane 102 centreline at y = -4
    assert bev[40, 140] == 2          # walkway, local y in [2, 5]
    assert bev[40, 170] == 0          # y 10.5: nothing
    assert bev[125, 170] == 1         # x 31.25, y 10.5: the intersection (local x from 30)
    assert bev[72, 164] == 5 and bev[88, 172] == 5 and bev[71, 168] == 0   # vehicle: x 18..22, y 9..11
    assert bev[80, 124] == 6          # pedestrian
    assert bev[60, 92] == 4           # cone at x 15, y -9
    assert (bev == 5).sum() == 17 * 9  # corners on pixels i 72..88, j 164..172, filled inclusively; the rear one is off
    assert set(np.unique(bev)) <= set(range(7))


# ---------------------------------------------------------------------------------------------------- builders
def test_transfuser_builders_on_a_scene(tmp_path):
    paths = write_e2e_dataset(tmp_path, num_frames=14)
    config = transfuser_config({"camera_width": 256, "camera_height": 64})
    loader = scene_loader(paths, SensorConfig(cam_f0=[3], cam_l0=[3], cam_l1=False, cam_l2=False, cam_r0=[3],
                                              cam_r1=False, cam_r2=False, cam_b0=False, lidar_pc=[3]))
    scene = loader.get_scene_from_token(loader.tokens[0])
    agent_input = scene.get_agent_input()
    features = TransfuserFeatureBuilder(config).compute_features(agent_input)
    assert features["camera_feature"].shape == (3, 64, 256) and features["camera_feature"].dtype == torch.float32
    assert 0.0 <= features["camera_feature"].min() and features["camera_feature"].max() <= 1.0
    assert features["lidar_feature"].shape == (1, 256, 256)
    current = agent_input.ego_statuses[-1]
    assert features["status_feature"].tolist() == pytest.approx(
        [*current.driving_command, *current.ego_velocity, *current.ego_acceleration])
    latent = TransfuserFeatureBuilder({**config, "latent": True}).compute_features(agent_input)
    assert set(latent) == {"camera_feature", "status_feature"}

    targets = TransfuserTargetBuilder(config).compute_targets(scene)
    assert targets["trajectory"].shape == (8, 3)
    assert targets["trajectory"].numpy() == pytest.approx(scene.get_future_trajectory(8).poses, abs=1e-5)
    assert targets["trajectory"][:, 0].numpy() == pytest.approx(2.5 * np.arange(1, 9), abs=1e-4)  # 5 m/s east
    assert targets["agent_states"].shape == (30, 5) and targets["agent_labels"].dtype == torch.bool
    assert int(targets["agent_labels"].sum()) == 4
    assert targets["bev_semantic_map"].shape == (128, 256) and targets["bev_semantic_map"][40, 128] == 3
    assert (targets["bev_semantic_map"] == 5).any()
    assert "detection_boxes" not in targets
    detecting = TransfuserTargetBuilder({**config, "dense_detection": True, "dense_detection_targets": 64})
    dense = detecting.compute_targets(scene)
    annotations = scene.frames[3].annotations
    moving = [i for i, name in enumerate(annotations.names) if name in ("vehicle", "pedestrian", "bicycle")
              and np.abs(annotations.boxes[i, :2]).max() < 32]
    assert dense["detection_boxes"].shape == (64, 7) and int(dense["detection_valid"].sum()) == len(moving) > 0
    nearest = min(moving, key=lambda i: np.hypot(*annotations.boxes[i, :2]))
    assert dense["detection_boxes"][0].numpy() == pytest.approx(
        [*annotations.boxes[nearest, [0, 1, 6, 3, 4]], *annotations.velocity_3d[nearest, :2]], abs=1e-5)

    ego = EgoStatusFeatureBuilder().compute_features(agent_input)["ego_status"]
    assert ego.tolist() == pytest.approx([*current.ego_velocity, *current.ego_acceleration,
                                          *current.driving_command])
    assert TrajectoryTargetBuilder(8).compute_targets(scene)["trajectory"].shape == (8, 3)


def test_missing_camera_is_a_clear_error(tmp_path):
    paths = write_e2e_dataset(tmp_path, num_frames=14)
    loader = scene_loader(paths, SensorConfig.build_no_sensors())
    agent_input = loader.get_agent_input_from_token(loader.tokens[0])
    with pytest.raises(ValueError, match="cam_l0.image is missing"):
        TransfuserFeatureBuilder(transfuser_config()).compute_features(agent_input)
