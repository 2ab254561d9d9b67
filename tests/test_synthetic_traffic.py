"""Traffic lane changes and cut-ins of the synthetic world: the move is smooth and ends centred in the target lane,
the MOBIL-like check takes free gaps only, a cutter enters the ego's lane ahead of it, the simulated log shows
the cut-in in consecutive frames' boxes with the ego following the cutter, and the expert anticipates a car moving
into its lane (it slows from the move's start, and nothing changes where nobody moves sideways)."""

from __future__ import annotations

import numpy as np
import pytest

from navsim_io.synthetic import expert as expert_mod
from navsim_io.synthetic import lane_change as lc
from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.idm import idm_acceleration
from navsim_io.synthetic.lanepath import LanePath
from navsim_io.synthetic.simulation import DT, TrafficConfig, simulate_log
from navsim_io.synthetic.town import build_town
from navsim_io.synthetic.traffic import Traffic, Vehicle, agent_state, lead_on_path


@pytest.fixture(scope="module")
def town():
    return build_town("us-ma-boston", 0)


@pytest.fixture(scope="module")
def two_lanes(town):
    """The straightest long lane with a right-hand neighbour: (lane, neighbour)."""
    lanes = [ln for ln in town.lanes.values() if not ln.is_connector and ln.right is not None and ln.length > 80]
    lane = min(lanes, key=lambda ln: float(np.max(LanePath(town, [ln.fid]).kappa)))
    return lane, town.lanes[lane.right]


def _car(town, lane, s, v, **kw):
    return Vehicle(kw.pop("track", "car"), "vehicle", LanePath(town, [lane.fid]), s, v, 1.0, 4.6, 1.9, 1.6, **kw)


def _record(veh):
    return dict(track=veh.track, category="vehicle", pose=veh.pose(), speed=veh.v, size=(veh.length, veh.width,
                                                                                         veh.height), static=False)


def test_lane_change_is_smooth_and_ends_centred_in_the_target_lane(town, two_lanes):
    lane, right = two_lanes
    car = _car(town, lane, 10.0, 8.0)
    car.v0 = 8.0 / lane.speed_limit  # cruising at 8 m/s
    car.next_check = 1e9  # no further decisions: only the move itself
    car.change_to(right.fid, car.pose()[:2])
    poses = [car.pose()]
    for k in range(24):  # 6 s
        car.step(DT, k * DT, agent_state([]), -1)
        poses.append(car.pose())
    poses = np.array(poses)
    _, lat = pl.project(car.path.points, car.path.s, poses[:, :2])
    assert abs(lat[0]) > 0.8 * right.width and np.all(np.abs(lat[-4:]) < 0.02)  # moved a lane, ends centred
    moving = np.nonzero(np.abs(np.diff(lat)) > 1e-3)[0]
    assert lc.DURATION_S[0] - DT <= len(moving) * DT <= lc.DURATION_S[1] + DT
    lat_acc = np.diff(lat, 2) / DT ** 2
    assert np.max(np.abs(lat_acc)) < right.width * np.pi ** 2 / (2 * lc.DURATION_S[0] ** 2) + 0.1  # half-cosine
    # the heading follows the motion (no sideways sliding)
    motion = np.arctan2(np.diff(poses[:, 1]), np.diff(poses[:, 0]))
    assert np.max(np.abs(np.angle(np.exp(1j * (motion - poses[1:, 2]))))) < 0.03


def test_mobil_passes_a_slow_leader_only_through_a_free_gap(town, two_lanes):
    lane, right = two_lanes
    car = _car(town, lane, 10.0, 10.0)
    slow = _car(town, lane, 30.0, 3.0, track="slow")
    a_now = -1.5  # held up by the slow leader
    free = agent_state([_record(car), _record(slow)])
    assert lc.choose_lane(car, free, 0, a_now, -1) == right.fid
    beside = _car(town, right, 11.0, 10.0, track="beside")
    blocked = agent_state([_record(car), _record(slow), _record(beside)])
    assert lc.choose_lane(car, blocked, 0, a_now, -1) is None
    # on a free road there is nothing to gain (the keep-right bonus alone is below the threshold): it stays
    a_free = idm_acceleration(car.v, car.desired_speed(), np.inf, 0.0, car.a_max, car.b, car.headway)
    assert lc.choose_lane(car, agent_state([_record(car)]), 0, a_free, -1) is None


@pytest.mark.parametrize("gap, cuts_in", [(12.0, True), (2.0, False), (40.0, False)])
def test_cutter_enters_the_ego_lane_only_5_to_25_m_ahead_of_it(town, two_lanes, gap, cuts_in):
    lane, right = two_lanes
    ego = dict(track="ego", category="vehicle", pose=LanePath(town, [right.fid]).pose(20.0), speed=8.0,
               size=(5.2, 2.3, 1.8), static=False)
    cutter = _car(town, lane, 20.0 + 0.5 * (5.2 + 4.6) + gap, 8.0, cutter=True)
    agents = agent_state([_record(cutter), ego])
    assert (lc.choose_lane(cutter, agents, 0, 0.0, 1) == right.fid) == cuts_in


def test_simulated_cut_in_shows_in_consecutive_boxes_and_the_ego_follows_the_cutter():
    town = build_town("us-nv-las-vegas-strip", 0)  # its multi-lane roads give a cut-in within the first logs
    cfg = TrafficConfig(cut_in_prob=1.0, lane_changes=True)
    for index in range(6):
        trace = simulate_log(town, np.random.default_rng([0, 1, index]), 30, lambda kind, i: f"{kind}{i}", cfg)
        flagged = [i for i, f in enumerate(trace.frames) if f.flags["cut_in"]]
        if flagged:  # the log's first cut-in: the run of consecutive flagged frames it starts (MOBIL may add more)
            flagged = flagged[:next((k for k in range(1, len(flagged)) if flagged[k] != flagged[k - 1] + 1),
                                    len(flagged))]
        if flagged and 0 < flagged[0] and flagged[-1] < len(trace.frames) - 1:
            break
    else:
        pytest.fail("no cut-in in 6 logs")
    assert len(flagged) >= 2  # a cut-in shows in consecutive frames

    def ego_frame(frame, track):
        box = next(a for a in frame.agents if a["track"] == track)
        c, s = np.cos(frame.ego_pose[2]), np.sin(frame.ego_pose[2])
        d = box["pose"][:2] - frame.ego_pose[:2]
        return d[0] * c + d[1] * s, abs(-d[0] * s + d[1] * c)

    # the ego's lead right after is the cutter: a box in every flagged frame, ahead of the ego, that moved over to
    # the ego's heading line
    after = trace.frames[flagged[-1] + 1]
    cutter = after.flags["lead_track"]
    assert cutter is not None
    along, lateral = zip(*(ego_frame(trace.frames[i], cutter) for i in flagged + [flagged[-1] + 1]))
    assert min(along) > 5.0 and lateral[0] - lateral[-1] > 0.5 and lateral[-1] < 1.5


def _drive_past(town, two_lanes, cuts_in, anticipate=True):
    """The expert at 9 m/s in the right lane and a car at 9 m/s in the left lane, its rear 9 m ahead of the ego's
    front, that changes into the ego's lane at t = 0 (`cuts_in`) or stays. Per 0.25 s step for 4 s: the expert's
    speed and the car's lateral offset from the ego lane's centre."""
    lane, right = two_lanes
    route = expert_mod.plan_route(town, right.fid, np.random.default_rng(3), 300.0)
    ego = expert_mod.Expert(town, np.random.default_rng(4), right.fid, 10.0, route, 9.0)
    ego._maybe_change_lane = lambda t, dt, agents: None  # it keeps its lane: only its speed is under test
    car = _car(town, lane, 10.0 + expert_mod.FRONT_LENGTH + 9.0 + 2.3, 9.0)
    car.v0 = 9.0 / lane.speed_limit
    car.next_check = 1e9  # only the move asked for
    if cuts_in:
        car.change_to(right.fid, car.pose()[:2])
    traffic = Traffic([car], [], [])
    speeds, lateral = [], []
    for k in range(16):
        t = k * DT
        _, agents = traffic.snapshot(t)
        if not anticipate:
            agents.lane_target = None
        ego.step(DT, t, agents)
        car.step(DT, t, agent_state([]), -1)
        speeds.append(ego.v)
        lateral.append(abs(float(pl.project(right.centerline, right.s, car.pose()[None, :2])[1][0])))
    return np.array(speeds), np.array(lateral), right.width


def test_expert_slows_for_a_car_moving_into_its_lane_before_the_car_crosses_the_line(town, two_lanes):
    stays, lat_stays, width = _drive_past(town, two_lanes, cuts_in=False)
    cut, lat_cut, _ = _drive_past(town, two_lanes, cuts_in=True)
    late, _, _ = _drive_past(town, two_lanes, cuts_in=True, anticipate=False)
    assert np.all(lat_stays > 0.9 * width)  # the car that stays is a lane away throughout
    crossed = int(np.argmax(lat_cut < width / 2))  # the first step the cutter's centre is over the lane line
    assert 0 < crossed < len(cut) - 1
    # from the move's first step the expert is slower than beside a car that stays, and than without anticipating
    assert cut[0] < stays[0] - 0.05 and cut[0] < late[0] - 0.05
    assert np.all(cut[:crossed] < late[:crossed] - 0.05)
    assert cut[crossed] < stays[crossed] - 0.5
    # without anticipation it brakes only once the car's footprint reaches its corridor: later and harder
    assert np.min(np.diff(cut)) / DT > np.min(np.diff(late)) / DT


def test_without_sideways_moves_the_expert_is_untouched(town, two_lanes):
    """No lane change under way: no lane targets, the same expert with or without the anticipation."""
    stays, _, _ = _drive_past(town, two_lanes, cuts_in=False)
    plain, _, _ = _drive_past(town, two_lanes, cuts_in=False, anticipate=False)
    assert np.array_equal(stays, plain)
    lane, _ = two_lanes
    assert Traffic([_car(town, lane, 30.0, 9.0)], [], []).snapshot(0.0)[1].lane_target is None


def test_simulated_default_log_has_no_lane_targets_and_unchanged_expert(monkeypatch):
    """With cutters and MOBIL off (TrafficConfig's defaults) no vehicle moves sideways: the expert's lead is always
    plain lead_on_path's and its log is the same with the anticipation replaced by it."""
    town = build_town("us-nv-las-vegas-strip", 0)
    cfg = TrafficConfig()
    trace = simulate_log(town, np.random.default_rng([0, 1, 0]), 16, lambda kind, i: f"{kind}{i}", cfg)
    monkeypatch.setattr(expert_mod.Expert, "_lead", lambda self, centre, half, corridor, agents, horizon:
                        lead_on_path(self.path, centre, half, corridor, agents, -1, horizon))
    plain = simulate_log(town, np.random.default_rng([0, 1, 0]), 16, lambda kind, i: f"{kind}{i}", cfg)
    assert [f.ego_pose.tolist() for f in trace.frames] == [f.ego_pose.tolist() for f in plain.frames]
    assert [f.flags for f in trace.frames] == [f.flags for f in plain.frames]


def test_a_walker_crossing_beside_the_target_lane_does_not_block_a_lane_change(town, two_lanes):
    """Only agents that are changing lanes count as moving into one: a pedestrian walking across the road just
    outside the lane's margin, towards it, is no occupant; a vehicle changing lanes there is."""
    lane, _ = two_lanes
    xy = pl.pose_at(lane.centerline, lane.s, np.array([30.0]))[0, :2]
    x, y, yaw = pl.pose_at(lane.centerline, lane.s, np.array([40.0]))[0]
    normal = np.array([-np.sin(yaw), np.cos(yaw)])  # the lane's left
    walker = np.array([x, y]) + normal * (lane.width / 2 + 1.5)  # 1.5 m beyond its edge, outside the 0.9 m margin
    heading = np.array([yaw - np.pi / 2])  # moving straight at the lane (to the right) at 1.3 m/s
    _, walking = lc.lane_occupants(lane, xy, walker[None], heading, np.array([1.3]), np.array([False]))
    _, changing = lc.lane_occupants(lane, xy, walker[None], heading, np.array([1.3]), np.array([True]))
    assert walking.tolist() == [False] and changing.tolist() == [True]
    # who changes lanes, from a traffic snapshot: the vehicle with a lane change under way, not the one beside it
    car, mover = _car(town, lane, 10.0, 8.0), _car(town, lane, 40.0, 8.0, track="mover")
    mover.change_to(lane.right, mover.pose()[:2])
    agents = Traffic([car, mover], [], []).snapshot(0.0)[1]
    assert lc.changing_lanes(agents).tolist()[:2] == [False, True]
    assert not lc.changing_lanes(Traffic([car], [], []).snapshot(0.0)[1]).any()
