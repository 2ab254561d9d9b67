"""PDM-Closed (Dauner et al. 2023) as NAVSIM's metric cache runs it, producing the reference trajectory.

Given the route centerline (in `PDMWorld`), it unrolls 3 lateral paths (centerline, -1 m, +1 m) x 5 IDM target
speeds against a constant-velocity forecast of the t = 0 objects (+ red lights on the route), simulates the 15
proposals with the LQR tracker, scores them with the PDM scorer of the metric version and extends the winner's
UNSIMULATED IDM path to 5 s (docs/pdm_score.md). NAVSIM's quirks are kept: the leading agent is refreshed only at
even steps (so the first step brakes at -3 m/s^2 against an all-zero "leader"), the leader array is shared by the
five proposals of a path within a step, and the t = 0 pose is the path point nearest the rear axle. The
unroll itself is compiled (`navsim_io.pdm.idm_unroll`); the corridor search and the scoring stay here.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.ops import substring as shapely_substring

from navsim_io.geometry import box_corners, wrap_angle
from navsim_io.pdm import ego, idm, metrics, metrics_v2
from navsim_io.pdm.comfort import is_comfortable
from navsim_io.pdm.idm_unroll import interpolate_path_poses, unroll
from navsim_io.pdm.observation import Observation
from navsim_io.pdm.score_parts import multiplier, scene_context, weighted_score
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
        """Poses at arc lengths clipped to [1e-5, length], heading wrapped to [-pi, pi]."""
        d = np.ascontiguousarray(distances, dtype=np.float64)
        out = np.empty((d.size, 3))
        interpolate_path_poses(d.ravel(), np.zeros(d.size, dtype=np.int64), self.progress[None], self.poses[None], out)
        out[:, 2] = wrap_angle(out[:, 2])
        return out.reshape(d.shape + (3,))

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
        # Every object polygon of every forecast map (objects then red lights), built in one call.
        objects = shapely.polygons(self.map_corners) if len(order) else np.zeros((num_maps, 0), dtype=object)
        lights = np.empty((num_maps, len(self.red_polygons)), dtype=object)
        for i, polygon in enumerate(self.red_polygons):
            lights[:, i] = polygon
        self.map_polygons = np.concatenate([objects, lights], axis=1)
        # The same polygons as vertex tables for the compiled unroll: boxes (4 corners each), then red lights
        # (exterior rings; lane connector polygons have no holes).
        rings = [np.asarray(p.exterior.coords)[:-1] for p in self.red_polygons]
        counts = [4] * len(order) + [len(r) for r in rings]
        self.polygon_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.polygon_xy = np.empty((num_maps, int(self.polygon_ptr[-1]), 2))
        self.polygon_xy[:, : 4 * len(order)] = self.map_corners.reshape(num_maps, 4 * len(order), 2)
        for ring, start in zip(rings, self.polygon_ptr[len(order):]):
            self.polygon_xy[:, start: start + len(ring)] = ring
        self.collided = np.asarray(shapely.intersects(objects[0], footprint), dtype=bool)
        self.red_collided = np.array([footprint.within(p) for p in self.red_polygons], dtype=bool)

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
        self.corridor_table = None  # built at the first unroll, once the starting progress is known
        # NAVSIM's collided_track_ids: objects touching the ego at t = 0, and red lights whose connector already
        # holds the whole ego; the leading-object search skips both.
        self.ignored = np.concatenate([observation.collided, observation.red_collided])
        # The lateral paths are offsets of one centerline: same number of poses, so they stack into tables.
        self.progress_table = np.stack([p.progress for p in paths])
        self.pose_table = np.stack([p.poses for p in paths])

    def generate(self) -> np.ndarray:
        """Unroll all proposals over the proposal horizon (path-major rows, so each path's proposals are one
        block, as NAVSIM's per-path leader arrays need)."""
        for path_idx in range(len(self.paths)):
            self._initialize(np.flatnonzero(self.path_of == path_idx))
        self._unroll(np.arange(len(self.path_of)), 1, NUM_PROPOSAL_STEPS + 1)
        return self.states[:, : NUM_PROPOSAL_STEPS + 1]

    def extend(self, proposal: int) -> np.ndarray:
        """Continue the chosen proposal's unroll alone to the trajectory horizon (5 s)."""
        self._unroll(np.array([proposal]), NUM_PROPOSAL_STEPS + 1, NUM_TRAJECTORY_STEPS + 1)
        return self.states[proposal]

    def _initialize(self, batch: np.ndarray) -> None:
        path = self.paths[self.path_of[batch[0]]]
        progress = float(path.project(self.world.ego_state[None, :2])[0])
        self.progress[batch, 0] = progress
        self.velocity[batch, 0] = self.world.ego_state[STATE_VX]
        self.states[batch, 0] = path.interpolate([progress])[0]

    def _unroll(self, rows: np.ndarray, first_step: int, last_step: int) -> None:
        if self.corridor_table is None:
            self.corridor_table = self._corridor_table()
        obs = self.obs
        unroll(first_step, last_step, rows, self.path_of, self.target_of, self.progress, self.velocity, self.states,
               self.leading, *self.corridor_table, obs.polygon_xy, obs.polygon_ptr, len(obs.tokens),
               obs.is_agent, obs.unique_speed, obs.unique_heading, self.progress_table, self.pose_table,
               LEADING_AGENT_UPDATE_RATE, STEP_S)

    def _corridor_table(self):
        """Per path and forecast map, the (not ignored) objects intersecting the path's driving corridor and the
        arc lengths of their centroids along the path, as CSR arrays (hit_ptr[path, map] .. [path, map + 1])."""
        maps = self.obs.map_polygons
        num_maps = maps.shape[0]
        ptr = np.zeros((len(self.paths), num_maps + 1), dtype=np.int64)
        objects, progress = [], []
        offset = 0
        for path_idx, path in enumerate(self.paths):
            corridor = self._corridor(path_idx)
            shapely.prepare(corridor)
            inside = shapely.intersects(maps, corridor) & ~self.ignored[None] if maps.size else \
                np.zeros(maps.shape, dtype=bool)
            map_idx, hits = np.nonzero(inside)  # row-major: per map, ascending object index
            hit_progress = np.zeros(len(hits))
            if len(hits):  # a static object has the same centroid on every map: project each point once
                points, inverse = np.unique(shapely.get_coordinates(shapely.centroid(maps[inside])), axis=0,
                                            return_inverse=True)
                hit_progress = path.project(points)[inverse.ravel()]
            ptr[path_idx] = offset + np.searchsorted(map_idx, np.arange(num_maps + 1))
            objects.append(hits)
            progress.append(hit_progress)
            offset += len(hits)
        lengths = np.array([p.length for p in self.paths])
        return (ptr, np.concatenate(objects).astype(np.int64), np.concatenate(progress).astype(np.float64), lengths)

    def _corridor(self, path_idx: int):
        """The path from the proposals' start to start + v_target,max * 5 s, buffered by half the ego width."""
        start = self.progress[np.flatnonzero(self.path_of == path_idx)[0], 0]
        end = start + abs(self.targets.max()) * NUM_TRAJECTORY_STEPS * STEP_S
        ahead = self.paths[path_idx].substring(start, end)
        return shapely.buffer(ahead, ego.WIDTH / 2.0, cap_style="square")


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
