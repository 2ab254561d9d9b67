"""Plans drawn where people look at them: on the front cameras and in a bird's-eye view, plus report grids.

Users ask for exactly this and NAVSIM only half provides it: the predicted trajectory projected
onto CAM_F0 (and the L0|F0|R0 stitch the model sees), all modes of a multi-modal planner faded and the chosen one
bold, the ground truth alongside, and a BEV plot with map polygons, boxes and trajectories. Images are RGB uint8
(H, W, 3), as read by navsim_io.sensors.read_jpeg; `write_png` converts for OpenCV.

Trajectories are ego-frame `(N, 3)` poses (x forward, y left); the current pose (0, 0) is prepended when drawing so
that a plan starts at the car. On cameras the path is drawn on the ground plane z = `ground_z` (0 in the synthetic
world, where the rear-axle frame sits on the road).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from e2e.features import stitch_cameras
from navsim_io.geometry import absolute_to_relative_points, box_corners
from navsim_io.sensors import CameraCalibration, project_points
from navsim_io.vehicle import LENGTH, REAR_AXLE_TO_CENTER, WIDTH

# RGB colours
PLAN_COLOR = (230, 40, 40)
MODE_COLOR = (255, 150, 40)
GT_COLOR = (40, 210, 70)
EGO_COLOR = (250, 250, 250)
BOX_COLORS = {"vehicle": (90, 160, 255), "pedestrian": (255, 90, 200), "bicycle": (200, 120, 255)}
OTHER_BOX_COLOR = (170, 170, 170)
MAP_COLORS = {  # drawn in this order (later on top)
    "ROADBLOCK": (70, 70, 78), "ROADBLOCK_CONNECTOR": (70, 70, 78), "INTERSECTION": (82, 82, 92),
    "CARPARK_AREA": (60, 70, 64), "WALKWAYS": (110, 104, 96), "CROSSWALK": (150, 150, 150),
}
LANE_LINE_COLOR = (120, 120, 135)
BACKGROUND = (30, 30, 34)


@dataclass
class Plan:
    """What an agent proposed for one scene: the chosen trajectory, and (multi-modal planners) all modes + scores."""

    trajectory: np.ndarray  # (N, 3)
    modes: np.ndarray | None = None  # (K, N, 3)
    scores: np.ndarray | None = None  # (K,) logits or probabilities; higher = better


def _path_xy(poses: np.ndarray, step: float = 0.25) -> np.ndarray:
    """(M, 2) the origin + waypoints, densified every `step` metres so that clipping at the image border and
    behind the camera loses at most one short piece of the path."""
    xy = np.vstack([np.zeros((1, 2)), np.asarray(poses, dtype=np.float64).reshape(-1, np.shape(poses)[-1])[:, :2]])
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    out = [xy[:1]]
    for i, length in enumerate(seg):
        n = max(1, int(np.ceil(length / step)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(xy[i] + t * (xy[i + 1] - xy[i]))
    return np.concatenate(out)


def draw_path_on_camera(image: np.ndarray, calib: CameraCalibration, poses: np.ndarray, color, thickness: int,
                        ground_z: float = 0.0) -> None:
    """Draw an ego-frame path on the ground into `image` (in place): segments between consecutive visible points."""
    xy = _path_xy(poses)
    points = np.column_stack([xy, np.full(len(xy), ground_z)])
    uv, valid = project_points(points, calib, image.shape[:2])
    pix = np.round(uv).astype(np.int32)
    for i in np.nonzero(valid[:-1] & valid[1:])[0]:
        cv2.line(image, tuple(int(v) for v in pix[i]), tuple(int(v) for v in pix[i + 1]), color, thickness,
                 cv2.LINE_AA)


def _draw_faded(image: np.ndarray, draw, alpha: float) -> None:
    """Run `draw(canvas)` on a copy and blend only the pixels it changed, with opacity `alpha`."""
    canvas = image.copy()
    draw(canvas)
    changed = np.any(canvas != image, axis=-1)
    blended = cv2.addWeighted(canvas, alpha, image, 1.0 - alpha, 0.0)
    image[changed] = blended[changed]


def _other_modes(plan: Plan) -> np.ndarray:
    """The modes other than the chosen one (the best-scoring), for faded drawing."""
    if plan.modes is None or len(plan.modes) == 0:
        return np.zeros((0, *np.shape(plan.trajectory)))
    modes = np.asarray(plan.modes)
    best = int(np.argmax(plan.scores)) if plan.scores is not None else None
    return np.delete(modes, best, axis=0) if best is not None else modes


def render_camera(image: np.ndarray, calib: CameraCalibration, plan: Plan | None, gt: np.ndarray | None = None,
                  ground_z: float = 0.0, thickness: int = 3, mode_alpha: float = 0.45) -> np.ndarray:
    """A copy of one camera image with the plan (modes faded, chosen plan bold) and the GT trajectory drawn."""
    out = np.ascontiguousarray(image).copy()
    if gt is not None:
        draw_path_on_camera(out, calib, gt, GT_COLOR, thickness, ground_z)
    if plan is not None:
        others = _other_modes(plan)
        if len(others):
            _draw_faded(out, lambda canvas: [draw_path_on_camera(canvas, calib, m, MODE_COLOR, max(1, thickness - 1),
                                                                 ground_z) for m in others], mode_alpha)
        draw_path_on_camera(out, calib, plan.trajectory, PLAN_COLOR, thickness, ground_z)
    return out


def camera_calibration(camera) -> CameraCalibration:
    """Calibration of a loaded `navsim_io.scene.Camera`."""
    return CameraCalibration(intrinsics=camera.intrinsics, sensor2lidar_rotation=camera.sensor2lidar_rotation,
                             sensor2lidar_translation=camera.sensor2lidar_translation, distortion=camera.distortion)


def render_front_stitch(cameras, plan: Plan | None, gt: np.ndarray | None = None, width: int = 1024,
                        height: int = 256, ground_z: float = 0.0, thickness: int = 3) -> np.ndarray:
    """The L0 | F0 | R0 stitch (TransFuser's crop and resize, from e2e.features) with the plan drawn on each."""
    drawn = []
    for name in ("cam_l0", "cam_f0", "cam_r0"):
        camera = getattr(cameras, name)
        if camera.image is None:
            raise ValueError(f"render_front_stitch: {name} was not loaded (sensor config must include it)")
        drawn.append(render_camera(camera.image, camera_calibration(camera), plan, gt, ground_z, thickness))
    return stitch_cameras(*drawn, width=width, height=height)


# ------------------------------------------------------------------------------------------------------------ BEV


@dataclass(frozen=True)
class BevView:
    """Ego-frame window of a BEV image: x (forward) up, y (left) to the left, `ppm` pixels per metre."""

    x_min: float = -16.0
    x_max: float = 48.0
    y_half: float = 32.0
    ppm: float = 8.0

    @property
    def shape(self) -> tuple[int, int]:
        return int(round((self.x_max - self.x_min) * self.ppm)), int(round(2 * self.y_half * self.ppm))

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) ego xy -> (..., 2) float pixel (col, row)."""
        xy = np.asarray(xy, dtype=np.float64)
        col = (self.y_half - xy[..., 1]) * self.ppm
        row = (self.x_max - xy[..., 0]) * self.ppm
        return np.stack([col, row], axis=-1)


@dataclass
class BevScene:
    """What a BEV plot shows besides the plan, all in the ego frame of the current frame."""

    polygons: list[tuple[str, np.ndarray]]  # (layer name, (M, 2) exterior)
    lane_lines: list[np.ndarray]  # (M, 2) lane baselines
    boxes: np.ndarray  # (N, 5) x, y, heading, length, width
    box_names: list[str]


def bev_scene_from_scene(scene, radius: float = 48.0) -> BevScene:
    """Map polygons, lane baselines and current-frame boxes of a `navsim_io.scene.Scene`, in its ego frame."""
    from navsim_io.maps import SemanticMapLayer

    current = scene.frames[scene.scene_metadata.num_history_frames - 1]
    origin = current.ego_status.ego_pose
    layers = [SemanticMapLayer[name] for name in MAP_COLORS] + [SemanticMapLayer.LANE,
                                                                 SemanticMapLayer.LANE_CONNECTOR]
    objects = scene.map_api.get_proximal_map_objects(origin[:2], radius, layers)
    polygons = []
    for name in MAP_COLORS:
        for obj in objects.get(SemanticMapLayer[name], []):
            geoms = getattr(obj.polygon, "geoms", [obj.polygon])
            polygons += [(name, absolute_to_relative_points(origin, np.asarray(g.exterior.coords)[:, :2]))
                         for g in geoms]
    lanes = [absolute_to_relative_points(origin, obj.baseline_path[:, :2])
             for layer in (SemanticMapLayer.LANE, SemanticMapLayer.LANE_CONNECTOR) for obj in objects.get(layer, [])]
    ann = current.annotations
    if ann is None or len(ann.boxes) == 0:
        boxes, names = np.zeros((0, 5)), []
    else:
        b = np.asarray(ann.boxes, dtype=np.float64)  # x, y, z, length, width, height, heading
        boxes, names = np.column_stack([b[:, 0], b[:, 1], b[:, 6], b[:, 3], b[:, 4]]), [str(n) for n in ann.names]
    return BevScene(polygons=polygons, lane_lines=lanes, boxes=boxes, box_names=names)


def _poly(image: np.ndarray, view: BevView, xy: np.ndarray, color, thickness: int = -1) -> None:
    pts = np.round(view.to_pixel(xy) * 4).astype(np.int32)  # 2 fractional bits: sub-pixel accurate outlines
    if thickness < 0:
        cv2.fillPoly(image, [pts], color, cv2.LINE_AA, shift=2)
    else:
        cv2.polylines(image, [pts], True, color, thickness, cv2.LINE_AA, shift=2)


def _path(image: np.ndarray, view: BevView, poses: np.ndarray, color, thickness: int) -> None:
    pts = np.round(view.to_pixel(_path_xy(poses, step=1e9)) * 4).astype(np.int32)
    cv2.polylines(image, [pts], False, color, thickness, cv2.LINE_AA, shift=2)
    for p in pts[1:]:
        cv2.circle(image, tuple(int(v) for v in p), 4 * (thickness + 1), color, -1, cv2.LINE_AA, shift=2)


def render_bev(plan: Plan | None, gt: np.ndarray | None = None, bev: BevScene | None = None,
               view: BevView = BevView(), mode_alpha: float = 0.45) -> np.ndarray:
    """BEV image (RGB): map polygons and lanes, boxes, ego box, GT (green), modes (faded) and the plan (red)."""
    image = np.empty((*view.shape, 3), dtype=np.uint8)
    image[:] = BACKGROUND
    if bev is not None:
        for name in MAP_COLORS:
            for layer, xy in bev.polygons:
                if layer == name:
                    _poly(image, view, xy, MAP_COLORS[name])
        for line in bev.lane_lines:
            pts = np.round(view.to_pixel(line) * 4).astype(np.int32)
            cv2.polylines(image, [pts], False, LANE_LINE_COLOR, 1, cv2.LINE_AA, shift=2)
        for box, name in zip(bev.boxes, bev.box_names):
            corners = box_corners(*box)
            _poly(image, view, corners, BOX_COLORS.get(name, OTHER_BOX_COLOR), 2)
    ego = box_corners(REAR_AXLE_TO_CENTER, 0.0, 0.0, LENGTH, WIDTH)  # the Pacifica at the rear-axle origin
    _poly(image, view, ego, EGO_COLOR, 2)
    if gt is not None:
        _path(image, view, gt, GT_COLOR, 2)
    if plan is not None:
        others = _other_modes(plan)
        if len(others):
            _draw_faded(image, lambda canvas: [_path(canvas, view, m, MODE_COLOR, 1) for m in others], mode_alpha)
        _path(image, view, plan.trajectory, PLAN_COLOR, 2)
    return image


# ---------------------------------------------------------------------------------------------------- composition


def caption(image: np.ndarray, lines: Sequence[str], height: int = 22) -> np.ndarray:
    """`image` with a dark strip of text lines on top."""
    strip = np.zeros((height * len(lines), image.shape[1], 3), dtype=np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(strip, text, (6, height * i + height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (235, 235, 235), 1,
                    cv2.LINE_AA)
    return np.vstack([strip, image])


def hstack_fit(images: Sequence[np.ndarray], height: int) -> np.ndarray:
    """Images resized to a common height and placed side by side."""
    resized = [cv2.resize(im, (max(1, int(round(im.shape[1] * height / im.shape[0]))), height),
                          interpolation=cv2.INTER_AREA) for im in images]
    return np.hstack(resized)


def grid(images: Sequence[np.ndarray], columns: int, pad: int = 6) -> np.ndarray:
    """Tiles of possibly different sizes on a dark grid (row-major)."""
    if not images:
        raise ValueError("grid: no images")
    columns = max(1, min(columns, len(images)))
    rows = [images[i: i + columns] for i in range(0, len(images), columns)]
    cell_h = max(im.shape[0] for im in images)
    cell_w = max(im.shape[1] for im in images)
    out = np.full((len(rows) * (cell_h + pad) + pad, columns * (cell_w + pad) + pad, 3), 16, dtype=np.uint8)
    for r, row in enumerate(rows):
        for c, im in enumerate(row):
            y, x = pad + r * (cell_h + pad), pad + c * (cell_w + pad)
            out[y: y + im.shape[0], x: x + im.shape[1]] = im
    return out


def write_png(path: str | Path, image_rgb: np.ndarray) -> Path:
    """Write an RGB image as PNG (OpenCV wants BGR); the folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path


def select_best_worst(rows: Iterable[dict], count: int) -> tuple[list[dict], list[dict]]:
    """The `count` highest- and lowest-scoring valid rows of an evaluation (ties broken by token)."""
    valid = sorted((r for r in rows if r.get("valid") and np.isfinite(r.get("score", np.nan))),
                   key=lambda r: (-r["score"], r["token"]))
    worst = sorted(valid, key=lambda r: (r["score"], r["token"]))[:count]
    return valid[:count], worst


# ------------------------------------------------------------------------------------------------- agent -> panel


def predict_plan(agent, agent_input, scene=None) -> Plan:
    """The agent's plan for one input. Learned agents (e2e.agents.AbstractAgent) give all their outputs through
    `predict`, so that a multi-modal planner's `mode_trajectories` / `mode_scores` come along; others use
    `compute_trajectory` (privileged ones with the scene)."""
    from e2e.agents import AbstractAgent

    if isinstance(agent, AbstractAgent):
        out = {k: v.numpy() for k, v in agent.predict(agent_input).items()}
        return Plan(out["trajectory"], out.get("mode_trajectories"), out.get("mode_scores"))
    if getattr(agent, "requires_scene", False):
        return Plan(np.asarray(agent.compute_trajectory(agent_input, scene).poses))
    return Plan(np.asarray(agent.compute_trajectory(agent_input).poses))


def _pad_width(image: np.ndarray, width: int) -> np.ndarray:
    if image.shape[1] >= width:
        return image
    pad = np.full((image.shape[0], width - image.shape[1], 3), 16, dtype=np.uint8)
    return np.hstack([image, pad])


def render_scene_panel(scene, plan: Plan, title: Sequence[str] = (), stitch_width: int = 1024,
                       view: BevView = BevView(), with_map: bool = True) -> np.ndarray:
    """One token at a glance: the L0|F0|R0 stitch on top, CAM_F0 and the BEV below, GT green, plan red, modes
    orange; `title` lines (token, scores) above. `scene` must hold the current frame's three front cameras."""
    current = scene.frames[scene.scene_metadata.num_history_frames - 1].cameras
    gt = scene.get_future_trajectory(len(plan.trajectory)).poses
    stitch = render_front_stitch(current, plan, gt, width=stitch_width, height=stitch_width // 4)
    front = render_camera(current.cam_f0.image, camera_calibration(current.cam_f0), plan, gt)
    bev = render_bev(plan, gt, bev_scene_from_scene(scene) if with_map else None, view)
    bottom = hstack_fit([front, bev], height=view.shape[0] // 2 * 2)
    if bottom.shape[1] > stitch_width:
        bottom = cv2.resize(bottom, (stitch_width, int(round(bottom.shape[0] * stitch_width / bottom.shape[1]))),
                            interpolation=cv2.INTER_AREA)
    panel = np.vstack([_pad_width(stitch, bottom.shape[1]), _pad_width(bottom, stitch.shape[1])])
    return caption(panel, list(title)) if title else panel


def score_title(label: str, token: str, row: dict | None) -> list[str]:
    """Caption lines of a panel: label, token and (when scored) the PDM score with its v1.1 sub-scores."""
    if row is None or not row.get("valid", False):
        return [f"{label}: {token}" + ("  (not scored)" if row is not None else "")]
    parts = [f"{short} {row[key]:.2f}" for short, key in (("NC", "no_at_fault_collisions"),
                                                          ("DAC", "drivable_area_compliance"),
                                                          ("EP", "ego_progress"),
                                                          ("TTC", "time_to_collision_within_bound"),
                                                          ("C", "comfort")) if key in row]
    return [f"{label}: {token}  PDMS {row['score']:.3f}", "  ".join(parts)]


def render_report(agent, scene_loader, selection: Sequence[tuple[str, str, dict | None]], out_dir: str | Path,
                  columns: int = 2, stitch_width: int = 768, with_map: bool = True) -> Path:
    """Panels for `(label, token, score row or None)` entries -> `<label>_<token>.png` each + `report.png` grid.

    The loader must load the three front cameras of the current frame (and the agent's own sensors)."""
    out_dir = Path(out_dir)
    panels = []
    for label, token, row in selection:
        scene = scene_loader.get_scene_from_token(token)
        plan = predict_plan(agent, scene.get_agent_input(), scene)
        panel = render_scene_panel(scene, plan, score_title(label, token, row), stitch_width, with_map=with_map)
        write_png(out_dir / f"{label}_{token}.png", panel)
        panels.append(panel)
    return write_png(out_dir / "report.png", grid(panels, columns=columns))
