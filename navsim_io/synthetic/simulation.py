"""One log of the synthetic world: spawn traffic and the ego, step everything together, keep 2 Hz keyframes.

The world steps at 4 Hz (IDM is stable there and it keeps a log to about a second of CPU); every second step
is a keyframe, like OpenScene keeping every 10th 20 Hz LiDAR sweep. A short warm-up lets queues form before
the first keyframe, so the first frames already look like traffic rather than a freshly spawned grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from navsim_io.geometry import rotate_vectors, wrap_angle
from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.expert import (EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH, FRONT_LENGTH, REAR_AXLE_TO_CENTER,
                                        Expert, plan_lanes, plan_route)
from navsim_io.synthetic.jaywalker import on_road_ahead, place_jaywalker, road_area
from navsim_io.synthetic.lane_change import CUT_IN_GAP
from navsim_io.synthetic.lanepath import LanePath
from navsim_io.synthetic.town import Town
from navsim_io.synthetic.traffic import StaticObject, Traffic, Vehicle, agent_state, draw_size, spawn_traffic

DT = 0.25
STEPS_PER_FRAME = 2
WARMUP_S = 3.0
RECORD_RADIUS = 90.0
LIGHT_RADIUS = 100.0
CUT_IN_LANE = 75.0     # m: a cut-in log starts on a lane at least this long (room before the junction) ...
CUT_IN_START = (5.0, 15.0)  # m ... this far into it
CUTTER_AHEAD = (5.0, 10.0)  # m from the ego's front bumper to the cutter's rear at the start
CUT_IN_CHECK_S = (1.5, 4.0)  # s after the warm-up the cutter starts looking for its gap


@dataclass
class TrafficConfig:
    density: float = 1 / 45.0        # vehicles per metre of lane (plus a 9 m minimum spacing)
    pedestrians: int = 60
    lead_prob: float = 0.7           # a vehicle spawned ahead of the ego in its lane
    lead_brake_prob: float = 0.6     # ... that brakes hard at some point
    brake_prob: float = 0.08         # any other vehicle that brakes hard once
    start_stopped_prob: float = 0.15
    # The three below are off here (no draw is spent on them then) and on in every preset (presets.HARDER_TRAFFIC;
    # what they do to the benchmark: docs/synthetic_world.md, 'Lane changes and cut-ins', 'Jaywalkers').
    # the share of logs that start with a cutter beside the ego (from rest, near the start of a multi-lane road)
    cut_in_prob: float = 0.0
    # MOBIL lane changes of all traffic
    lane_changes: bool = False
    # the share of logs with a jaywalker crossing in front of the ego away from any crosswalk (jaywalker.py)
    jaywalker_prob: float = 0.0


@dataclass
class FrameState:
    t: float
    ego_pose: np.ndarray
    ego_velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    ego_acceleration: np.ndarray = field(default_factory=lambda: np.zeros(2))
    yaw_rate: float = 0.0
    agents: list[dict] = field(default_factory=list)
    lights: list[tuple[int, str]] = field(default_factory=list)
    flags: dict = field(default_factory=dict)


@dataclass
class LogTrace:
    location: str
    route: list[int]
    frames: list[FrameState]


def _choose_start(town: Town, rng: np.random.Generator) -> tuple[int, float]:
    """A start lane and position; half of the logs start 25-90 m before a junction, where NAVSIM is hard."""
    lanes = sorted(f for f, ln in town.lanes.items() if not ln.is_connector and ln.length > 45.0)
    fid = lanes[int(rng.integers(len(lanes)))]
    length = town.lanes[fid].length
    if rng.random() < 0.5:
        return fid, float(max(5.0, length - rng.uniform(25.0, 90.0)))
    return fid, float(rng.uniform(5.0, length - 35.0))


def _choose_cut_in_start(town: Town, rng: np.random.Generator) -> tuple[int, float]:
    """Near the start of a long lane with a neighbour: the cutter beside the ego has its gap before the junction."""
    lanes = sorted(f for f, ln in town.lanes.items() if not ln.is_connector and ln.length > CUT_IN_LANE and
                   (ln.left is not None or ln.right is not None))
    return lanes[int(rng.integers(len(lanes)))], float(rng.uniform(*CUT_IN_START))


def simulate_log(town: Town, rng: np.random.Generator, num_frames: int, token, cfg: TrafficConfig,
                 parked: tuple[StaticObject, ...] = ()) -> LogTrace:
    """Simulate `num_frames` keyframes; `token(kind, i)` names tracks deterministically; `parked` are extra static
    agents (the parked trucks of roadside.py), drawn elsewhere so that the traffic's own draws stay the same."""
    cut_in = cfg.cut_in_prob > 0 and rng.random() < cfg.cut_in_prob  # no draw when off
    start_lane, start_s = (_choose_cut_in_start if cut_in else _choose_start)(town, rng)
    duration = WARMUP_S + num_frames * STEPS_PER_FRAME * DT
    route = plan_route(town, start_lane, rng, 600.0)
    lane = town.lanes[start_lane]
    # a cut-in log starts from rest (traffic pulling away), so that the ego is still well before the junction when
    # the cutter looks for its gap after the warm-up
    v_init = 0.0 if cut_in or rng.random() < cfg.start_stopped_prob else \
        float(rng.uniform(0.5, 0.9)) * lane.speed_limit
    ego = Expert(town, rng, start_lane, start_s, route, v_init)
    start_xy = ego.path.pose(start_s)[:2]
    traffic = spawn_traffic(town, rng, token, cfg.density, cfg.pedestrians, start_xy)
    traffic.statics.extend(parked)
    for veh in traffic.vehicles:
        if veh.category == "vehicle" and not veh.stalled and rng.random() < cfg.brake_prob:
            veh.brake_at = float(rng.uniform(0.0, duration))
            veh.brake_decel = float(rng.uniform(3.0, 6.0))
            veh.brake_hold = float(rng.uniform(0.5, 3.0))
    if rng.random() < cfg.lead_prob:
        gap = float(rng.uniform(30.0, 45.0) if cut_in else rng.uniform(14.0, 40.0))  # room for the cutter
        lead_s = start_s + gap
        lead_xy = ego.path.pose(lead_s)[:2]
        traffic.vehicles = [v for v in traffic.vehicles if np.linalg.norm(v.pose()[:2] - lead_xy) > 10.0]
        ln, wd, ht = draw_size(rng, "vehicle")
        lead = Vehicle(token("lead", 0), "vehicle", LanePath(town, plan_lanes(town, start_lane, route)), lead_s,
                       v_init * float(rng.uniform(0.8, 1.1)), float(rng.uniform(0.8, 1.0)), ln, wd, ht,
                       rng=np.random.default_rng(rng.integers(2 ** 32)))
        if rng.random() < cfg.lead_brake_prob:
            lead.brake_at = float(rng.uniform(WARMUP_S + 1.0, max(WARMUP_S + 1.5, WARMUP_S + 0.6 * (duration -
                                                                                              WARMUP_S))))
            lead.brake_decel = float(rng.uniform(3.5, 7.0))
            lead.brake_speed = 0.0 if rng.random() < 0.7 else float(rng.uniform(1.0, 4.0))
            lead.brake_hold = float(rng.uniform(1.0, 4.0))
        traffic.vehicles.append(lead)
    if cut_in:
        _add_cutter(town, rng, token, traffic, ego)
    if cfg.jaywalker_prob > 0 and rng.random() < cfg.jaywalker_prob:  # no draw when off
        jaywalker = place_jaywalker(town, np.random.default_rng(rng.integers(2 ** 32)), ego.path, ego.s,
                                    [o.pose[:2] for o in traffic.statics] +
                                    [v.pose()[:2] for v in traffic.vehicles if v.stalled], token("jaywalker", 0))
        if jaywalker is not None:
            traffic.jaywalkers.append(jaywalker)
    for veh in traffic.vehicles:
        veh.mobil = cfg.lane_changes

    road = road_area(town)
    n_steps = int(round(duration / DT))
    first_record = int(round(WARMUP_S / DT))
    poses, frames = [], []
    for step in range(n_steps + 2):
        t = step * DT
        records, agents = traffic.snapshot(t, [(ego.path, ego.s + REAR_AXLE_TO_CENTER + 2.6, ego.v)])
        ego_pose = ego.pose(t)
        poses.append(ego_pose)
        if step >= first_record and (step - first_record) % STEPS_PER_FRAME == 0 and len(frames) < num_frames:
            frames.append(_keyframe(town, road, ego, t, ego_pose, records, agents, traffic.vehicles))
        if len(frames) == num_frames and step > first_record + (num_frames - 1) * STEPS_PER_FRAME + 1:
            break
        ego_agent = dict(track="ego", category="vehicle", pose=_ego_center(ego_pose), speed=ego.v,
                         size=(EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT), static=False)
        traffic.step(DT, t, agent_state(records + [ego_agent], agents.approaching), ego_pose[:2])
        ego.step(DT, t, agents)
    _fill_dynamics(frames, np.array(poses), first_record)
    return LogTrace(town.location, list(ego.route), frames)


def _add_cutter(town: Town, rng: np.random.Generator, token, traffic: Traffic, ego: Expert) -> None:
    """A vehicle in a neighbour lane just ahead of the ego, driving a little faster than it along its route, that
    cuts in from CUT_IN_CHECK_S after the warm-up on, once 5-25 m ahead with a safe gap (lane_change.py)."""
    lane = town.lanes[ego.current_lane()]
    sides = [n for n in (lane.left, lane.right) if n is not None]
    target = town.lanes[sides[int(rng.integers(len(sides)))]]
    s_beside = float(pl.project(target.centerline, target.s, ego.path.pose(ego.s)[None, :2])[0][0])
    path = LanePath(town, plan_lanes(town, target.fid, ego.route))
    ln, wd, ht = draw_size(rng, "vehicle")
    s = s_beside + FRONT_LENGTH + ln / 2 + float(rng.uniform(*CUTTER_AHEAD))
    xy = path.pose(s)[:2]
    traffic.vehicles = [v for v in traffic.vehicles if np.linalg.norm(v.pose()[:2] - xy) > 10.0]
    cutter = Vehicle(token("cutter", 0), "vehicle", path, s, ego.v, ego.speed_factor + float(rng.uniform(0.03, 0.1)),
                     ln, wd, ht, cutter=True, next_check=WARMUP_S + float(rng.uniform(*CUT_IN_CHECK_S)),
                     rng=np.random.default_rng(rng.integers(2 ** 32)))
    traffic.vehicles.append(cutter)


def _cut_in(ego: Expert, ego_pose: np.ndarray, vehicles: list[Vehicle]) -> bool:
    """A vehicle is changing into the ego's lane (or the next lane of its path) 5-25 m ahead of its front."""
    i = ego.path.lane_index_at(ego.s)
    ego_lanes = set(ego.path.lanes[i: i + 2])
    forward = np.array([np.cos(ego_pose[2]), np.sin(ego_pose[2])])
    for veh in vehicles:
        if veh.lane_change is None or veh.path.lanes[veh.path.lane_index_at(veh.s)] not in ego_lanes:
            continue
        gap = float((veh.pose()[:2] - ego_pose[:2]) @ forward) - FRONT_LENGTH - veh.length / 2
        if CUT_IN_GAP[0] <= gap <= CUT_IN_GAP[1]:
            return True
    return False


def _ego_center(rear_axle_pose: np.ndarray) -> np.ndarray:
    p = rear_axle_pose.copy()
    p[:2] += REAR_AXLE_TO_CENTER * np.array([np.cos(p[2]), np.sin(p[2])])
    return p


def _keyframe(town: Town, road, ego: Expert, t: float, ego_pose: np.ndarray, records: list[dict], agents,
              vehicles: list[Vehicle]) -> FrameState:
    near = [r for r in records if np.linalg.norm(r["pose"][:2] - ego_pose[:2]) < RECORD_RADIUS]
    lights = [(fid, town.light_state(fid, t)) for fid in town.signalled_connectors()
              if np.linalg.norm(town.lanes[fid].centerline[0] - ego_pose[:2]) < LIGHT_RADIUS]
    gap, v_lead, j = ego.last_lead
    lane = town.lanes[ego.current_lane()]
    flags = {
        "lead_track": agents.ids[j] if j >= 0 and gap < 40.0 else None,
        "lead_speed": float(v_lead) if j >= 0 and gap < 40.0 else None,
        "lead_stopped": bool(j >= 0 and gap < 30.0 and abs(v_lead) < 0.5),
        "red_light": bool(np.isfinite(ego.last_stop_gap) and ego.last_stop_gap < 40.0),
        "turn": lane.turn if lane.is_connector and lane.turn in ("left", "right") else "",
        "lane_change": ego.in_lane_change(t),
        "cut_in": _cut_in(ego, ego_pose, vehicles),
        "jaywalker": on_road_ahead(road, ego_pose, near),
        "speed": float(ego.v),
    }
    return FrameState(t=t, ego_pose=ego_pose.copy(), agents=[dict(r) for r in near], lights=lights, flags=flags)


def _fill_dynamics(frames: list[FrameState], poses: np.ndarray, first_record: int) -> None:
    """Ego velocity, acceleration (own frame) and yaw rate from central differences of the 10 Hz poses."""
    vel = np.gradient(poses[:, :2], DT, axis=0)
    acc = np.gradient(vel, DT, axis=0)
    yaw_rate = np.gradient(np.unwrap(poses[:, 2]), DT)
    for i, frame in enumerate(frames):
        k = first_record + i * STEPS_PER_FRAME
        h = poses[k, 2]
        frame.ego_velocity = rotate_vectors(vel[k], -h)
        frame.ego_acceleration = rotate_vectors(acc[k], -h)
        frame.yaw_rate = float(yaw_rate[k])
        frame.ego_pose[2] = float(wrap_angle(frame.ego_pose[2]))
