"""Is the ego's lead hidden? Sight lines from the roof LiDAR to the lead's box, cut by the other box parts.

The scenario kind "occluded_lead" (stats.py) rests on this: in a frame the lead (the ego's IDM leader within 40 m,
simulation.py's `lead_track`) is hidden when at least HIDDEN_LINES of the 5 sight lines from LIDAR_ORIGIN (0.4 m
above and just behind the front camera) to its box - its centre and its four corners pulled to 80 % of the way
out, all at half its height - meet another part (any agent, signal, building, wall or parked truck: the geometry
the LiDAR scans) before they reach the lead's box.
"""

from __future__ import annotations

import numpy as np

from navsim_io.synthetic.lidar import LIDAR_ORIGIN, ray_box_distance
from navsim_io.synthetic.scenery import BoxPart

SIGHT_SPREAD = 0.4  # corners at +-0.4 x length / width from the centre (80 % of the half size)
HIDDEN_LINES = 3    # of 5: more than half of the lead is out of sight


def sight_points(part: BoxPart) -> np.ndarray:
    """(5, 3) points of a box the sight lines aim at (ego frame)."""
    c, s = np.cos(part.yaw), np.sin(part.yaw)
    offsets = np.array([[0.0, 0.0]] + [[sx, sy] for sx in (-1, 1) for sy in (-1, 1)]) * SIGHT_SPREAD * part.size[:2]
    return np.column_stack([part.center[0] + c * offsets[:, 0] - s * offsets[:, 1],
                            part.center[1] + s * offsets[:, 0] + c * offsets[:, 1], np.full(5, part.center[2])])


def lead_hidden(parts: list[BoxPart], lead: int) -> bool:
    """Whether `parts[lead]` is hidden from the LiDAR by the other parts (module docstring)."""
    rays = sight_points(parts[lead]) - LIDAR_ORIGIN
    dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    to_lead, _ = ray_box_distance(LIDAR_ORIGIN, dirs, [parts[lead]])
    blocker, _ = ray_box_distance(LIDAR_ORIGIN, dirs, parts[:lead] + parts[lead + 1:])
    return int(np.sum(blocker < to_lead)) >= HIDDEN_LINES
