"""Camera rig and OpenCV renderer of the synthetic world.

The rig is NAVSIM's 8-camera layout (nuPlan's Pacifica: F0 ahead, L0/R0 at +-55 deg, L1/R1 sideways, L2/R2 and B0
behind; 1920x1080 pinhole, f ~ 1545 px) scaled to the chosen resolution, so intrinsics and extrinsics stay
plausible for any image size. Rendering is two passes: the flat ground is looked up per pixel in the town's
surface raster (the ray of each pixel meets z = 0 at a fixed ego-frame point, precomputed once per camera), then
box parts are painted far to near with their visible faces shaded, which gives correct occlusion for convex,
non-intersecting boxes. The log's look (looks.py) sets the sky, the sun of the face shading, the haze (per ground
pixel by its ground distance, per part by its centre's distance) and the exposure / white balance of the result.
"""

from __future__ import annotations

import cv2
import numpy as np

from navsim_io.geometry import relative_to_absolute_points
from navsim_io.logs import CAMERA_CHANNELS
from navsim_io.sensors import CameraCalibration
from navsim_io.synthetic.ground import SURFACE_RGB, GroundRaster
from navsim_io.synthetic.looks import DAY, Look, apply_gain
from navsim_io.synthetic.scenery import BoxPart

NAVSIM_WIDTH, NAVSIM_HEIGHT = 1920, 1080
NAVSIM_FOCAL, NAVSIM_CY = 1545.0, 560.0
FRONT_CHANNELS = ("CAM_L0", "CAM_F0", "CAM_R0")

# channel: x, y, z (m, rear-axle ego frame) and yaw (deg, left positive) of the camera; pitch 1 deg down.
CAMERA_MOUNTS = {
    "CAM_F0": (1.68, 0.00, 1.52, 0.0),
    "CAM_L0": (1.56, 0.46, 1.51, 55.0),
    "CAM_L1": (1.05, 0.95, 1.58, 90.0),
    "CAM_L2": (-0.55, 0.85, 1.56, 145.0),
    "CAM_R0": (1.56, -0.46, 1.51, -55.0),
    "CAM_R1": (1.05, -0.95, 1.58, -90.0),
    "CAM_R2": (-0.55, -0.85, 1.56, -145.0),
    "CAM_B0": (-0.90, 0.00, 1.55, 180.0),
}
PITCH_DEG = 1.0

MAX_GROUND = 220.0
NEAR = 0.05

# faces of a box as corner indices (corner index bits = 4*(x>0) + 2*(y>0) + (z>0)) and local normals
_FACES = (((4, 5, 7, 6), (1, 0, 0)), ((0, 2, 3, 1), (-1, 0, 0)), ((2, 6, 7, 3), (0, 1, 0)),
          ((0, 1, 5, 4), (0, -1, 0)), ((1, 3, 7, 5), (0, 0, 1)), ((0, 4, 6, 2), (0, 0, -1)))


def camera_rotation(yaw_deg: float, pitch_deg: float = PITCH_DEG) -> np.ndarray:
    """Camera (optical: x right, y down, z forward) -> ego rotation for a camera looking at yaw, pitched down."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p = np.radians(pitch_deg)
    ry = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
    y = np.radians(yaw_deg)
    rz = np.array([[np.cos(y), -np.sin(y), 0.0], [np.sin(y), np.cos(y), 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ base


def camera_rig(front_hw: tuple[int, int], other_hw: tuple[int, int]) -> dict[str, tuple[CameraCalibration, tuple]]:
    """Calibration and image size (H, W) per channel; the 3 front cameras at `front_hw`, the others at `other_hw`."""
    rig = {}
    for channel in CAMERA_CHANNELS:
        h, w = front_hw if channel in FRONT_CHANNELS else other_hw
        sx, sy = w / NAVSIM_WIDTH, h / NAVSIM_HEIGHT
        k = np.array([[NAVSIM_FOCAL * sx, 0.0, NAVSIM_WIDTH / 2 * sx],
                      [0.0, NAVSIM_FOCAL * sy, NAVSIM_CY * sy], [0.0, 0.0, 1.0]])
        x, y, z, yaw = CAMERA_MOUNTS[channel]
        rig[channel] = (CameraCalibration(k, camera_rotation(yaw), np.array([x, y, z]), np.zeros(5)), (h, w))
    return rig


_SURFACE_F32 = SURFACE_RGB.astype(np.float32)
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_FACE_INDEX = np.array([f for f, _ in _FACES])
_FACE_NORMALS = np.array([n for _, n in _FACES], dtype=np.float64)


class PreparedParts:
    """Box parts as arrays (corners, face normals, face colours shaded by the look's sun), computed once per frame
    for all cameras."""

    def __init__(self, parts: list[BoxPart], look: Look = DAY):
        self.parts = parts
        n = len(parts)
        if n == 0:
            self.corners = np.zeros((0, 8, 3))
            return
        centers = np.array([p.center for p in parts])
        sizes = np.array([p.size for p in parts])
        yaws = np.array([p.yaw for p in parts])
        c, s = np.cos(yaws), np.sin(yaws)
        local = _SIGNS[None] * sizes[:, None, :] / 2
        self.corners = np.stack([c[:, None] * local[..., 0] - s[:, None] * local[..., 1] + centers[:, None, 0],
                                 s[:, None] * local[..., 0] + c[:, None] * local[..., 1] + centers[:, None, 1],
                                 local[..., 2] + centers[:, None, 2]], axis=-1)            # (P, 8, 3)
        nx, ny = _FACE_NORMALS[None, :, 0], _FACE_NORMALS[None, :, 1]
        self.normals = np.stack([c[:, None] * nx - s[:, None] * ny, s[:, None] * nx + c[:, None] * ny,
                                 np.broadcast_to(_FACE_NORMALS[None, :, 2], (n, len(_FACES)))], axis=-1)
        self.face_centers = self.corners[:, _FACE_INDEX].mean(axis=2)                      # (P, F, 3)
        shade = look.ambient + (1.0 - look.ambient) * np.clip(self.normals @ look.sun_direction(), 0.0, None)
        base = np.array([p.rgb for p in parts], dtype=np.float64)
        self.colors = base[:, None, :] * shade[..., None]
        for i, p in enumerate(parts):
            if p.front_rgb is not None:
                self.colors[i, 0] = p.front_rgb                                           # face 0 is +x
        self.centers = centers
        self.radius = np.linalg.norm(sizes, axis=1) / 2


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (K, 3) against the plane z = NEAR."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


class CameraRenderer:
    """Renders one camera of the rig; construct once per camera and town, call `render` per frame."""

    def __init__(self, calib: CameraCalibration, image_hw: tuple[int, int], ground: GroundRaster):
        self.calib, self.hw, self.ground = calib, image_hw, ground
        h, w = image_hw
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pix = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
        rays = pix @ np.linalg.inv(calib.intrinsics).T @ calib.sensor2lidar_rotation.T  # ego-frame directions
        origin = calib.sensor2lidar_translation
        down = rays[:, 2] < -1e-6
        t = np.where(down, -origin[2] / np.where(down, rays[:, 2], -1.0), np.inf)
        dist = t * np.linalg.norm(rays, axis=1)
        hit = down & (dist < MAX_GROUND)
        self.ground_index = np.nonzero(hit)[0]
        self.ground_xy = (origin[:2] + rays[hit, :2] * t[hit, None])
        self.ground_distance = dist[hit]
        self.down = down
        elevation = np.arctan2(rays[:, 2], np.linalg.norm(rays[:, :2], axis=1))
        self.sky_blend = np.clip(elevation / np.radians(25.0), 0.0, 1.0)[:, None]
        self._per_look: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _look_arrays(self, look: Look) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ground clear share, ground haze colour, background) of a look's haze and sky, computed on first use
        (keyed by those alone: a log's own exposure does not make new arrays)."""
        key = (look.haze_rgb, look.haze_distance, look.sky_top, look.sky_horizon)
        if key not in self._per_look:
            haze = np.asarray(look.haze_rgb, dtype=np.float64)
            fog = (1.0 - np.exp(-self.ground_distance / look.haze_distance))[:, None]
            a = self.sky_blend
            background = np.asarray(look.sky_horizon, dtype=np.float64) * (1 - a) + \
                np.asarray(look.sky_top, dtype=np.float64) * a
            background[self.down] = haze
            self._per_look[key] = ((1.0 - fog).astype(np.float32), (haze[None] * fog).astype(np.float32),
                                    background.clip(0, 255).astype(np.uint8))
        return self._per_look[key]

    def render(self, ego_pose: np.ndarray, parts: PreparedParts | list[BoxPart], look: Look = DAY) -> np.ndarray:
        """RGB uint8 (H, W, 3) image seen from the ego at global rear-axle pose `ego_pose` in `look` (a
        PreparedParts should be shaded with the same look)."""
        h, w = self.hw
        clear, haze, background = self._look_arrays(look)
        img = background.copy()
        surface = _SURFACE_F32[self.ground.lookup(relative_to_absolute_points(ego_pose, self.ground_xy))]
        surface *= clear
        surface += haze
        img[self.ground_index] = surface.astype(np.uint8)
        image = img.reshape(h, w, 3)
        self._draw_parts(image, parts if isinstance(parts, PreparedParts) else PreparedParts(parts, look), look)
        return apply_gain(image, look)

    def _draw_parts(self, image: np.ndarray, prepared: PreparedParts, look: Look) -> None:
        if len(prepared.corners) == 0:
            return
        rot, trans, k = self.calib.sensor2lidar_rotation, self.calib.sensor2lidar_translation, self.calib.intrinsics
        h, w = self.hw
        cam = (prepared.corners - trans) @ rot                                            # (P, 8, 3)
        centre_cam = (prepared.centers - trans) @ rot
        dist = np.linalg.norm(centre_cam, axis=1)
        z = cam[..., 2]
        in_front = np.all(z >= NEAR, axis=1)
        uv = cam[..., :2] / np.maximum(z, NEAR)[..., None] @ k[:2, :2].T + k[:2, 2]
        on_image = ~((uv[..., 0].max(1) < 0) | (uv[..., 0].min(1) >= w) | (uv[..., 1].max(1) < 0) |
                     (uv[..., 1].min(1) >= h))
        candidate = (np.any(z >= NEAR, axis=1)) & (dist < MAX_GROUND) & (on_image | ~in_front)
        visible_face = np.einsum("pfk,pfk->pf", prepared.normals, prepared.face_centers - trans) < 0
        fog = (1.0 - np.exp(-dist / look.haze_distance))[:, None, None]
        colors = prepared.colors * (1 - fog) + np.asarray(look.haze_rgb, dtype=np.float64) * fog
        for i in sorted(np.nonzero(candidate)[0], key=lambda j: -dist[j]):
            for f in np.nonzero(visible_face[i])[0]:
                idx = _FACE_INDEX[f]
                if in_front[i]:
                    face_uv = uv[i, idx]
                else:
                    poly = _clip_near(cam[i, idx])
                    if len(poly) < 3:
                        continue
                    face_uv = poly[:, :2] / poly[:, 2:3] @ k[:2, :2].T + k[:2, 2]
                pts = np.round(np.clip(face_uv, -4 * w, 5 * w) * 16).astype(np.int32)
                cv2.fillPoly(image, [pts], tuple(int(v) for v in colors[i, f]), lineType=cv2.LINE_AA, shift=4)
