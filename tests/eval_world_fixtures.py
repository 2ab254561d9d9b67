"""Small hand-made PDMWorlds for the evaluator-infrastructure tests (cache, evaluation, submission).

A straight two-way road along +x: one roadblock (y in [-4, 4]) holding the ego's lane (y in [-2, 2]), so a
trajectory along y = 0 is compliant everywhere; the reference is a constant-speed drive along the centerline.
"""

from __future__ import annotations

import numpy as np
import shapely

from navsim_io.pdm.world import AgentTracks, MapPolygon, PDMWorld
from navsim_io.scene import Trajectory, TrajectorySampling

SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)


def straight_world(token: str = "a" * 16, speed: float = 5.0, x0: float = 10.0,
                   lead_vehicle_x: float | None = None) -> PDMWorld:
    ego = np.zeros(11)
    ego[0], ego[3] = x0, speed
    times = np.arange(51) * 0.1
    reference = np.stack([x0 + speed * times, np.zeros(51), np.zeros(51)], axis=1)
    centerline = np.stack([np.linspace(0.0, 300.0, 301), np.zeros(301), np.zeros(301)], axis=1)
    if lead_vehicle_x is None:
        agents = AgentTracks.empty(11)
    else:
        k = 11
        boxes = np.zeros((k, 1, 6))
        boxes[:, 0] = [lead_vehicle_x, 0.0, 0.0, 4.5, 2.0, 1.6]
        agents = AgentTracks(["parked_car"], ["vehicle"], boxes, np.zeros((k, 1, 2)), np.ones((k, 1), bool))
    return PDMWorld(
        token=token, ego_state=ego, timestamp_us=1_000_000, agents=agents,
        map_polygons=[MapPolygon("rb_0", "roadblock", shapely.box(-10, -4, 310, 4)),
                      MapPolygon("lane_0", "lane", shapely.box(-10, -2, 310, 2))],
        centerline=centerline, route_lane_ids=["lane_0"], speed_limit_mps=10.0,
        red_light_ids=[[] for _ in range(11)], reference_poses=reference, reference_times_s=times,
        human_poses=straight_poses(speed), human_interval_s=0.5,
        history_times_s=np.array([-1.5, -1.0, -0.5]),
        history_states=np.stack([np.r_[x0 - speed * t, 0, 0, speed, np.zeros(7)] for t in (1.5, 1.0, 0.5)]))


def straight_poses(speed: float, lateral: float = 0.0) -> np.ndarray:
    t = 0.5 * np.arange(1, 9)
    return np.stack([speed * t, np.full(8, lateral), np.zeros(8)], axis=1)


def straight_trajectory(speed: float, lateral: float = 0.0) -> Trajectory:
    return Trajectory(straight_poses(speed, lateral), SAMPLING)


# ---------------------------------------------------------------------------------------------------------------
# A complete NAVSIM-format dataset (maps root, one log, split YAMLs) made with the project's writers.
#
#   lane 101 (group 100, x -100..0) -> connector 501 (group connector 510 in intersection 600, x 0..20,
#   traffic light) -> lane 201 (group 200, x 20..300); every lane along y = 0 heading +x, 2 m half width.
#   The ego drives along y = 0 at 5 m/s; a vehicle drives 20 m ahead at the same speed; light 501 is red.

MAP_NAME = "us-nv-las-vegas-strip"
ORIGIN = np.array([664_000.0, 3_999_000.0])
EGO_SPEED = 5.0
LEAD_GAP_M = 20.0
SPEED_LIMIT = 13.41


def _line(x0: float, x1: float):
    return shapely.LineString([tuple(ORIGIN + (x, 0.0)) for x in np.linspace(x0, x1, 11)])


def straight_road_layers() -> dict[str, list[dict]]:
    layers: dict[str, list[dict]] = {"lane_groups_polygons": [], "intersections": [], "lane_group_connectors": [],
                                     "boundaries": [], "lanes_polygons": [], "lane_connectors": [],
                                     "gen_lane_connectors_scaled_width_polygons": [], "baseline_paths": []}
    fids = iter(range(1000, 2000))

    def boundaries(line):
        out = []
        for offset in (2.0, -2.0):
            fid = next(fids)
            layers["boundaries"].append({"fid": fid, "geometry": line.offset_curve(offset), "boundary_type_fid": 2})
            out.append(fid)
        return out

    for fid, group, (x0, x1) in ((101, 100, (-100.0, 0.0)), (201, 200, (20.0, 300.0))):
        line = _line(x0, x1)
        left, right = boundaries(line)
        polygon = line.buffer(2.0, cap_style="flat")
        layers["lanes_polygons"].append({"fid": fid, "lane_group_fid": group, "lane_index": 0,
                                         "left_boundary_fid": left, "right_boundary_fid": right,
                                         "speed_limit_mps": SPEED_LIMIT, "geometry": polygon})
        layers["lane_groups_polygons"].append({"fid": group, "geometry": polygon.envelope})
        layers["baseline_paths"].append({"fid": next(fids), "lane_fid": fid, "geometry": line})
    intersection = shapely.box(*(ORIGIN + (0.0, -4.0)), *(ORIGIN + (20.0, 4.0)))
    layers["intersections"].append({"fid": 600, "geometry": intersection})
    line = _line(0.0, 20.0)
    left, right = boundaries(line)
    polygon = line.buffer(2.0, cap_style="flat")
    layers["lane_connectors"].append({"fid": 501, "exit_lane_fid": 101, "entry_lane_fid": 201,
                                      "lane_group_connector_fid": 510, "traffic_light_stop_line_fids": [],
                                      "speed_limit_mps": 8.0})
    layers["gen_lane_connectors_scaled_width_polygons"].append(
        {"fid": 551, "lane_connector_fid": 501, "left_boundary_fid": left, "right_boundary_fid": right,
         "geometry": polygon})
    layers["baseline_paths"].append({"fid": next(fids), "lane_connector_fid": 501, "geometry": line})
    layers["lane_group_connectors"].append({"fid": 510, "from_lane_group_fid": 100, "to_lane_group_fid": 200,
                                            "intersection_fid": 600, "geometry": polygon.intersection(intersection)})
    return layers


def write_straight_dataset(root, num_frames: int = 17, start_x: float = -40.0, bad_route_frame: int | None = None,
                           split: str = "navtest") -> list[dict]:
    """Maps root + one log + the split YAMLs under `root` (the layout DatasetPaths expects)."""
    from pathlib import Path

    from navsim_io.logs import link_frames, make_frame, write_log
    from navsim_io.maps.writer import write_maps_root
    from navsim_io.scene import SceneFilter
    from navsim_io.splits import write_split
    from tests.io_fixtures import camera_rig

    root = Path(root)
    write_maps_root(root / "maps", {MAP_NAME: straight_road_layers()})
    rig = camera_rig()
    log_name = "2021.06.01.10.00.00_veh-01_00001_00002"
    frames = []
    for i in range(num_frames):
        x = start_x + EGO_SPEED * 0.5 * i
        frames.append(make_frame(
            token=f"{i:016x}", log_name=log_name, timestamp=1_600_000_000_000_000 + i * 500_000,
            ego_pose=(ORIGIN[0] + x, ORIGIN[1], 0.0), ego_velocity=(EGO_SPEED, 0.0), cameras=rig,
            map_location=MAP_NAME, roadblock_ids=["999"] if i == bad_route_frame else ["100", "510", "200"],
            driving_command=1, boxes=[[LEAD_GAP_M, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]], box_names=["vehicle"],
            box_velocities=[[EGO_SPEED, 0.0, 0.0]], track_tokens=["lead000000000001"],
            traffic_lights=[(501, True)], frame_idx=i))
    link_frames(frames)
    write_log(root / "navsim_logs" / "test" / f"{log_name}.pkl", frames)
    write_split(root / "splits", split, "test", SceneFilter(num_history_frames=4, num_future_frames=10,
                                                            frame_interval=1, has_route=True))
    return frames
