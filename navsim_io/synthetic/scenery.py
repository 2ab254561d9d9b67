"""What the sensors see above the ground: every agent as coloured box parts, plus traffic-light poles and heads.

Camera and LiDAR both draw from this one list (in the ego frame), so an annotated box, its pixels and its LiDAR
returns always coincide. Vehicles are a body plus a darker glass cabin (trucks, longer than TRUCK_MIN_LENGTH, a cab
plus a cargo box), cyclists a frame plus a rider, and the traffic-light head shows its current colour towards the
traffic it controls. Roadside buildings and walls (roadside.py) join the same list.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from navsim_io.geometry import absolute_to_relative_se2

LAMP_RGB = {"red": (235, 40, 30), "yellow": (245, 190, 30), "green": (40, 220, 90)}
CATEGORY_INTENSITY = {"vehicle": 45.0, "bicycle": 30.0, "pedestrian": 22.0, "traffic_cone": 80.0, "barrier": 60.0,
                      "czone_sign": 90.0, "generic_object": 25.0, "pole": 35.0, "building": 40.0, "wall": 50.0}
TRUCK_MIN_LENGTH = 6.0  # m: a vehicle this long is drawn as a truck (cars are at most 5.2 m)
CARGO_RGB = (226, 226, 220)
PALETTE = np.array([[200, 30, 35], [30, 60, 160], [230, 230, 230], [30, 30, 32], [150, 150, 155],
                    [40, 110, 60], [220, 170, 40], [120, 70, 40], [90, 120, 170]], dtype=np.float64)


@dataclass
class BoxPart:
    """An upright box in the ego frame: centre (x, y, z), size (l, w, h), yaw, colour, LiDAR class."""

    center: np.ndarray
    size: np.ndarray
    yaw: float
    rgb: tuple
    category: str
    front_rgb: tuple | None = None  # colour of the face the box's +x side shows (lamp of a signal head)


def _colour(track: str) -> tuple:
    """Paint colour fixed by the track token (crc32: stable across processes, unlike hash())."""
    return tuple(PALETTE[zlib.crc32(track.encode()) % len(PALETTE)])


def agent_parts(box: np.ndarray, category: str, track: str) -> list[BoxPart]:
    """Box parts of one annotated agent; `box` = ego-frame [x, y, z, l, w, h, yaw]."""
    x, y, z, ln, wd, ht, yaw = (float(v) for v in box)
    bottom = z - ht / 2
    c, s = np.cos(yaw), np.sin(yaw)

    def part(dx, dz0, dz1, lf, wf, rgb, cat=category):
        cx, cy = x + c * dx, y + s * dx
        return BoxPart(np.array([cx, cy, bottom + (dz0 + dz1) / 2 * ht]),
                       np.array([ln * lf, wd * wf, (dz1 - dz0) * ht]), yaw, rgb, cat)

    paint = _colour(track)
    if category == "vehicle" and ln > TRUCK_MIN_LENGTH:
        return [part(0.0, 0.0, 0.18, 0.95, 0.9, (20, 20, 20)), part(-0.11 * ln, 0.18, 1.0, 0.76, 1.0, CARGO_RGB),
                part(0.385 * ln, 0.18, 0.55, 0.2, 0.96, paint), part(0.38 * ln, 0.55, 0.78, 0.18, 0.9, (38, 44, 52))]
    if category == "vehicle":
        return [part(0.0, 0.12, 0.58, 1.0, 1.0, paint), part(-0.06 * ln, 0.58, 1.0, 0.62, 0.92, (38, 44, 52)),
                part(0.0, 0.0, 0.12, 0.8, 0.9, (20, 20, 20))]
    if category == "bicycle":
        return [part(0.0, 0.0, 0.5, 1.0, 0.3, (25, 25, 25)), part(-0.1 * ln, 0.5, 1.0, 0.35, 0.9, paint)]
    if category == "pedestrian":
        return [part(0.0, 0.0, 0.48, 0.7, 0.8, (40, 45, 70)), part(0.0, 0.48, 0.86, 1.0, 1.0, paint),
                part(0.0, 0.86, 1.0, 0.5, 0.5, (200, 160, 130))]
    if category == "traffic_cone":
        return [part(0.0, 0.0, 0.15, 1.0, 1.0, (30, 30, 30)), part(0.0, 0.15, 1.0, 0.6, 0.6, (250, 110, 20))]
    if category == "barrier":
        return [part(0.0, 0.0, 1.0, 1.0, 1.0, (225, 60, 40))]
    if category == "czone_sign":
        return [part(0.0, 0.0, 0.55, 0.15, 0.3, (120, 120, 120)), part(0.0, 0.55, 1.0, 1.0, 1.0, (245, 140, 20))]
    return [part(0.0, 0.0, 1.0, 1.0, 1.0, (110, 100, 90))]


def signal_parts(town, t: float, ego_pose: np.ndarray, radius: float = 90.0) -> list[BoxPart]:
    """Pole + head of every traffic light within `radius`, the head showing its current state."""
    parts = []
    for node, arm, x, y, facing in town.signal_heads:
        if (x - ego_pose[0]) ** 2 + (y - ego_pose[1]) ** 2 > radius * radius:
            continue
        local = absolute_to_relative_se2(ego_pose, np.array([x, y, facing]))
        state = town.signals[node].state(arm, t)
        parts.append(BoxPart(np.array([local[0], local[1], 2.0]), np.array([0.2, 0.2, 4.0]), float(local[2]),
                             (70, 70, 72), "pole"))
        parts.append(BoxPart(np.array([local[0], local[1], 4.4]), np.array([0.45, 0.45, 0.9]), float(local[2]),
                             (25, 25, 25), "pole", front_rgb=LAMP_RGB[state]))
    return parts


def frame_parts(boxes: np.ndarray, names, tracks, town, t: float, ego_pose: np.ndarray,
                detailed: bool = True) -> list[BoxPart]:
    """All box parts of one keyframe: annotated agents (ego frame) plus signals.

    `detailed=False` gives one solid box per agent (what LiDAR needs: the annotated box itself).
    """
    parts = []
    for box, name, track in zip(boxes, names, tracks):
        if detailed:
            parts.extend(agent_parts(box, str(name), str(track)))
        else:
            parts.append(BoxPart(np.array(box[:3], dtype=np.float64), np.array(box[3:6], dtype=np.float64),
                                 float(box[6]), (0, 0, 0), str(name)))
    return parts + signal_parts(town, t, ego_pose)
