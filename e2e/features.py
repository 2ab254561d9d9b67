"""The feature-builder interface and what every model shares: builders (AgentInput -> tensors) and target builders
(Scene -> tensors) as NAVSIM defines them, the front-camera stitch, the ego status vector, and the ego-status and
future-trajectory builders of the simpler agents.

Everything a model sees is produced by builders, so that the cache, training and evaluation use exactly one
definition of each input (docs/data_format.md). Builders report the settings they depend on in `cache_key()`, so
the feature cache can tell when it is stale. TransFuser's own inputs (LiDAR histogram, BEV semantic map, its
builders) live with the model in `e2e.agents.transfuser.features`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import cv2
import numpy as np
import torch

# NAVSIM crops 28 of 1080 rows top and bottom of every front camera, and 416 of 1920 columns left and right of the
# side cameras (transfuser_features.py). As fractions, the stitch works at any image resolution and reproduces the
# original slices exactly at 1920x1080.
CROP_ROWS_FRACTION = 28 / 1080
CROP_SIDE_COLS_FRACTION = 416 / 1920


class AbstractFeatureBuilder(ABC):
    """NAVSIM's feature builder: reads only the (non-privileged) AgentInput."""

    @abstractmethod
    def get_unique_name(self) -> str:
        """File name of this builder's entry in the feature cache."""

    @abstractmethod
    def compute_features(self, agent_input) -> dict[str, torch.Tensor]:
        """Tensors (unbatched) computed from an AgentInput."""

    def cache_key(self) -> dict[str, Any]:
        """Every setting the output depends on; a change invalidates cached files."""
        return {}


class AbstractTargetBuilder(ABC):
    """NAVSIM's target builder: may read the full (privileged) Scene."""

    @abstractmethod
    def get_unique_name(self) -> str:
        """File name of this builder's entry in the feature cache."""

    @abstractmethod
    def compute_targets(self, scene) -> dict[str, torch.Tensor]:
        """Tensors (unbatched) computed from a Scene."""

    def cache_key(self) -> dict[str, Any]:
        """Every setting the output depends on; a change invalidates cached files."""
        return {}


# ----------------------------------------------------------------------------------------------------------- camera
def crop_front_camera(image: np.ndarray, side: bool) -> np.ndarray:
    """NAVSIM's crop of one front camera: rows 28:-28 (at 1080 rows), and for L0/R0 columns 416:-416 (at 1920)."""
    height, width = image.shape[:2]
    rows = int(round(height * CROP_ROWS_FRACTION))
    cols = int(round(width * CROP_SIDE_COLS_FRACTION)) if side else 0
    return image[rows: height - rows, cols: width - cols]


def stitch_cameras(l0: np.ndarray, f0: np.ndarray, r0: np.ndarray, width: int, height: int) -> np.ndarray:
    """Crop L0 | F0 | R0, concatenate side by side and resize (cv2 bilinear) to `width` x `height`; uint8 HWC."""
    parts = [crop_front_camera(l0, side=True), crop_front_camera(f0, side=False), crop_front_camera(r0, side=True)]
    heights = {p.shape[0] for p in parts}
    if len(heights) != 1:
        raise ValueError(f"cameras L0/F0/R0 have different heights after cropping: {[p.shape for p in parts]}")
    stitched = np.concatenate(parts, axis=1)
    return cv2.resize(stitched, (int(width), int(height)))


def current_camera_image(cameras, channel: str) -> np.ndarray:
    image = getattr(getattr(cameras, channel, None), "image", None)
    if image is None:
        raise ValueError(f"AgentInput.cameras[-1].{channel}.image is missing: the agent's sensor config must load "
                         f"{channel} for the current frame")
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"AgentInput.cameras[-1].{channel}.image must be uint8 (H, W, 3), got "
                         f"{image.dtype} {image.shape}")
    return image


# ------------------------------------------------------------------------------------------------------- ego status
def status_vector(ego_status, order: str) -> torch.Tensor:
    """float32 (8,): TransFuser order "cmd_v_a" = [cmd(4), v(2), a(2)]; ego-MLP order "v_a_cmd" = [v, a, cmd]."""
    cmd = np.asarray(ego_status.driving_command, dtype=np.float32).reshape(4)
    vel = np.asarray(ego_status.ego_velocity, dtype=np.float32).reshape(2)
    acc = np.asarray(ego_status.ego_acceleration, dtype=np.float32).reshape(2)
    parts = {"cmd_v_a": (cmd, vel, acc), "v_a_cmd": (vel, acc, cmd)}
    if order not in parts:
        raise ValueError(f"unknown status order '{order}' (known: {sorted(parts)})")
    return torch.from_numpy(np.concatenate(parts[order]))



class EgoStatusFeatureBuilder(AbstractFeatureBuilder):
    """ego_status (8,) in the ego-MLP's order [vx, vy, ax, ay, cmd(4)] of the current frame."""

    def get_unique_name(self) -> str:
        return "ego_status_feature"

    def compute_features(self, agent_input) -> dict[str, torch.Tensor]:
        return {"ego_status": status_vector(agent_input.ego_statuses[-1], "v_a_cmd")}


class TrajectoryTargetBuilder(AbstractTargetBuilder):
    """trajectory (num_poses, 3): the future ego poses at 0.5 s steps in the current ego frame."""

    def __init__(self, num_poses: int = 8):
        self._num_poses = int(num_poses)

    def get_unique_name(self) -> str:
        return "trajectory_target"

    def cache_key(self) -> dict[str, Any]:
        return {"num_poses": self._num_poses}

    def compute_targets(self, scene) -> dict[str, torch.Tensor]:
        poses = scene.get_future_trajectory(num_trajectory_frames=self._num_poses).poses
        return {"trajectory": torch.as_tensor(np.asarray(poses), dtype=torch.float32)}
