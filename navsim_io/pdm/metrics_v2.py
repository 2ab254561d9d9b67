"""Metrics and rules that only NAVSIM v2 (EPDMS, navsim main) has (docs/pdm_score.md, 'What v2 changes').

TLC (red-light polygons per 10 Hz step), LK (20 consecutive steps > 0.5 m off the centerline outside
intersections), HC (comfort over the logged past + the simulation), the log-replay removal of tracks overlapping
the ego at t = 0, and the human penalty filter with the post-2025-09-29 behaviour (score recomputed).
"""

from __future__ import annotations

import numpy as np
import shapely
from numba import njit

from navsim_io.pdm import ego
from navsim_io.pdm.comfort import is_comfortable
from navsim_io.pdm.drivable_map import DrivableMap
from navsim_io.pdm.observation import Observation
from navsim_io.pdm.overlap import convex_intersects
from navsim_io.pdm.trajectory import interpolate_states_us
from navsim_io.pdm.world import PDMWorld

LANE_KEEPING_DEVIATION_M = 0.5
LANE_KEEPING_STEPS = int(np.ceil(2.0 / 0.1))
HISTORY_STEP_US = 100_000
STEPS_PER_SIGHTING = 5


def remove_initial_overlaps(obs: Observation, ego_state: np.ndarray) -> Observation:
    """Log-replay policy: drop every track whose t = 0 box intersects the ego footprint at t = 0."""
    footprint = ego.footprint_coords(ego_state[None])[0, :4]
    overlap = obs.present[0] & convex_intersects(footprint[None], obs.corners[0]) if obs.boxes.shape[1] else \
        np.zeros(0, dtype=bool)
    return obs.without(overlap)


def red_light_schedule(world: PDMWorld, drivable_map: DrivableMap, num_steps: int) -> list:
    """[(polygon, active (T,) bool)] of red on-route lane connectors; 10 Hz step k uses 2 Hz frame k // 5."""
    frames = world.red_light_ids
    if not frames:
        return []
    frame_of_step = np.minimum(np.arange(num_steps) // STEPS_PER_SIGHTING, len(frames) - 1)
    schedule = []
    for light in sorted({i for frame in frames for i in frame}):
        if light not in drivable_map.index:
            raise ValueError(f"token {world.token}: red traffic light {light!r} has no lane_connector polygon")
        active = np.array([light in frames[f] for f in frame_of_step], dtype=bool)
        schedule.append((drivable_map.polygon(light), active))
    return schedule


def ego_polygons(coords: np.ndarray) -> np.ndarray:
    """Shapely footprints (closed FL, RL, RR, FR ring) of (..., 5, 2) coords."""
    ring = coords.copy()
    ring[..., ego.CENTER, :] = ring[..., ego.FRONT_LEFT, :]
    return shapely.polygons(ring)


def traffic_light_compliance(coords: np.ndarray, red_lights: list) -> np.ndarray:
    """TLC: 0 if the footprint intersects a red-light polygon at any step where that light is red."""
    scores = np.ones(coords.shape[0])
    if not red_lights:
        return scores
    corners = coords[:, :, :4]
    low, high = corners.min(axis=2), corners.max(axis=2)  # (P, T, 2) footprint bounding boxes
    for polygon, active in red_lights:
        x0, y0, x1, y1 = shapely.bounds(polygon)
        near = active[None, : coords.shape[1]] & (low[..., 0] <= x1) & (high[..., 0] >= x0) & \
            (low[..., 1] <= y1) & (high[..., 1] >= y0)
        p, t = np.nonzero(near)
        if len(p):
            hit = shapely.intersects(ego_polygons(coords[p, t]), polygon)
            scores[np.unique(p[hit])] = 0.0
    return scores


@njit(cache=True)
def _has_long_run(exceeds: np.ndarray, evaluated: np.ndarray, steps: int) -> np.ndarray:
    """Per row: some `steps` consecutive evaluated steps all exceed (unevaluated steps neither count nor reset)."""
    out = np.zeros(exceeds.shape[0], dtype=np.bool_)
    for p in range(exceeds.shape[0]):
        run = 0
        for t in range(exceeds.shape[1]):
            if evaluated[p, t]:
                run = run + 1 if exceeds[p, t] else 0
                if run >= steps:
                    out[p] = True
                    break
    return out


def lane_keeping(coords: np.ndarray, areas, centerline: shapely.LineString) -> np.ndarray:
    """LK: 0 once the centre is > 0.5 m from the centerline for 20 consecutive non-intersection steps."""
    centre = coords[:, :, ego.CENTER]
    shapely.prepare(centerline)
    exceeds = ~shapely.dwithin(centerline, shapely.points(centre), LANE_KEEPING_DEVIATION_M)
    failed = _has_long_run(np.ascontiguousarray(exceeds), np.ascontiguousarray(~areas.center_in_intersection),
                           LANE_KEEPING_STEPS)
    return np.where(failed, 0.0, 1.0)


def history_states(world: PDMWorld) -> np.ndarray | None:
    """Logged past states at 0.1 s as NAVSIM pads HC: arange(start, end, 0.1 s) minus its last element."""
    if world.history_states is None or len(world.history_states) == 0:
        return None
    times_us = world.timestamp_us + np.round(np.asarray(world.history_times_s) * 1e6).astype(np.int64)
    times_us = np.concatenate([times_us, [world.timestamp_us]])
    states = np.concatenate([np.asarray(world.history_states, dtype=np.float64), world.ego_state[None]])
    order = np.argsort(times_us)
    times_us, states = times_us[order], states[order]
    sample_us = np.arange(times_us[0], times_us[-1], HISTORY_STEP_US, dtype=np.int64)[:-1]
    out = interpolate_states_us(times_us, states, sample_us)
    out[:, 7:] = 0.0  # steering, steering rate, yaw rate, yaw acceleration: zero in logged EgoStates
    return out


def history_comfort(world: PDMWorld, states: np.ndarray) -> np.ndarray:
    """HC: the six comfort checks (v2 windows) on [logged past, simulated states]; 1 without a past."""
    past = history_states(world)
    if past is None:
        return np.ones(states.shape[0])
    padded = np.concatenate([np.broadcast_to(past, (states.shape[0],) + past.shape), states], axis=1)
    return is_comfortable(padded, "v2")


def apply_human_filter(sub: dict, human: dict, columns) -> None:
    """Set the agent's value to 1 for every column where the human's value is exactly 0 (in place)."""
    for column in columns:
        if human[column][0] == 0.0:
            sub[column] = np.ones_like(sub[column])
