"""nuPlan's Chrysler Pacifica, the ego vehicle of every NAVSIM evaluation, and its footprint."""

from __future__ import annotations

import numpy as np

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
    cos, sin = np.cos(heading), np.sin(heading)
    cx = x + REAR_AXLE_TO_CENTER * cos
    cy = y + REAR_AXLE_TO_CENTER * sin
    lon = np.array([HALF_LENGTH, -HALF_LENGTH, -HALF_LENGTH, HALF_LENGTH, 0.0])
    lat = np.array([HALF_WIDTH, HALF_WIDTH, -HALF_WIDTH, -HALF_WIDTH, 0.0])
    px = cx[..., None] + lon * cos[..., None] - lat * sin[..., None]
    py = cy[..., None] + lon * sin[..., None] + lat * cos[..., None]
    return np.stack([px, py], axis=-1)
