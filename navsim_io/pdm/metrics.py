"""The PDM sub-metrics shared by NAVSIM v1.1 and v2 (docs/pdm_score.md), vectorized over proposals x time.

Inputs are simulated states (P, T, 11), their footprints (P, T, 5, 2) (`ego.footprint_coords`), a `DrivableMap`
and an `Observation`. NAVSIM loops over time steps and tokens with a per-proposal ignore list; here the same
decisions are taken per (proposal, token) from the token's FIRST qualifying event, which is equivalent: a
not-at-fault event puts the token on the ignore list for good, an at-fault one fixes the score and time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from numba import njit

from navsim_io.pdm import ego
from navsim_io.pdm.drivable_map import DrivableMap
from navsim_io.pdm.observation import Observation
from navsim_io.pdm.overlap import box_hit_mask, convex_intersects
from navsim_io.pdm.world import STATE_HEADING, STATE_VX, STATE_VY, STATE_X, STATE_Y

STOPPED_SPEED_COLLISION = 5e-2  # nuPlan get_collision_type
STOPPED_SPEED_TTC = 5e-3
AHEAD_ANGLE = np.deg2rad(30.0)
BEHIND_ANGLE = np.deg2rad(150.0)
TTC_OFFSETS = np.arange(0, 10, 3)  # 0, 0.3, 0.6, 0.9 s
DDC_HORIZON = 10
DDC_COMPLIANCE_M = 2.0
DDC_VIOLATION_M = 6.0
PROGRESS_DISTANCE_THRESHOLD = 5.0
EGO_RADIUS = float(np.hypot(ego.HALF_LENGTH, ego.HALF_WIDTH))


def ttc_start_steps(metric: str, num_steps: int) -> int:
    """TTC start steps: all 41 in v1.1 (its 5 s cache covers k + 9 <= 49); v2 only those with k + 9 <= 40."""
    return num_steps if metric == "v1.1" else num_steps - int(TTC_OFFSETS[-1])


@dataclass
class EgoAreas:
    multiple_lanes: np.ndarray  # (P, T)
    non_drivable: np.ndarray  # (P, T)
    oncoming: np.ndarray  # (P, T): centre in no on-route lane
    center_in_intersection: np.ndarray  # (P, T)
    rear_axle_in_intersection: np.ndarray  # (P, T)


def ego_areas(states: np.ndarray, coords: np.ndarray, drivable_map: DrivableMap, route_lane_ids) -> EgoAreas:
    """NAVSIM's `_calculate_ego_area` flags plus the intersection tests of TTC, DDC (v2) and LK."""
    # Two point-in-polygon passes, each point against only the layers its flags need: the corners against every
    # lane and drivable polygon, the centre and rear axle against route lanes and intersections.
    route_ids = set(route_lane_ids)
    route = np.array([lid in route_ids for lid in drivable_map.ids], dtype=bool) & drivable_map.lanes
    inside = drivable_map.contains(coords[:, :, :4], drivable_map.lanes | drivable_map.drivable)
    lanes = inside[..., drivable_map.lanes]  # (P, T, 4, n_lanes)
    lanes_hit = lanes.any(axis=2)
    multiple = (lanes_hit.sum(-1) > 1) & ~(lanes.all(axis=2).any(-1))
    non_drivable = ~inside[..., drivable_map.drivable].any(-1).all(-1)
    points = np.stack([coords[:, :, 4], states[..., :2]], axis=2)  # (P, T, 2, 2) centre, rear axle
    inside = drivable_map.contains(points, route | drivable_map.intersections)
    in_intersection = inside[..., drivable_map.intersections].any(-1)
    oncoming = ~inside[:, :, 0, route].any(-1)
    return EgoAreas(multiple, non_drivable, oncoming, in_intersection[:, :, 0], in_intersection[:, :, 1])


def _box_hits(ego_corners: np.ndarray, ego_centres: np.ndarray, frames: np.ndarray, obs: Observation):
    """(p, k, n) of every intersecting (ego polygon (P, K, 4, 2), object n at observation frame frames[k])."""
    if obs.boxes.shape[1] == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    radius = 0.5 * np.hypot(obs.boxes[..., 3], obs.boxes[..., 4])
    return np.nonzero(box_hit_mask(ego_corners, ego_centres, EGO_RADIUS, frames, obs.present, obs.boxes[..., :2],
                                   radius, obs.corners))


def _relative_angle(states_pk: np.ndarray, points: np.ndarray) -> np.ndarray:
    """nuPlan's get_agent_relative_angle: arccos of ego heading . unit(rear axle -> point); NaN if coincident."""
    vec = points - states_pk[:, [STATE_X, STATE_Y]]
    heading = states_pk[:, STATE_HEADING]
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = vec / np.linalg.norm(vec, axis=-1, keepdims=True)
        return np.arccos(np.cos(heading) * unit[:, 0] + np.sin(heading) * unit[:, 1])


def _first_events(p: np.ndarray, n: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Indices of the first event (smallest `order`) of every (p, n) pair (at least one event)."""
    idx = np.lexsort((order, n, p))
    key_p, key_n = p[idx], n[idx]
    first = np.ones(len(idx), dtype=bool)
    first[1:] = (key_p[1:] != key_p[:-1]) | (key_n[1:] != key_n[:-1])
    return idx[first]


def no_at_fault_collisions(states, coords, obs: Observation, areas: EgoAreas, ignored: np.ndarray | None = None):
    """NC in {0, 0.5, 1} and the step of the first at-fault collision (inf if none) per proposal."""
    num_p, num_t = states.shape[:2]
    frames = np.arange(num_t)
    p, k, n = _box_hits(coords[:, :, :4], coords[:, :, 4], frames, obs)
    if ignored is not None:
        keep = ~ignored[n]
        p, k, n = p[keep], k[keep], n[keep]
    scores = np.ones(num_p)
    times = np.full(num_p, np.inf)
    if len(p) == 0:  # no contact at all: nothing to classify
        return scores, times
    st = states[p, k]
    ego_speed = np.hypot(st[:, STATE_VX], st[:, STATE_VY])
    centroids = obs.boxes[k, n, :2]
    stopped_ego = ego_speed <= STOPPED_SPEED_COLLISION
    stopped_track = ~obs.is_agent[n] | (obs.first_speed[n] <= STOPPED_SPEED_COLLISION)
    behind = _relative_angle(st, centroids) > BEHIND_ANGLE
    bumper = coords[p, k][:, [ego.FRONT_LEFT, ego.FRONT_RIGHT]]
    front = convex_intersects(bumper, obs.corners[k, n])
    lateral_at_fault = areas.multiple_lanes[p, k] | areas.non_drivable[p, k]
    at_fault = ~stopped_ego & (stopped_track | (~behind & (front | lateral_at_fault)))

    first = _first_events(p, n, k)
    first = first[at_fault[first]]
    values = np.where(obs.is_agent[n[first]], 0.0, 0.5)
    np.minimum.at(scores, p[first], values)
    np.minimum.at(times, p[first], k[first].astype(float))
    return scores, times


def time_to_collision(states, coords, obs: Observation, areas: EgoAreas, num_start_steps: int,
                      ignored: np.ndarray | None = None, step_s: float = 0.1):
    """TTC in {0, 1} and the first infraction step per proposal (constant-velocity ego projections)."""
    num_p = states.shape[0]
    speed = np.hypot(states[..., STATE_VX], states[..., STATE_VY])[:, :num_start_steps]
    heading = states[:, :num_start_steps, STATE_HEADING]
    dxy = np.stack([np.cos(heading) * speed, np.sin(heading) * speed], axis=-1)  # (P, K, 2)
    shifts = dxy[:, None] * (TTC_OFFSETS.astype(float) * step_s)[None, :, None, None]  # (P, J, K, 2)
    corners = coords[:, None, :num_start_steps, :4] + shifts[..., None, :]
    centres = coords[:, None, :num_start_steps, 4] + shifts
    frames = (np.arange(num_start_steps)[None] + TTC_OFFSETS[:, None]).reshape(-1)
    p, jk, n = _box_hits(corners.reshape(num_p, -1, 4, 2), centres.reshape(num_p, -1, 2), frames, obs)
    j, k = np.divmod(jk, num_start_steps)
    keep = speed[p, k] >= STOPPED_SPEED_TTC
    if ignored is not None:
        keep &= ~ignored[n]
    p, k, j, n = p[keep], k[keep], j[keep], n[keep]
    scores = np.ones(num_p)
    times = np.full(num_p, np.inf)
    if len(p) == 0:  # no projected contact at all: nothing to classify
        return scores, times
    st = states[p, k]
    angle = _relative_angle(st, obs.boxes[k + TTC_OFFSETS[j], n, :2])
    risky = areas.multiple_lanes[p, k] | areas.non_drivable[p, k] | areas.rear_axle_in_intersection[p, k]
    infraction = (angle < AHEAD_ANGLE) | (risky & ~(angle > BEHIND_ANGLE))

    first = _first_events(p, n, k * len(TTC_OFFSETS) + j)
    first = first[infraction[first]]
    scores[p[first]] = 0.0
    np.minimum.at(times, p[first], k[first].astype(float))
    return scores, times


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    return np.where(areas.non_drivable.any(axis=-1), 0.0, 1.0)


@njit(cache=True)
def _worst_window_distance(centre, counted, horizon):
    """Per proposal, the largest distance the centre (P, T, 2) moved on `counted` steps within a window of the
    last horizon + 1 steps; the running sum is NumPy's cumsum order, so the bits are those of the array version."""
    num_p, num_t = counted.shape
    out = np.empty(num_p)
    cumulative = np.zeros(num_t + 1)
    for p in range(num_p):
        worst = -np.inf
        for t in range(num_t):
            moved = 0.0
            if t > 0 and counted[p, t]:
                dx, dy = centre[p, t, 0] - centre[p, t - 1, 0], centre[p, t, 1] - centre[p, t - 1, 1]
                moved = math.sqrt(dx * dx + dy * dy)
            cumulative[t + 1] = cumulative[t] + moved
            worst = max(worst, cumulative[t + 1] - cumulative[max(0, t - horizon)])
        out[p] = worst
    return out


def driving_direction_compliance(coords: np.ndarray, areas: EgoAreas, exclude_intersections: bool) -> np.ndarray:
    """DDC in {0, 0.5, 1}: the largest distance driven against traffic within any 1 s window."""
    mask = areas.oncoming & ~areas.center_in_intersection if exclude_intersections else areas.oncoming
    worst = _worst_window_distance(np.ascontiguousarray(coords[:, :, 4]), np.ascontiguousarray(mask), DDC_HORIZON)
    return np.where(worst < DDC_COMPLIANCE_M, 1.0, np.where(worst < DDC_VIOLATION_M, 0.5, 0.0))


def raw_progress(coords: np.ndarray, centerline: shapely.LineString) -> np.ndarray:
    """Metres the box centre advanced along the centerline between t = 0 and the horizon end (>= 0)."""
    start, end = shapely.line_locate_point(centerline, shapely.points(coords[:, [0, -1], 4])).T
    return np.clip(end - start, 0.0, None)


def ego_progress_v11(raw: np.ndarray, multiplier: np.ndarray, reference_masked: np.ndarray) -> np.ndarray:
    """v1.1 EP of each proposal scored jointly with the reference (whose masked progress is given)."""
    masked = raw * multiplier
    best = np.maximum(masked, reference_masked)
    with np.errstate(invalid="ignore", divide="ignore"):
        normalised = masked / best
    return np.where(best > PROGRESS_DISTANCE_THRESHOLD, normalised, np.where(multiplier == 0.0, 0.0, 1.0))


def ego_progress_v2(raw: np.ndarray, multiplier: np.ndarray, reference_masked: np.ndarray) -> np.ndarray:
    """v2.1+ EP: unmasked progress over the best masked one, clipped to [0, 1]; all 1 below the threshold."""
    best = np.maximum(raw * multiplier, reference_masked)
    with np.errstate(invalid="ignore", divide="ignore"):
        normalised = np.clip(raw / best, 0.0, 1.0)
    return np.where(best > PROGRESS_DISTANCE_THRESHOLD, normalised, 1.0)
