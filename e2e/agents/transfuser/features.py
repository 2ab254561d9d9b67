"""TransFuser's inputs and targets, NAVSIM's `transfuser_features.py` to the letter: the stitched camera tensor, the
LiDAR histogram, the ego status in TransFuser's order, the nearest vehicle boxes and the BEV semantic map
(docs/data_format.md). Builders take the resolved agent config dict (see
`e2e.agents.transfuser.model.transfuser_config`) and report the part of it they depend on in `cache_key()`.

Two options go beyond NAVSIM (off by default, and then absent from the cache keys, so NAVSIM-layout caches stay
valid): `lidar_seq_len` > 1 stacks earlier sweeps, moved into the current ego frame, so that motion is visible in
the input; `occupancy_forecast` adds the target of where the agents will be at every future pose time;
`dense_detection` the boxes and velocities of the moving agents for the dense detection head.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch

from e2e.agents.transfuser.detection import detection_boxes
from e2e.features import AbstractFeatureBuilder, AbstractTargetBuilder, current_camera_image, status_vector, \
    stitch_cameras
from navsim_io.geometry import absolute_to_relative_points, absolute_to_relative_se2, box_corners, \
    relative_to_absolute_points, relative_to_absolute_se2

# BEV semantic classes: label -> (kind, sources); painted in ascending label order, later labels overwrite.
BEV_SEMANTIC_CLASSES: dict[int, tuple[str, tuple[str, ...]]] = {
    1: ("polygon", ("LANE", "INTERSECTION")),
    2: ("polygon", ("WALKWAYS",)),
    3: ("linestring", ("LANE", "LANE_CONNECTOR")),
    4: ("box", ("czone_sign", "barrier", "traffic_cone", "generic_object")),
    5: ("box", ("vehicle",)),
    6: ("box", ("pedestrian",)),
}


# ----------------------------------------------------------------------------------------------------------- camera
def camera_feature(agent_input, width: int, height: int) -> torch.Tensor:
    """float32 (3, height, width) in [0, 1], RGB, not normalised (NAVSIM feeds the ResNet raw [0, 1] pixels)."""
    cameras = agent_input.cameras[-1]
    image = stitch_cameras(current_camera_image(cameras, "cam_l0"), current_camera_image(cameras, "cam_f0"),
                           current_camera_image(cameras, "cam_r0"), width, height)
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)


# ------------------------------------------------------------------------------------------------------------ lidar
def lidar_resolution(config: dict) -> tuple[int, int]:
    """(bins along x, bins along y) of the LiDAR raster: range x pixels_per_meter (256 x 256 in the paper)."""
    ppm = config["pixels_per_meter"]
    nx = int(round((config["lidar_max_x"] - config["lidar_min_x"]) * ppm))
    ny = int(round((config["lidar_max_y"] - config["lidar_min_y"]) * ppm))
    return nx, ny


def lidar_histogram(lidar_pc: np.ndarray, config: dict) -> np.ndarray:
    """NAVSIM's LiDAR BEV raster, float32 (C, nx, ny): [i, j] = x bin i (behind -> ahead), y bin j (right -> left).

    Points with z >= max_height_lidar are dropped; the rest split at lidar_split_height (z <= split: ground,
    z > split: above); counts on a 2-D histogram over (x, y) (numpy's edge rule: the last bin includes the upper edge,
    points outside are discarded), clipped at hist_max_per_pixel and divided by it. One channel (above) unless
    use_ground_plane, then [below, above].
    """
    points = np.asarray(lidar_pc, dtype=np.float32)
    if points.ndim != 2 or points.shape[0] < 3:
        raise ValueError(f"lidar_pc must be (6, N) rows x, y, z, ...; got shape {points.shape}")
    xyz = points[:3].T
    xyz = xyz[xyz[:, 2] < config["max_height_lidar"]]
    nx, ny = lidar_resolution(config)
    x_edges = np.linspace(config["lidar_min_x"], config["lidar_max_x"], nx + 1)
    y_edges = np.linspace(config["lidar_min_y"], config["lidar_max_y"], ny + 1)
    hist_max = config["hist_max_per_pixel"]

    def splat(pts: np.ndarray) -> np.ndarray:
        hist = np.histogramdd(pts[:, :2], bins=(x_edges, y_edges))[0]
        return (np.minimum(hist, hist_max) / hist_max).astype(np.float32)

    above = splat(xyz[xyz[:, 2] > config["lidar_split_height"]])
    if config["use_ground_plane"]:
        below = splat(xyz[xyz[:, 2] <= config["lidar_split_height"]])
        return np.stack([below, above], axis=0)
    return above[None]


def lidar_feature(agent_input, config: dict) -> torch.Tensor:
    """(lidar_seq_len x C, nx, ny): the histograms of the last `lidar_seq_len` sweeps, oldest first (the current
    sweep's channels last), each sweep moved from its own ego frame into the current one by its ego pose."""
    seq_len = config["lidar_seq_len"]
    if len(agent_input.lidars) < seq_len:
        raise ValueError(f"lidar_seq_len = {seq_len} needs {seq_len} history frames, the agent input has "
                         f"{len(agent_input.lidars)}")
    channels = []
    for lidar, status in zip(agent_input.lidars[-seq_len:], agent_input.ego_statuses[-seq_len:]):
        lidar_pc = getattr(lidar, "lidar_pc", None)
        if lidar_pc is None:
            raise ValueError("AgentInput.lidars[...].lidar_pc is missing: the agent's sensor config must load "
                             f"lidar_pc of the last {seq_len} history frame(s)")
        channels.append(lidar_histogram(sweep_in_current_frame(lidar_pc, status.ego_pose), config))
    return torch.from_numpy(np.concatenate(channels, axis=0))


def sweep_in_current_frame(lidar_pc: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """The (6, N) sweep with its x, y moved by the sweep's ego pose relative to the current frame (x, y, yaw);
    the identity for the current sweep, whose pose is zero."""
    pose = np.asarray(ego_pose, dtype=np.float64)
    if not pose.any():
        return lidar_pc
    points = np.array(lidar_pc, dtype=np.float32, copy=True)
    points[:2] = relative_to_absolute_points(pose, points[:2].T.astype(np.float64)).T
    return points


# ------------------------------------------------------------------------------------------------------ agent boxes
def nearest_vehicle_boxes(boxes: np.ndarray, names, config: dict) -> tuple[np.ndarray, np.ndarray]:
    """The `num_bounding_boxes` nearest "vehicle" boxes inside the LiDAR square: (K, 5) [x, y, heading, l, w], (K,).

    Boxes are current-frame, ego-frame (N, 7) [x, y, z, l, w, h, yaw]; the raw yaw is kept (NAVSIM does not wrap).
    """
    k = config["num_bounding_boxes"]
    states = np.zeros((k, 5), dtype=np.float32)
    labels = np.zeros((k,), dtype=bool)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    names = np.asarray(list(names), dtype=object)
    if len(names) != len(boxes):
        raise ValueError(f"annotations: {len(boxes)} boxes but {len(names)} names")
    x, y = boxes[:, 0], boxes[:, 1]
    keep = ((names == "vehicle") & (x >= config["lidar_min_x"]) & (x <= config["lidar_max_x"])
            & (y >= config["lidar_min_y"]) & (y <= config["lidar_max_y"]))
    chosen = boxes[keep][:, [0, 1, 6, 3, 4]].astype(np.float32)
    # distances in float32 and numpy's default argsort, as NAVSIM, so that near-ties resolve identically
    chosen = chosen[np.argsort(np.linalg.norm(chosen[:, :2], axis=-1))[:k]]
    states[: len(chosen)] = chosen
    labels[: len(chosen)] = True
    return states, labels


# ---------------------------------------------------------------------------------------------------- BEV semantics
def coords_to_pixel(coords: np.ndarray, config: dict) -> np.ndarray:
    """Ego-frame (..., 2) metres -> cv2 canvas points (col = x / size, row = y / size + width / 2), truncated."""
    center = np.array([0.0, config["bev_pixel_width"] / 2.0])
    return (np.asarray(coords, dtype=np.float64) / config["bev_pixel_size"] + center).astype(np.int32)


def _canvas(config: dict) -> np.ndarray:
    # NAVSIM draws on a (width rows) x (height cols) canvas and transposes at the end.
    return np.zeros((config["bev_pixel_width"], config["bev_pixel_height"]), dtype=np.uint8)


def _to_bev_layout(canvas: np.ndarray) -> np.ndarray:
    """Canvas (rows = y, cols = x) -> bev[i = x, j = y] (NAVSIM's rot90 + vertical flip, i.e. a transpose)."""
    return np.rot90(canvas)[::-1] > 0


def _local_xy(points_global: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    return absolute_to_relative_points(ego_pose, np.asarray(points_global, dtype=np.float64)[:, :2])


def polygon_mask(polygons_global, ego_pose: np.ndarray, config: dict) -> np.ndarray:
    """Filled exteriors (holes ignored, as NAVSIM) of global shapely polygons, in BEV layout (H, W) bool."""
    canvas = _canvas(config)
    for polygon in polygons_global:
        for part in getattr(polygon, "geoms", [polygon]):
            exterior = coords_to_pixel(_local_xy(np.asarray(part.exterior.coords), ego_pose), config)
            cv2.fillPoly(canvas, [exterior.reshape(-1, 1, 2)], color=255)
    return _to_bev_layout(canvas)


def linestring_mask(paths_global, ego_pose: np.ndarray, config: dict) -> np.ndarray:
    """Global (N, >=2) paths drawn as 2-px open polylines, in BEV layout (H, W) bool."""
    canvas = _canvas(config)
    for path in paths_global:
        points = coords_to_pixel(_local_xy(np.asarray(path), ego_pose), config)
        cv2.polylines(canvas, [points.reshape(-1, 1, 2)], isClosed=False, color=255, thickness=2)
    return _to_bev_layout(canvas)


def box_mask(boxes: np.ndarray, names, categories: tuple[str, ...], config: dict) -> np.ndarray:
    """Filled footprints of the ego-frame boxes whose name is in `categories`, in BEV layout (H, W) bool."""
    canvas = _canvas(config)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    for box, name in zip(boxes, names):
        if name in categories:
            corners = box_corners(box[0], box[1], box[6], box[3], box[4])
            cv2.fillPoly(canvas, [coords_to_pixel(corners, config).reshape(-1, 1, 2)], color=255)
    return _to_bev_layout(canvas)


def bev_semantic_map(map_api, ego_pose_global, boxes: np.ndarray, names, config: dict) -> np.ndarray:
    """int64 (bev_pixel_height, bev_pixel_width) labels 0..6: the front half (x in [0, H*size)) of the ego's BEV."""
    from navsim_io.maps import SemanticMapLayer

    ego_pose = np.asarray(ego_pose_global, dtype=np.float64)
    radius = max(abs(config[k]) for k in ("lidar_min_x", "lidar_max_x", "lidar_min_y", "lidar_max_y"))
    layers_needed = sorted({SemanticMapLayer[name] for kind, sources in BEV_SEMANTIC_CLASSES.values()
                            if kind != "box" for name in sources})
    objects = map_api.get_proximal_map_objects(ego_pose[:2], radius, layers_needed)
    bev = np.zeros((config["bev_pixel_height"], config["bev_pixel_width"]), dtype=np.int64)
    for label, (kind, sources) in sorted(BEV_SEMANTIC_CLASSES.items()):
        if kind == "box":
            mask = box_mask(boxes, names, sources, config)
        else:
            found = [obj for name in sources for obj in objects.get(SemanticMapLayer[name], [])]
            if kind == "polygon":
                mask = polygon_mask([obj.polygon for obj in found], ego_pose, config)
            else:
                mask = linestring_mask([obj.baseline_path for obj in found], ego_pose, config)
        bev[mask] = label
    return bev


OCCUPANCY_CLASSES = ("vehicle", "pedestrian", "bicycle")  # the agents that move


def occupancy_forecast(scene, config: dict) -> np.ndarray:
    """bool (num_poses, bev_pixel_height, bev_pixel_width): the footprints of the moving agents (OCCUPANCY_CLASSES)
    at each future pose time, drawn in the current ego frame on the BEV semantic map's grid."""
    current = scene.scene_metadata.num_history_frames - 1
    frames = scene.frames[current + 1: current + 1 + config["num_poses"]]
    if len(frames) < config["num_poses"]:
        raise ValueError(f"scene {scene.scene_metadata.initial_token}: occupancy_forecast needs {config['num_poses']} "
                         f"future frames, the scene has {len(frames)}")
    origin = np.asarray(scene.frames[current].ego_status.ego_pose, dtype=np.float64)
    out = np.zeros((len(frames), config["bev_pixel_height"], config["bev_pixel_width"]), dtype=bool)
    for i, frame in enumerate(frames):
        if frame.annotations is None:
            raise ValueError(f"scene {scene.scene_metadata.initial_token}: future frame {frame.token} has no "
                             "annotations (anns), which occupancy_forecast needs")
        boxes = np.array(frame.annotations.boxes, dtype=np.float64).reshape(-1, 7)
        global_poses = relative_to_absolute_se2(frame.ego_status.ego_pose, boxes[:, [0, 1, 6]])
        boxes[:, [0, 1, 6]] = absolute_to_relative_se2(origin, global_poses)
        out[i] = box_mask(boxes, frame.annotations.names, OCCUPANCY_CLASSES, config)
    return out


# --------------------------------------------------------------------------------------------------------- builders
def _annotations(scene):
    frame = scene.frames[scene.scene_metadata.num_history_frames - 1]
    if frame.annotations is None:
        raise ValueError(f"scene {scene.scene_metadata.initial_token}: current frame has no annotations (anns)")
    return frame, frame.annotations


class TransfuserFeatureBuilder(AbstractFeatureBuilder):
    """camera_feature (3, H, W), lidar_feature (C, nx, ny) unless latent, status_feature (8,) [cmd, v, a]."""

    def __init__(self, config: dict):
        self._config = config

    def get_unique_name(self) -> str:
        return "transfuser_feature"

    def cache_key(self) -> dict[str, Any]:
        keys = ["camera_width", "camera_height", "latent"]
        if not self._config["latent"]:
            keys += ["max_height_lidar", "pixels_per_meter", "hist_max_per_pixel", "lidar_min_x", "lidar_max_x",
                     "lidar_min_y", "lidar_max_y", "lidar_split_height", "use_ground_plane"]
            if self._config["lidar_seq_len"] != 1:
                keys.append("lidar_seq_len")
        return {k: self._config[k] for k in keys}

    def compute_features(self, agent_input) -> dict[str, torch.Tensor]:
        features = {"camera_feature": camera_feature(agent_input, self._config["camera_width"],
                                                     self._config["camera_height"])}
        if not self._config["latent"]:
            features["lidar_feature"] = lidar_feature(agent_input, self._config)
        features["status_feature"] = status_vector(agent_input.ego_statuses[-1], "cmd_v_a")
        return features


class TransfuserTargetBuilder(AbstractTargetBuilder):
    """trajectory (8, 3), agent_states (30, 5), agent_labels (30,) bool, bev_semantic_map (128, 256) int64; with
    occupancy_forecast also bev_occupancy (8, 128, 256) bool; with dense_detection also detection_boxes (64, 7)
    and detection_valid (64,) bool (e2e.agents.transfuser.detection.detection_boxes)."""

    def __init__(self, config: dict):
        self._config = config

    def get_unique_name(self) -> str:
        return "transfuser_target"

    def cache_key(self) -> dict[str, Any]:
        keys = ["num_poses", "num_bounding_boxes", "lidar_min_x", "lidar_max_x", "lidar_min_y", "lidar_max_y",
                "bev_pixel_width", "bev_pixel_height", "bev_pixel_size"]
        for option in ("occupancy_forecast", "dense_detection"):
            if self._config[option]:
                keys.append(option)
        if self._config["dense_detection"]:
            keys.append("dense_detection_targets")
        return {k: self._config[k] for k in keys}

    def compute_targets(self, scene) -> dict[str, torch.Tensor]:
        trajectory = scene.get_future_trajectory(num_trajectory_frames=self._config["num_poses"]).poses
        frame, annotations = _annotations(scene)
        states, labels = nearest_vehicle_boxes(annotations.boxes, annotations.names, self._config)
        bev = bev_semantic_map(scene.map_api, frame.ego_status.ego_pose, annotations.boxes, annotations.names,
                               self._config)
        targets = {
            "trajectory": torch.as_tensor(np.asarray(trajectory), dtype=torch.float32),
            "agent_states": torch.from_numpy(states),
            "agent_labels": torch.from_numpy(labels),
            "bev_semantic_map": torch.from_numpy(bev),
        }
        if self._config["occupancy_forecast"]:
            targets["bev_occupancy"] = torch.from_numpy(occupancy_forecast(scene, self._config))
        if self._config["dense_detection"]:
            boxes, valid = detection_boxes(annotations.boxes, annotations.names, annotations.velocity_3d,
                                           self._config)
            targets["detection_boxes"], targets["detection_valid"] = torch.from_numpy(boxes), torch.from_numpy(valid)
        return targets
