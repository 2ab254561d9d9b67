"""SE(2) poses, frame changes, quaternions and oriented boxes.

Every module that moves poses between the global map frame and an ego (rear-axle) frame goes through here, so
there is exactly one definition of "relative pose" in the project (NAVSIM's `convert_absolute_to_relative_se2_array`
semantics: subtract, rotate by -theta0, wrap the heading difference to [-pi, pi]).
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle):
    """Wrap angles to [-pi, pi] with arctan2(sin, cos), as NAVSIM does."""
    angle = np.asarray(angle, dtype=np.float64)
    return np.arctan2(np.sin(angle), np.cos(angle))


def rotation_2d(theta: float) -> np.ndarray:
    """2x2 rotation matrix for a counter-clockwise angle."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]], dtype=np.float64)


def absolute_to_relative_se2(origin, poses) -> np.ndarray:
    """Express global `poses` (..., 3) in the frame of `origin` (3,)."""
    origin = np.asarray(origin, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    dx = poses[..., 0] - origin[0]
    dy = poses[..., 1] - origin[1]
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out = np.empty(poses.shape, dtype=np.float64)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(poses[..., 2] - origin[2])
    return out


def relative_to_absolute_se2(origin, poses) -> np.ndarray:
    """Inverse of `absolute_to_relative_se2`: local `poses` (..., 3) to the global frame."""
    origin = np.asarray(origin, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out = np.empty(poses.shape, dtype=np.float64)
    out[..., 0] = origin[0] + c * poses[..., 0] - s * poses[..., 1]
    out[..., 1] = origin[1] + s * poses[..., 0] + c * poses[..., 1]
    out[..., 2] = wrap_angle(poses[..., 2] + origin[2])
    return out


def absolute_to_relative_points(origin, points) -> np.ndarray:
    """Express global xy `points` (..., 2) in the frame of `origin` (3,)."""
    origin = np.asarray(origin, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx = points[..., 0] - origin[0]
    dy = points[..., 1] - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def relative_to_absolute_points(origin, points) -> np.ndarray:
    """Local xy `points` (..., 2) in the frame of `origin` (3,) to the global frame."""
    origin = np.asarray(origin, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    x, y = points[..., 0], points[..., 1]
    return np.stack([origin[0] + c * x - s * y, origin[1] + s * x + c * y], axis=-1)


def rotate_vectors(vectors, theta) -> np.ndarray:
    """Rotate 2-D vectors (..., 2) counter-clockwise by `theta` (scalar or broadcastable)."""
    vectors = np.asarray(vectors, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def yaw_from_quaternion(q) -> float:
    """Yaw (rotation about z) of a scalar-first quaternion [w, x, y, z], like pyquaternion's yaw_pitch_roll[0]."""
    w, x, y, z = (float(v) for v in q)
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    if norm == 0.0:
        raise ValueError("zero-norm quaternion has no yaw")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def quaternion_from_yaw(yaw: float) -> np.ndarray:
    """Scalar-first quaternion [w, x, y, z] of a pure rotation about z."""
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)], dtype=np.float64)


def rotation_matrix_from_quaternion(q) -> np.ndarray:
    """3x3 rotation matrix of a scalar-first quaternion [w, x, y, z]."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_rotation_matrix(m) -> np.ndarray:
    """Scalar-first quaternion [w, x, y, z] (w >= 0) of a 3x3 rotation matrix."""
    m = np.asarray(m, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q, dtype=np.float64)
    return q if q[0] >= 0 else -q


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes, ordered front-left, rear-left, rear-right, front-right."""
    x, y, heading, length, width = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in
                                                         (x, y, heading, length, width)))
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = length / 2.0, width / 2.0
    local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2) signs of (l, w)
    lx = local[:, 0] * hl[..., None]
    ly = local[:, 1] * hw[..., None]
    cx = x[..., None] + c[..., None] * lx - s[..., None] * ly
    cy = y[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([cx, cy], axis=-1)
