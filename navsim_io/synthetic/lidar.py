"""Merged LiDAR of the synthetic world: beams cast against the flat ground and every box part.

NAVSIM's merged cloud comes from 5 sensors and is already in the ego frame (docs/data_format.md); here one
spinning sensor on the roof provides the rings, and `lidar_info` records which of 5 azimuth sectors (standing in
for the 5 sensors) a point came from. Ground returns take their intensity from the surface raster (paint is
bright, asphalt dark), box returns from their category; ranges get a little Gaussian noise and a few beams drop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navsim_io.geometry import relative_to_absolute_points, wrap_angle
from navsim_io.synthetic.ground import SURFACE_INTENSITY, GroundRaster
from navsim_io.synthetic.scenery import CATEGORY_INTENSITY, BoxPart

LIDAR_ORIGIN = np.array([1.5, 0.0, 1.9])  # ego frame (z = 0 is the ground)


@dataclass(frozen=True)
class LidarSpec:
    rings: int = 32
    azimuth_steps: int = 720
    min_elevation_deg: float = -25.0
    max_elevation_deg: float = 8.0
    max_range: float = 80.0
    range_noise: float = 0.02
    dropout: float = 0.04


def beam_directions(spec: LidarSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit directions (R, 3) of all beams, their ring index and azimuth (rad), ring-major order."""
    elev = np.radians(np.linspace(spec.min_elevation_deg, spec.max_elevation_deg, spec.rings))
    azim = np.linspace(-np.pi, np.pi, spec.azimuth_steps, endpoint=False)
    e, a = np.meshgrid(elev, azim, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(spec.rings), spec.azimuth_steps)
    return dirs, ring, a.reshape(-1)


def ray_box_distance(origin: np.ndarray, dirs: np.ndarray, parts: list[BoxPart]) -> tuple[np.ndarray, np.ndarray]:
    """Distance along each ray (R,) to the nearest box part (inf if none) and that part's index (-1 if none).

    Slab test in each box's own frame, vectorised over rays x boxes.
    """
    n = len(dirs)
    if not parts:
        return np.full(n, np.inf), np.full(n, -1)
    centers = np.array([p.center for p in parts])
    half = np.array([p.size for p in parts]) / 2
    yaws = np.array([p.yaw for p in parts])
    c, s = np.cos(yaws), np.sin(yaws)
    rel = origin[None] - centers                                              # (B, 3)
    o_local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
    dx = dirs[:, None, 0] * c[None] + dirs[:, None, 1] * s[None]              # (R, B)
    dy = -dirs[:, None, 0] * s[None] + dirs[:, None, 1] * c[None]
    dz = np.broadcast_to(dirs[:, None, 2], dx.shape)
    t_near = np.full(dx.shape, -np.inf)
    t_far = np.full(dx.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, d in enumerate((dx, dy, dz)):
            o = o_local[None, :, axis]
            inv = 1.0 / d
            t1 = (-half[None, :, axis] - o) * inv
            t2 = (half[None, :, axis] - o) * inv
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            parallel = np.abs(d) < 1e-12
            outside = parallel & (np.abs(o) > half[None, :, axis])
            lo = np.where(parallel, np.where(outside, np.inf, -np.inf), lo)
            hi = np.where(parallel, np.where(outside, -np.inf, np.inf), hi)
            t_near = np.maximum(t_near, lo)
            t_far = np.minimum(t_far, hi)
    hit = (t_near <= t_far) & (t_far > 0)
    t = np.where(hit, np.maximum(t_near, 0.0), np.inf)
    best = np.argmin(t, axis=1)
    dist = t[np.arange(n), best]
    return dist, np.where(np.isfinite(dist), best, -1)


class LidarScanner:
    """Precomputes the beams and their ground hits (fixed in the ego frame on flat ground); `scan` per frame."""

    def __init__(self, spec: LidarSpec, ground: GroundRaster):
        self.spec, self.ground = spec, ground
        self.dirs, self.ring, azim = beam_directions(spec)
        self.azimuth = azim
        self.sector = np.floor((azim + np.pi) / (2 * np.pi / 5)).astype(np.int64).clip(0, 4)
        down = self.dirs[:, 2] < -1e-6
        self.t_ground = np.where(down, -LIDAR_ORIGIN[2] / np.where(down, self.dirs[:, 2], -1.0), np.inf)

    def _box_hits(self, parts: list[BoxPart]) -> tuple[np.ndarray, np.ndarray]:
        """`ray_box_distance` over all beams, testing each box only against the beams of its azimuth sector."""
        t_box = np.full(len(self.dirs), np.inf)
        which = np.full(len(self.dirs), -1)
        step = 2 * np.pi / self.spec.azimuth_steps
        for i, part in enumerate(parts):
            rel = part.center[:2] - LIDAR_ORIGIN[:2]
            dist = float(np.hypot(*rel))
            radius = float(np.hypot(*part.size[:2])) / 2 + 0.05
            if dist <= radius:
                sel = np.arange(len(self.dirs))
            else:
                half = np.arcsin(radius / dist) + step
                dev = np.abs(wrap_angle(self.azimuth - np.arctan2(rel[1], rel[0])))
                sel = np.nonzero(dev <= half)[0]
            if len(sel) == 0:
                continue
            d, hit = ray_box_distance(LIDAR_ORIGIN, self.dirs[sel], [part])
            better = (hit >= 0) & (d < t_box[sel])
            t_box[sel[better]] = d[better]
            which[sel[better]] = i
        return t_box, which

    def scan(self, ego_pose: np.ndarray, parts: list[BoxPart], rng: np.random.Generator) -> np.ndarray:
        """(6, N) float32 points x, y, z, intensity, ring, lidar_info in the ego frame."""
        # a part can return a point only if its footprint's circle reaches inside the range
        near = [p for p in parts if np.linalg.norm(p.center[:2] - LIDAR_ORIGIN[:2]) <
                self.spec.max_range + np.hypot(*p.size[:2]) / 2]
        t_box, which = self._box_hits(near)
        t = np.minimum(self.t_ground, t_box)
        keep = np.isfinite(t) & (t < self.spec.max_range) & (rng.random(len(t)) >= self.spec.dropout)
        t = t + rng.normal(0.0, self.spec.range_noise, size=len(t))
        pts = LIDAR_ORIGIN + self.dirs * np.where(keep, t, 0.0)[:, None]
        intensity = np.zeros(len(t), dtype=np.float64)
        box_hit = t_box <= self.t_ground
        if np.any(keep & box_hit):
            cats = np.array([CATEGORY_INTENSITY.get(p.category, 30.0) for p in near])
            sel = keep & box_hit
            intensity[sel] = cats[which[sel]]
        ground_hit = keep & ~box_hit
        if np.any(ground_hit):
            global_xy = relative_to_absolute_points(ego_pose, pts[ground_hit, :2])
            intensity[ground_hit] = SURFACE_INTENSITY[self.ground.lookup(global_xy)]
        intensity = np.clip(intensity * rng.uniform(0.85, 1.15, size=len(t)), 0, 255)
        out = np.stack([pts[:, 0], pts[:, 1], pts[:, 2], intensity, self.ring, self.sector], axis=0)[:, keep]
        return out.astype(np.float32)
