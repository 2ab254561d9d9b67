"""PDM-Closed (Dauner et al. 2023) as NAVSIM's metric cache runs it, producing the reference trajectory.

Given the route centerline (in `PDMWorld`), it unrolls 3 lateral paths (centerline, -1 m, +1 m) x 5 IDM target
speeds against a constant-velocity forecast of the t = 0 objects (+ red lights on the route), simulates the 15
proposals with the LQR tracker, scores them with the PDM scorer of the metric version and extends the winner's
UNSIMULATED IDM path to 5 s (pdm_score.md §2.3). NAVSIM's quirks are kept: the leading agent is refreshed only at
even steps (so the first step brakes at -3 m/s^2 against an all-zero "leader"), the leader array is shared by the
five proposals of a path within a step, and the t = 0 pose is the path point nearest the rear axle.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from numba import njit
from shapely.ops import substring as shapely_substring

from navsim_io.geometry import box_corners, wrap_angle
from navsim_io.pdm import ego, idm, metrics, metrics_v2
from navsim_io.pdm.comfort import is_comfortable
from navsim_io.pdm.observation import Observation
from navsim_io.pdm.scorer import multiplier, scene_context, weighted_score
from navsim_io.pdm.simulation import simulate
from navsim_io.pdm.world import AGENT_TYPES, PDMWorld, STATE_VX

NUM_PROPOSAL_STEPS = 40
NUM_TRAJECTORY_STEPS = 50
STEP_S = 0.1
LATERAL_OFFSETS = (-1.0, 1.0)
MAP_RADIUS = 100.0
OBSERVATION_SAMPLE_RES = 2
MAX_DYNAMIC_OBJECTS = {"vehicle": 50, "pedestrian": 25, "bicycle": 10}
MAX_STATIC_OBJECTS = 50
LEADING_AGENT_UPDATE_RATE = 2
RED_LIGHT = "red_light"


@njit(cache=True)
def _interpolate_poses(distances, path_index, progress, poses, out) -> None:
    """out[i] = (x, y, unwrapped heading) of path path_index[i] at arc length distances[i] clipped to
    [1e-5, length]: NumPy's `np.interp` per column, the same operations (and so the same bits), without its
    per-call overhead (PDM-Closed interpolates every proposal at every one of its 50 steps)."""
    for i in range(distances.shape[0]):
        xp, fp = progress[path_index[i]], poses[path_index[i]]
        n = xp.shape[0]
        x = min(max(distances[i], 1e-5), xp[n - 1])
        lo, hi = 0, n  # j = the last index with xp[j] <= x (searchsorted right - 1)
        while lo < hi:
            mid = (lo + hi) // 2
            if xp[mid] <= x:
                lo = mid + 1
            else:
                hi = mid
        j = lo - 1
        for c in range(3):
            if j < 0:
                out[i, c] = fp[0, c]
            elif j >= n - 1 or xp[j] == x:
                out[i, c] = fp[j, c]
            else:
                slope = (fp[j + 1, c] - fp[j, c]) / (xp[j + 1] - xp[j])
                value = slope * (x - xp[j]) + fp[j, c]
                if math.isnan(value):
                    value = slope * (x - xp[j + 1]) + fp[j + 1, c]
                    if math.isnan(value) and fp[j, c] == fp[j + 1, c]:
                        value = fp[j, c]
                out[i, c] = value


class Path:
    """NAVSIM's PDMPath: poses with cumulative arc length, unwrapped heading and a shapely LineString."""

    def __init__(self, poses: np.ndarray):
        self.poses = np.array(poses, dtype=np.float64)
        self.poses[:, 2] = np.unwrap(self.poses[:, 2])
        steps = np.linalg.norm(np.diff(self.poses[:, :2], axis=0), axis=-1)
        self.progress = np.cumsum(np.concatenate([[0.0], steps]))
        self.length = float(self.progress[-1])
        self.linestring = shapely.linestrings(self.poses[:, :2])

    def interpolate(self, distances) -> np.ndarray:
        d = np.asarray(distances, dtype=np.float64)
        return interpolate_on_paths(d.ravel(), np.zeros(d.size, dtype=np.int64), self.progress[None],
                                    self.poses[None]).reshape(d.shape + (3,))

    def project(self, points_xy: np.ndarray) -> np.ndarray:
        return shapely.line_locate_point(self.linestring, shapely.points(points_xy))

    def substring(self, start: float, end: float):
        start, end = np.clip(start, 0.0, self.length), np.clip(end, 0.0, self.length)
        inside = (start <= self.progress) & (self.progress <= end)
        if inside.sum() > 1:
            return shapely.linestrings(self.poses[inside, :2])
        return shapely_substring(self.linestring, start, end)


def interpolate_on_paths(distances: np.ndarray, path_index: np.ndarray, progress: np.ndarray,
                         poses: np.ndarray) -> np.ndarray:
    """(n,) arc lengths on paths path_index of (n_paths, M) progress / (n_paths, M, 3) poses -> (n, 3) poses with
    the heading wrapped to [-pi, pi]."""
    out = np.empty((len(distances), 3))
    _interpolate_poses(np.ascontiguousarray(distances, dtype=np.float64), path_index, progress, poses, out)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def parallel_path(poses: np.ndarray, offset: float) -> np.ndarray:
    """Offset each pose along its left normal (heading + pi/2); positive = left."""
    theta = poses[:, 2] + np.pi / 2.0
    return np.stack([poses[:, 0] + np.cos(theta) * offset, poses[:, 1] + np.sin(theta) * offset, poses[:, 2]], -1)


class PlannerObservation:
    """Constant-velocity forecast of the t = 0 objects at 0.2 s (26 maps; step k reads map k // 2) + red lights."""

    def __init__(self, world: PDMWorld, drivable_map):
        ego_state = world.ego_state
        ego_center = ego.footprint_coords(ego_state[None])[0, ego.CENTER]
        agents = world.agents
        frame0 = np.flatnonzero(agents.present[0]) if agents.num_tracks else np.zeros(0, int)
        candidates = []
        for n in frame0:
            kind = agents.types[n]
            if kind == "ego" or np.hypot(*(agents.boxes[0, n, :2] - ego_center)) > MAP_RADIUS:
                continue
            candidates.append(n)
        static = [n for n in candidates if agents.types[n] not in AGENT_TYPES]
        dynamic = {k: [n for n in candidates if agents.types[n] == k] for k in MAX_DYNAMIC_OBJECTS}

        def nearest(ids, cap):
            dist = [np.hypot(*(agents.boxes[0, n, :2] - ego_center)) for n in ids]
            return [ids[i] for i in np.argsort(dist, kind="stable")][:cap]

        order = nearest(static, MAX_STATIC_OBJECTS)
        for kind, cap in MAX_DYNAMIC_OBJECTS.items():
            order += nearest(dynamic[kind], cap)
        order = np.array(order, dtype=np.int64)
        self.tokens = [agents.tokens[n] for n in order]
        self.types = [agents.types[n] for n in order]
        boxes0 = agents.boxes[0, order][:, [0, 1, 2, 3, 4]] if len(order) else np.zeros((0, 5))
        velocity = agents.velocities[0, order] if len(order) else np.zeros((0, 2))
        is_agent = np.array([agents.types[n] in AGENT_TYPES for n in order], dtype=bool)
        speed = np.hypot(velocity[:, 0], velocity[:, 1])
        forward = np.abs(wrap_angle(boxes0[:, 2] - np.arctan2(velocity[:, 1], velocity[:, 0]))) < np.pi / 2
        track_heading = np.where(forward, boxes0[:, 2], wrap_angle(boxes0[:, 2] + np.pi))
        dxy = np.where(is_agent[:, None], np.stack([np.cos(track_heading), np.sin(track_heading)], -1)
                       * speed[:, None], 0.0)
        num_maps = NUM_TRAJECTORY_STEPS // OBSERVATION_SAMPLE_RES + 1
        map_times = np.arange(num_maps) * OBSERVATION_SAMPLE_RES * STEP_S
        self.map_boxes = np.repeat(boxes0[None], num_maps, axis=0)
        self.map_boxes[..., :2] += map_times[:, None, None] * dxy[None]
        self.map_corners = box_corners(*(self.map_boxes[..., i] for i in range(5)))
        self.unique_speed = speed
        self.unique_heading = boxes0[:, 2]
        self.is_agent = is_agent

        self.red_tokens, self.red_polygons = [], []
        for light in (world.red_light_ids[0] if world.red_light_ids else []):
            if light in drivable_map.index:
                self.red_tokens.append(f"{RED_LIGHT}_{light}")
                self.red_polygons.append(drivable_map.polygon(light))

        footprint = shapely.Polygon(ego.footprint_coords(ego_state[None])[0, :4])
        # Every object polygon of every forecast map (objects then red lights), built in one call.
        objects = shapely.polygons(self.map_corners) if len(order) else np.zeros((num_maps, 0), dtype=object)
        lights = np.empty((num_maps, len(self.red_polygons)), dtype=object)
        for i, polygon in enumerate(self.red_polygons):
            lights[:, i] = polygon
        self.map_polygons = np.concatenate([objects, lights], axis=1)
        self.collided = np.asarray(shapely.intersects(objects[0], footprint), dtype=bool)
        self.red_collided = np.array([footprint.within(p) for p in self.red_polygons], dtype=bool)

    def step_map(self, time_idx: int) -> int:
        return time_idx // OBSERVATION_SAMPLE_RES

    def polygons(self, map_idx: int) -> np.ndarray:
        """Shapely polygons of objects then red lights at one forecast map."""
        return self.map_polygons[map_idx]

    def scoring_observation(self) -> Observation:
        """The forecast as a per-10 Hz-step `Observation` (52 steps) for the PDM scorer's NC and TTC."""
        steps = np.arange(NUM_TRAJECTORY_STEPS + OBSERVATION_SAMPLE_RES) // OBSERVATION_SAMPLE_RES
        n = len(self.tokens)
        return Observation(list(self.tokens), list(self.types),
                           np.ones((len(steps), n), dtype=bool), self.map_boxes[steps], self.map_corners[steps],
                           self.is_agent, self.unique_speed)


class ProposalGenerator:
    """Unrolls IDM along each lateral path (NAVSIM's PDMGenerator)."""

    def __init__(self, world: PDMWorld, paths: list[Path], observation: PlannerObservation):
        self.world, self.paths, self.obs = world, paths, observation
        self.targets = idm.target_velocities(world.speed_limit_mps)
        num = len(paths) * len(self.targets)
        self.path_of = np.repeat(np.arange(len(paths)), len(self.targets))
        self.policy_of = np.tile(np.arange(len(self.targets)), len(paths))
        self.target_of = self.targets[self.policy_of]
        self.states = np.zeros((num, NUM_TRAJECTORY_STEPS + 1, 3))
        self.progress = np.zeros((num, NUM_TRAJECTORY_STEPS + 1))
        self.velocity = np.zeros((num, NUM_TRAJECTORY_STEPS + 1))
        self.leading = np.zeros((num, NUM_TRAJECTORY_STEPS + 1, 3))  # progress, velocity, rear length
        self.corridors: dict = {}  # path -> corridor polygon; ("objects" | "blocks", ...) -> per-map caches
        self.ignored = np.concatenate([observation.collided, np.zeros(len(observation.red_tokens), bool)])
        # The lateral paths are offsets of one centerline: same number of poses, so they stack into tables.
        self.progress_table = np.stack([p.progress for p in paths])
        self.pose_table = np.stack([p.poses for p in paths])

    def generate(self) -> np.ndarray:
        """Unroll all proposals over the proposal horizon (the paths are independent, so they share each step)."""
        batches = [np.flatnonzero(self.path_of == path_idx) for path_idx in range(len(self.paths))]
        for batch in batches:
            self._initialize(batch)
        for time_idx in range(1, NUM_PROPOSAL_STEPS + 1):
            self._step(batches, slice(None), time_idx)
        return self.states[:, : NUM_PROPOSAL_STEPS + 1]

    def extend(self, proposal: int) -> np.ndarray:
        """Continue the chosen proposal's unroll alone to the trajectory horizon (5 s)."""
        batch = np.array([proposal])
        for time_idx in range(NUM_PROPOSAL_STEPS + 1, NUM_TRAJECTORY_STEPS + 1):
            self._step([batch], slice(proposal, proposal + 1), time_idx)
        return self.states[proposal]

    def _initialize(self, batch: np.ndarray) -> None:
        path = self.paths[self.path_of[batch[0]]]
        progress = float(path.project(self.world.ego_state[None, :2])[0])
        self.progress[batch, 0] = progress
        self.velocity[batch, 0] = self.world.ego_state[STATE_VX]
        self.states[batch, 0] = path.interpolate([progress])[0]

    def _step(self, batches: list[np.ndarray], proposals: slice, time_idx: int) -> None:
        """One IDM step of the proposals (a slice: basic indexing, no copies) of `batches` (one per path)."""
        if time_idx % LEADING_AGENT_UPDATE_RATE != 0:  # the leading agent is refreshed at even steps only
            self.leading[proposals, time_idx] = self.leading[proposals, time_idx - 1]
        else:
            self._update_leading(batches, time_idx)
        lead = self.leading[proposals, time_idx]
        self.progress[proposals, time_idx], self.velocity[proposals, time_idx] = idm.idm_step(
            self.progress[proposals, time_idx - 1], self.velocity[proposals, time_idx - 1], lead[:, 0], lead[:, 1],
            lead[:, 2], self.target_of[proposals], STEP_S)
        self.states[proposals, time_idx] = interpolate_on_paths(
            self.progress[proposals, time_idx], self.path_of[proposals], self.progress_table, self.pose_table)

    def _corridor_objects(self, path_idx: int, first: int):
        """For every forecast map: the (not ignored) objects intersecting the path's corridor and the arc lengths
        of their centroids along the path, as per-map arrays; computed for all maps at once, cached per path."""
        key = ("objects", path_idx)
        if key not in self.corridors:
            corridor = self._corridor(path_idx, first)
            maps = self.obs.map_polygons
            shapely.prepare(corridor)
            inside = shapely.intersects(maps, corridor) & ~self.ignored[None] if maps.size else \
                np.zeros(maps.shape, dtype=bool)
            map_idx, hits = np.nonzero(inside)  # row-major: per map, ascending object index
            progress = np.zeros(len(hits))
            if len(hits):  # a static object has the same centroid on every map: project each point once
                points, inverse = np.unique(shapely.get_coordinates(shapely.centroid(maps[inside])), axis=0,
                                            return_inverse=True)
                progress = self.paths[path_idx].project(points)[inverse.ravel()]
            bounds = np.searchsorted(map_idx, np.arange(maps.shape[0] + 1)).tolist()
            self.corridors[key] = ([hits[a:b] for a, b in zip(bounds, bounds[1:])],
                                   [progress[a:b] for a, b in zip(bounds, bounds[1:])])
        return self.corridors[key]

    def _corridor(self, path_idx: int, first: int):
        if path_idx not in self.corridors:
            start = self.progress[first, 0]
            end = start + abs(self.targets.max()) * NUM_TRAJECTORY_STEPS * STEP_S
            ahead = self.paths[path_idx].substring(start, end)
            self.corridors[path_idx] = shapely.buffer(ahead, ego.WIDTH / 2.0, cap_style="square")
        return self.corridors[path_idx]

    def _leading_candidates(self, batches: list[np.ndarray], map_idx: int):
        """Per forecast map: the paths with nothing in their corridor (batch, path length), and for the others
        their proposals, corridor objects (with arc lengths) and the mask of which object is on whose path."""
        idle, active = [], []
        for batch in batches:
            path_idx = self.path_of[batch[0]]
            hits_by_map, progress_by_map = self._corridor_objects(path_idx, batch[0])
            if len(hits_by_map[map_idx]):
                active.append((batch, hits_by_map[map_idx], progress_by_map[map_idx]))
            else:
                idle.append((batch, self.paths[path_idx].length))
        if not active:
            return idle, active, None, None, None, None
        rows = np.concatenate([batch for batch, _, _ in active])
        hits = np.concatenate([h for _, h, _ in active])
        hit_progress = np.concatenate([p for _, _, p in active])
        row_block = np.repeat(np.arange(len(active)), [len(batch) for batch, _, _ in active])
        hit_block = np.repeat(np.arange(len(active)), [len(h) for _, h, _ in active])
        return idle, active, rows, hits, hit_progress, row_block[:, None] == hit_block[None, :]

    def _update_leading(self, batches: list[np.ndarray], time_idx: int) -> None:
        """The leading object of every proposal (arc length, speed along the ego heading, rear length).

        The proposals of all paths are handled in one pass: a proposal considers the objects in its own path's
        corridor (a block-diagonal mask), and the footprint-object distances are computed only for the pairs
        with the object ahead; NAVSIM's per-path results, from fewer numpy and GEOS calls.
        """
        map_idx = self.obs.step_map(time_idx)
        key = ("blocks", map_idx, len(batches[0]), int(batches[0][0]))
        if key not in self.corridors:
            self.corridors[key] = self._leading_candidates(batches, map_idx)
        idle, active, rows, hits, hit_progress, same_path = self.corridors[key]
        for batch, length in idle:  # nothing in the corridor: every proposal follows the path end
            self.leading[batch, time_idx] = (length, 0.0, ego.LENGTH / 2.0)
        if not active:
            return
        current = self.progress[rows, time_idx - 1]
        ahead = same_path & (hit_progress[None, :] > current[:, None])
        any_ahead = ahead.any(axis=1)
        lead_distance = np.zeros(len(rows))
        lead_speed = np.zeros(len(rows))  # the object's speed along the ego heading (0 if static)
        sets_speed = np.zeros(len(rows), dtype=bool)  # a red light leaves the shared speed as it was
        if any_ahead.any():
            r, c = np.nonzero(ahead)
            footprints = shapely.polygons(ego.footprint_coords(self.states[rows, time_idx - 1])[:, :4])
            distances = np.full(ahead.shape, np.inf)
            distances[r, c] = shapely.distance(footprints[r], self.obs.polygons(map_idx)[hits[c]])
            best = np.argmin(distances, axis=1)  # first nearest, as np.argmin in NAVSIM
            lead_distance = current + distances[np.arange(len(rows)), best]
            obj = hits[best]
            sets_speed = any_ahead & (obj < len(self.obs.tokens))
            moving = sets_speed.copy()
            moving[sets_speed] = self.obs.is_agent[obj[sets_speed]]
            ego_heading = self.states[rows[moving], time_idx - 1, 2]
            relative = wrap_angle(self.obs.unique_heading[obj[moving]] - ego_heading)
            lead_speed[moving] = self.obs.unique_speed[obj[moving]] * np.cos(relative)
        any_ahead, sets_speed = any_ahead.tolist(), sets_speed.tolist()
        lead_distance, lead_speed = lead_distance.tolist(), lead_speed.tolist()
        out, i = [], 0
        for batch, _, _ in active:
            leading = [0.0, 0.0, 0.0]  # shared by the proposals of this path within this step, as in NAVSIM
            length = self.paths[self.path_of[batch[0]]].length
            for _ in range(len(batch)):
                if any_ahead[i]:
                    leading[0] = lead_distance[i]
                    if sets_speed[i]:
                        leading[1] = lead_speed[i]
                else:
                    leading[0] = length
                    leading[2] = ego.LENGTH / 2.0
                out.append(list(leading))
                i += 1
        self.leading[rows, time_idx] = out


def score_internal(world: PDMWorld, states: np.ndarray, obs: PlannerObservation, drivable_map, centerline,
                   metric: str) -> np.ndarray:
    """PDM-Closed's own scoring of its proposals (default PDMScorer of the metric version, EP over all of them)."""
    coords = ego.footprint_coords(states)
    areas = metrics.ego_areas(states, coords, drivable_map, world.route_lane_ids)
    scoring_obs = obs.scoring_observation()
    nc, _ = metrics.no_at_fault_collisions(states, coords, scoring_obs, areas, obs.collided)
    dac = metrics.drivable_area_compliance(areas)
    v2 = metric == "v2"
    ttc, _ = metrics.time_to_collision(states, coords, scoring_obs, areas,
                                       metrics.ttc_start_steps(metric, states.shape[1]), obs.collided)
    raw = metrics.raw_progress(coords, centerline)
    sub = {"no_at_fault_collisions": nc, "drivable_area_compliance": dac, "time_to_collision_within_bound": ttc}
    if v2:
        red = [(p, np.ones(states.shape[1], bool)) for p in obs.red_polygons]
        sub["driving_direction_compliance"] = metrics.driving_direction_compliance(coords, areas, True)
        sub["traffic_light_compliance"] = metrics_v2.traffic_light_compliance(coords, red)
        sub["lane_keeping"] = metrics_v2.lane_keeping(coords, areas, centerline)
        sub["history_comfort"] = np.ones(len(states))
    else:
        sub["comfort"] = is_comfortable(states, "v1.1")
    prod = multiplier(sub, metric)
    ego_progress = metrics.ego_progress_v2 if v2 else metrics.ego_progress_v11
    sub["ego_progress"] = ego_progress(raw, prod, np.max(raw * prod))
    return weighted_score(sub, metric)


def plan(world: PDMWorld, metric: str = "v1.1") -> tuple[np.ndarray, np.ndarray]:
    """PDM-Closed's 5 s trajectory: ((51, 3) global rear-axle poses at 0.1 s from t = 0, (51,) times)."""
    ctx = scene_context(world, metric)
    paths = [Path(world.centerline)] + [Path(parallel_path(world.centerline, o)) for o in LATERAL_OFFSETS]
    obs = PlannerObservation(world, ctx.drivable_map)
    generator = ProposalGenerator(world, paths, obs)
    proposals = generator.generate()
    states = simulate(proposals, world.ego_state)
    scores = score_internal(world, states, obs, ctx.drivable_map, ctx.centerline, metric)
    best = int(np.argmax(scores))
    poses = generator.extend(best)
    return poses, np.arange(NUM_TRAJECTORY_STEPS + 1) * STEP_S
