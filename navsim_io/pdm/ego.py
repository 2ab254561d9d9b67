"""nuPlan's Chrysler Pacifica, the ego vehicle of every NAVSIM evaluation, and its footprint."""

from __future__ import annotations

import numpy as np

from navsim_io.geometry import box_corners

WIDTH = 1.1485 * 2.0
FRONT_LENGTH = 4.049  # rear axle -> front bumper
REAR_LENGTH = 1.127  # rear axle -> rear bumper
LENGTH = FRONT_LENGTH + REAR_LENGTH
HALF_LENGTH = LENGTH / 2.0
HALF_WIDTH = WIDTH / 2.0
REAR_AXLE_TO_CENTER = HALF_LENGTH - REAR_LENGTH  # 1.461 m
WHEEL_BASE = 3.089

# Point order of NAVSIM's BBCoordsIndex.
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = 0, 1, 2, 3, 4


def footprint_coords(states: np.ndarray) -> np.ndarray:
    """(..., 5, 2) corners FL, RL, RR, FR and the box centre of rear-axle states (..., >=3) (x, y, heading)."""
    x, y, heading = states[..., 0], states[..., 1], states[..., 2]
    cx = x + REAR_AXLE_TO_CENTER * np.cos(heading)
    cy = y + REAR_AXLE_TO_CENTER * np.sin(heading)
    corners = box_corners(cx, cy, heading, LENGTH, WIDTH)
    return np.concatenate([corners, np.stack([cx, cy], axis=-1)[..., None, :]], axis=-2)
