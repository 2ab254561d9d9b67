"""PDM-Closed (Dauner et al. 2023) as NAVSIM's metric cache runs it, producing the reference trajectory.

Given the route centerline (in `PDMWorld`), it unrolls 3 lateral paths (centerline, -1 m, +1 m) x 5 IDM target
speeds against a constant-velocity forecast of the t = 0 objects (+ red lights on the route), simulates the 15
proposals with the LQR tracker, scores them with the PDM scorer of the metric version and extends the winner's
UNSIMULATED IDM path to 5 s (pdm_score.md §2.3). NAVSIM's quirks are kept: the leading agent is refreshed only at
even steps (so the first step brakes at -3 m/s^2 against an all-zero "leader"), the leader array is shared by the
five proposals of a path within a step, and the t = 0 pose is the path point nearest the rear axle.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.ops import substring as shapely_substring

from navsim_io.geometry import box_corners, wrap_angle
from navsim_io.pdm import ego, idm, metrics, metrics_v2
from navsim_io.pdm.comfort import is_comfortable
from navsim_io.pdm.observation import Observation
from navsim_io.pdm.scorer import scene_context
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
        d = np.clip(np.asarray(distances, dtype=np.float64), 1e-5, self.length)
        out = np.stack([np.interp(d, self.progress, self.poses[:, i]) for i in range(3)], axis=-1)
        out[..., 2] = wrap_angle(out[..., 2])
        return out

    def project(self, points_xy: np.ndarray) -> np.ndarray:
        return shapely.line_locate_point(self.linestring, shapely.points(points_xy))

    def substring(self, start: float, end: float):
        start, end = np.clip(start, 0.0, self.length), np.clip(end, 0.0, self.length)
        inside = (start <= self.progress) & (self.progress <= end)
        if inside.sum() > 1:
            return shapely.linestrings(self.poses[inside, :2])
        return shapely_substring(self.linestring, start, end)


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
        map0 = shapely.polygons(self.map_corners[0]) if len(order) else np.zeros(0, dtype=object)
        self.collided = np.asarray(shapely.intersects(map0, footprint), dtype=bool)
        self.red_collided = np.array([footprint.within(p) for p in self.red_polygons], dtype=bool)
        self._polygons = {}

    def step_map(self, time_idx: int) -> int:
        return time_idx // OBSERVATION_SAMPLE_RES

    def polygons(self, map_idx: int) -> np.ndarray:
        """Shapely polygons of objects then red lights at one forecast map."""
        if map_idx not in self._polygons:
            objects = shapely.polygons(self.map_corners[map_idx]) if len(self.tokens) else np.zeros(0, object)
            self._polygons[map_idx] = np.concatenate([objects, np.array(self.red_polygons, dtype=object)])
        return self._polygons[map_idx]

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
        self.states = np.zeros((num, NUM_TRAJECTORY_STEPS + 1, 3))
        self.progress = np.zeros((num, NUM_TRAJECTORY_STEPS + 1))
        self.velocity = np.zeros((num, NUM_TRAJECTORY_STEPS + 1))
        self.leading = np.zeros((num, NUM_TRAJECTORY_STEPS + 1, 3))  # progress, velocity, rear length
        self.corridors: dict[int, object] = {}
        self.ignored = np.concatenate([observation.collided, np.zeros(len(observation.red_tokens), bool)])

    def generate(self) -> np.ndarray:
        """Unroll all proposals over the proposal horizon (the paths are independent, so they share each step)."""
        batches = [np.flatnonzero(self.path_of == path_idx) for path_idx in range(len(self.paths))]
        for batch in batches:
            self._initialize(batch)
        everything = np.arange(len(self.path_of))
        for time_idx in range(1, NUM_PROPOSAL_STEPS + 1):
            self._step(batches, everything, time_idx)
        return self.states[:, : NUM_PROPOSAL_STEPS + 1]

    def extend(self, proposal: int) -> np.ndarray:
        """Continue the chosen proposal's unroll alone to the trajectory horizon (5 s)."""
        batch = np.array([proposal])
        for time_idx in range(NUM_PROPOSAL_STEPS + 1, NUM_TRAJECTORY_STEPS + 1):
            self._step([batch], batch, time_idx)
        return self.states[proposal]

    def _initialize(self, batch: np.ndarray) -> None:
        path = self.paths[self.path_of[batch[0]]]
        progress = float(path.project(self.world.ego_state[None, :2])[0])
        self.progress[batch, 0] = progress
        self.velocity[batch, 0] = self.world.ego_state[STATE_VX]
        self.states[batch, 0] = path.interpolate([progress])[0]

    def _step(self, batches: list[np.ndarray], proposals: np.ndarray, time_idx: int) -> None:
        for batch in batches:
            self._update_leading(batch, time_idx)
        lead = self.leading[proposals, time_idx]
        self.progress[proposals, time_idx], self.velocity[proposals, time_idx] = idm.idm_step(
            self.progress[proposals, time_idx - 1], self.velocity[proposals, time_idx - 1], lead[:, 0], lead[:, 1],
            lead[:, 2], self.targets[self.policy_of[proposals]], STEP_S)
        for batch in batches:
            path = self.paths[self.path_of[batch[0]]]
            self.states[batch, time_idx] = path.interpolate(self.progress[batch, time_idx])

    def _corridor_objects(self, path_idx: int, first: int):
        """For every forecast map: which (not ignored) objects intersect the path's corridor, and the arc length of
        every object's centroid along the path; computed for all maps at once and cached per path."""
        key = ("objects", path_idx)
        if key not in self.corridors:
            corridor = self._corridor(path_idx, first)
            maps = np.stack([self.obs.polygons(m) for m in range(self.obs.map_corners.shape[0])]) \
                if len(self.ignored) else np.zeros((self.obs.map_corners.shape[0], 0), dtype=object)
            inside = shapely.intersects(maps, corridor) & ~self.ignored[None] if maps.size else \
                np.zeros(maps.shape, dtype=bool)
            progress = np.zeros(maps.shape)
            if inside.any():
                progress[inside] = self.paths[path_idx].project(
                    shapely.get_coordinates(shapely.centroid(maps[inside])))
            self.corridors[key] = (inside, progress)
        return self.corridors[key]

    def _corridor(self, path_idx: int, first: int):
        if path_idx not in self.corridors:
            start = self.progress[first, 0]
            end = start + abs(self.targets.max()) * NUM_TRAJECTORY_STEPS * STEP_S
            ahead = self.paths[path_idx].substring(start, end)
            self.corridors[path_idx] = shapely.buffer(ahead, ego.WIDTH / 2.0, cap_style="square")
        return self.corridors[path_idx]

    def _update_leading(self, batch: np.ndarray, time_idx: int) -> None:
        if time_idx % LEADING_AGENT_UPDATE_RATE != 0:
            self.leading[batch, time_idx] = self.leading[batch, time_idx - 1]
            return
        path_idx = self.path_of[batch[0]]
        path = self.paths[path_idx]
        map_idx = self.obs.step_map(time_idx)
        polygons = self.obs.polygons(map_idx)
        in_corridor, progress = self._corridor_objects(path_idx, batch[0])
        hits = np.flatnonzero(in_corridor[map_idx])
        object_progress = progress[map_idx, hits]
        num_objects = len(self.obs.tokens)
        current = self.progress[batch, time_idx - 1]
        ahead = object_progress[None, :] > current[:, None]  # (proposals, hits)
        if ahead.any():
            poses = self.states[batch, time_idx - 1]
            footprints = shapely.polygons(ego.footprint_coords(poses)[:, :4])
            distances = shapely.distance(footprints[:, None], polygons[hits][None, :])
        if ahead.any():
            any_ahead = ahead.any(axis=1).tolist()
            best = np.argmin(np.where(ahead, distances, np.inf), axis=1)  # first nearest, as np.argmin in NAVSIM
            best_distance = distances[np.arange(len(batch)), best].tolist()
            best, current = best.tolist(), current.tolist()
        else:
            any_ahead = [False] * len(batch)
        leading = np.zeros(3)  # shared by the proposals of this path within this step, as in NAVSIM
        for i, proposal in enumerate(batch):
            if any_ahead[i]:
                leading[0] = current[i] + best_distance[i]
                if hits[best[i]] < num_objects:  # not a red light: the object's speed along the ego heading
                    leading[1] = self._projected_velocity(hits[best[i]], self.states[proposal, time_idx - 1, 2])
            else:
                leading[0] = path.length
                leading[2] = ego.LENGTH / 2.0
            self.leading[proposal, time_idx] = leading

    def _projected_velocity(self, index: int, ego_heading: float) -> float:
        if not self.obs.is_agent[index]:
            return 0.0
        relative = wrap_angle(self.obs.unique_heading[index] - ego_heading)
        return float(self.obs.unique_speed[index] * np.cos(relative))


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
    if not v2:
        prod = nc * dac
        ep = metrics.ego_progress_v11(raw, prod, np.max(raw * prod))
        comfort = is_comfortable(states, "v1.1")
        return prod * (5 * ep + 5 * ttc + 2 * comfort) / 12
    ddc = metrics.driving_direction_compliance(coords, areas, True)
    red = [(p, np.ones(states.shape[1], bool)) for p in obs.red_polygons]
    tlc = metrics_v2.traffic_light_compliance(coords, red)
    lk = metrics_v2.lane_keeping(coords, areas, centerline)
    prod = nc * dac * ddc * tlc
    ep = metrics.ego_progress_v2(raw, prod, np.max(raw * prod))
    return prod * (5 * ep + 5 * ttc + 2 * lk + 2 * 1.0) / 14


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
