"""The ego footprint: the corners and centre of nuPlan's Chrysler Pacifica (`navsim_io.vehicle`) at rear-axle states."""

from __future__ import annotations

import numpy as np

from navsim_io.pdm.corners import box_points
from navsim_io.vehicle import (FRONT_LENGTH, HALF_LENGTH, HALF_WIDTH, LENGTH, REAR_AXLE_TO_CENTER,  # noqa: F401
                               REAR_LENGTH, WHEEL_BASE, WIDTH)


# Point order of NAVSIM's BBCoordsIndex.
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = 0, 1, 2, 3, 4


def footprint_coords(states: np.ndarray) -> np.ndarray:
    """(..., 5, 2) corners FL, RL, RR, FR and the box centre of rear-axle states (..., >=3) (x, y, heading)."""
    x, y, heading = states[..., 0], states[..., 1], states[..., 2]
    cos_h, sin_h = np.cos(heading), np.sin(heading)
    cx = x + REAR_AXLE_TO_CENTER * cos_h
    cy = y + REAR_AXLE_TO_CENTER * sin_h
    return box_points(cx, cy, cos_h, sin_h, np.full(cx.shape, LENGTH), np.full(cx.shape, WIDTH), with_centre=True)

