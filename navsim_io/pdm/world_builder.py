"""Scene + map -> PDMWorld: what the metric cache holds for one scene (NAVSIM's `MetricCacheProcessor`).

The ego state and the ground-truth boxes of frames current .. current+10 at their nominal 2 Hz times (the scorer
derives the 10 Hz occupancy of each metric version from them), PDM-Closed's drivable-area map (roadblocks, their
lanes, roadblock connectors' lane connectors, intersections, carparks within the 200 m square around the ego
centre), the route as PDM-Closed corrects it (`navsim_io.pdm.route`), the centerline found by Dijkstra over the
corrected route's lanes, the starting lane's speed limit, the red on-route lane connectors per frame, the logged
ego history and future (v2), and PDM-Closed's 5 s reference trajectory (docs/pdm_score.md).
"""

from __future__ import annotations

import numpy as np

from navsim_io.geometry import relative_to_absolute_points, rotate_vectors, wrap_angle
from navsim_io.maps.layers import SemanticMapLayer
from navsim_io.pdm.route import correct_route, dijkstra_centerline, load_route_blocks, starting_lane
from navsim_io.pdm.world import AGENT_TYPES, OBJECT_TYPES, STATE_SIZE, AgentTracks, MapPolygon, PDMWorld
from navsim_io.scene import Scene
from navsim_io.vehicle import REAR_AXLE_TO_CENTER

MAP_RADIUS_M = 100.0  # PDMDrivableMap.from_simulation: a 200 m square around the ego centre
OBSERVATION_FRAMES = 11  # 2 Hz frames current .. current + 10 (5 s, the v1.1 horizon; v2 uses the first 9)
HUMAN_POSES = 8  # v2 human filter: the logged 4 s future at 0.5 s
L = SemanticMapLayer



def ego_state_vector(ego_status) -> np.ndarray:
    """NAVSIM's 11-entry state at a frame: global rear-axle pose, body-frame velocity and acceleration, rest 0."""
    state = np.zeros(STATE_SIZE)
    state[0:3] = np.asarray(ego_status.ego_pose, dtype=np.float64)
    state[3:5] = np.asarray(ego_status.ego_velocity, dtype=np.float64)
    state[5:7] = np.asarray(ego_status.ego_acceleration, dtype=np.float64)
    return state


def agent_tracks(scene: Scene, num_frames: int = OBSERVATION_FRAMES) -> AgentTracks:
    """GT boxes of frames current .. current + num_frames - 1 (as many as the scene has) in the global frame."""
    start = scene.scene_metadata.num_history_frames - 1
    frames = scene.frames[start: start + num_frames]
    token_index: dict[str, int] = {}
    types: list[str] = []
    per_frame = []
    for frame in frames:
        anns = frame.annotations
        if anns is None:
            raise ValueError(f"token {frame.token}: frame has no annotations ('anns'); it cannot be scored")
        for name, track in zip(anns.names, anns.track_tokens):
            if str(name) not in OBJECT_TYPES:
                raise ValueError(f"token {frame.token}: annotation of track {track} has unknown category "
                                 f"{name!r} (field anns.gt_names; expected one of {OBJECT_TYPES})")
            if track not in token_index:
                token_index[track] = len(token_index)
                types.append(str(name))
        per_frame.append(anns)
    k, n = len(frames), len(token_index)
    boxes, velocities, present = np.zeros((k, n, 6)), np.zeros((k, n, 2)), np.zeros((k, n), dtype=bool)
    for i, (frame, anns) in enumerate(zip(frames, per_frame)):
        if not len(anns.track_tokens):
            continue
        pose = np.asarray(frame.ego_status.ego_pose, dtype=np.float64)
        cols = np.array([token_index[t] for t in anns.track_tokens])
        local = np.asarray(anns.boxes, dtype=np.float64)
        boxes[i, cols, 0:2] = relative_to_absolute_points(pose, local[:, 0:2])
        boxes[i, cols, 2] = wrap_angle(local[:, 6] + pose[2])
        boxes[i, cols, 3:6] = local[:, 3:6]
        moving = np.array([types[c] in AGENT_TYPES for c in cols])  # static objects carry no velocity
        vel = rotate_vectors(np.asarray(anns.velocity_3d, dtype=np.float64)[:, 0:2], pose[2])
        velocities[i, cols] = np.where(moving[:, None], vel, 0.0)
        present[i, cols] = True
    return AgentTracks(list(token_index), types, boxes, velocities, present)


def map_polygons(map_api, ego_state: np.ndarray, radius: float = MAP_RADIUS_M) -> list[MapPolygon]:
    """PDM-Closed's drivable-area map around the ego box centre, as MapPolygons."""
    centre = ego_state[:2] + REAR_AXLE_TO_CENTER * np.array([np.cos(ego_state[2]), np.sin(ego_state[2])])
    return [MapPolygon(entry.id, entry.layer.name.lower(), entry.polygon)
            for entry in map_api.get_drivable_area_map(centre, radius)]


def red_light_ids(scene: Scene, route_lane_ids: set[str], num_frames: int = OBSERVATION_FRAMES) -> list[list[str]]:
    """Per 2 Hz frame from the current one, the RED lane connectors of the (uncorrected) route's lanes."""
    start = scene.scene_metadata.num_history_frames - 1
    return [[str(int(cid)) for cid, is_red in frame.traffic_lights if is_red and str(int(cid)) in route_lane_ids]
            for frame in scene.frames[start: start + num_frames]]


def build_world(scene: Scene, with_reference: bool = True, map_api=None, metric: str = "v1.1") -> PDMWorld:
    """The metric-cache entry of one scene (see the module docstring); the reference is `metric`'s PDM-Closed."""
    meta = scene.scene_metadata
    current = scene.frames[meta.num_history_frames - 1]
    token = meta.initial_token
    map_api = scene.map_api if map_api is None else map_api
    state = ego_state_vector(current.ego_status)
    given_blocks = load_route_blocks(map_api, current.roadblock_ids, token)
    if not given_blocks:
        raise ValueError(f"token {token}: current frame has no route (field roadblock_ids is empty)")
    uncorrected_lanes = {lane.id for b in given_blocks for lane in b.interior_edges}
    blocks = correct_route(map_api, state, given_blocks)
    route_lanes = [lane for b in blocks for lane in b.interior_edges]
    lane_ids = {lane.id for lane in route_lanes}
    start = starting_lane(route_lanes, state)
    if start is None:
        raise ValueError(f"token {token}: the corrected route has no lanes")
    centerline = np.concatenate([lane.baseline_path for lane in dijkstra_centerline(start, blocks, lane_ids)])
    history = scene.frames[: meta.num_history_frames - 1]
    future_available = len(scene.frames) - meta.num_history_frames
    red = red_light_ids(scene, uncorrected_lanes)
    polygons = map_polygons(map_api, state)
    # NAVSIM takes a red light's polygon from the route's lane connector wherever it is; a connector beyond the
    # 200 m square is out of reach in 5 s, but the world must still hold its polygon.
    known = {p.id for p in polygons}
    for connector_id in sorted({i for ids in red for i in ids} - known):
        polygons.append(MapPolygon(connector_id, "lane_connector",
                                   map_api.get_map_object(connector_id, L.LANE_CONNECTOR).polygon))
    world = PDMWorld(
        token=token,
        ego_state=state,
        timestamp_us=int(current.timestamp),
        agents=agent_tracks(scene),
        map_polygons=polygons,
        centerline=centerline,
        route_lane_ids=[lane.id for lane in route_lanes],
        speed_limit_mps=start.speed_limit_mps,
        red_light_ids=red,
        human_poses=scene.get_future_trajectory(HUMAN_POSES).poses if future_available >= HUMAN_POSES else None,
        human_interval_s=0.5,
        history_times_s=-0.5 * np.arange(len(history), 0, -1) if history else None,
        history_states=np.stack([ego_state_vector(f.ego_status) for f in history]) if history else None,
    )
    if with_reference:
        from navsim_io.pdm.closed_planner import plan

        poses, times = plan(world, metric)
        world.reference_poses, world.reference_times_s = np.asarray(poses), np.asarray(times)
    return world
