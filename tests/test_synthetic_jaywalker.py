"""Jaywalkers of the synthetic world: one steps out only while the ego can still stop, crosses the ego's lane ahead
of it away from any crosswalk, the expert brakes as it steps off the kerb and never comes close, it is annotated
as a pedestrian whose velocity matches its motion, its scenes are counted, and its logs are deterministic."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from navsim_io.logs import read_log
from navsim_io.synthetic import expert as expert_mod
from navsim_io.synthetic import generate_dataset, get_preset, presets
from navsim_io.synthetic.jaywalker import Jaywalker
from navsim_io.synthetic.lanepath import LanePath
from navsim_io.synthetic.simulation import DT, TrafficConfig, simulate_log
from navsim_io.synthetic.town import build_town
from navsim_io.synthetic.traffic import Traffic, agent_state
from navsim_io.synthetic.writer import token16
from navsim_io.vehicle import (
    FRONT_LENGTH,
    HALF_LENGTH,
    LENGTH,
    REAR_AXLE_TO_CENTER,
    WIDTH,
)

CFG = TrafficConfig(jaywalker_prob=1.0)
TRACK = "jaywalker0"


def _token(kind, i):
    return f"{kind}{i}"


@pytest.fixture(scope="module")
def town():
    return build_town("us-ma-boston", 0)


@pytest.fixture(scope="module")
def crossing_log(town):
    """The first test log of the town whose jaywalker is the ego's lead in a recorded frame and gets from one side
    of the ego to the other within the log."""
    for index in range(8):
        trace = simulate_log(town, np.random.default_rng([0, 1, index]), 40, _token, CFG)
        lateral = [_in_ego_frame(f, a["pose"])[1] for f in trace.frames for a in f.agents if a["track"] == TRACK]
        if any(f.flags["lead_track"] == TRACK for f in trace.frames) and min(lateral) < -2.0 < 2.0 < max(lateral):
            return index, trace
    pytest.fail("no jaywalker the ego waits for crossing within 8 logs")


def _box(pose, length, width) -> Polygon:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return Polygon([(pose[0] + c * dx - s * dy, pose[1] + s * dx + c * dy)
                    for dx, dy in ((length / 2, width / 2), (length / 2, -width / 2), (-length / 2, -width / 2),
                                   (-length / 2, width / 2))])


def _ego_box(rear_axle_pose) -> Polygon:
    p = np.array(rear_axle_pose, dtype=float)
    p[:2] += REAR_AXLE_TO_CENTER * np.array([np.cos(p[2]), np.sin(p[2])])
    return _box(p, LENGTH, WIDTH)


def _in_ego_frame(frame, pose):
    """(ahead of the ego's front bumper, left of its heading line) of a global position."""
    c, s = np.cos(frame.ego_pose[2]), np.sin(frame.ego_pose[2])
    d = np.asarray(pose[:2]) - frame.ego_pose[:2]
    return d[0] * c + d[1] * s - FRONT_LENGTH, -d[0] * s + d[1] * c


def test_jaywalker_crosses_the_ego_lane_ahead_away_from_crosswalks_and_the_expert_yields(town, crossing_log):
    _, trace = crossing_log
    seen = [(f, next(a for a in f.agents if a["track"] == TRACK)) for f in trace.frames
            if any(a["track"] == TRACK for a in f.agents)]
    walking = [(f, a) for f, a in seen if a["speed"] > 0]
    assert len(walking) >= 4 and all(a["category"] == "pedestrian" for _, a in seen)
    lateral = np.array([_in_ego_frame(f, a["pose"])[1] for f, a in seen])
    assert lateral.min() < -2.0 and lateral.max() > 2.0  # from one side of the ego to the other
    crosswalks = list(town.crosswalks.values())
    assert not any(cw.contains(Point(*a["pose"][:2])) for _, a in seen for cw in crosswalks)
    lane_half = town.lane_width / 2
    in_lane = [(f, a) for f, a in seen if abs(_in_ego_frame(f, a["pose"])[1]) < lane_half]
    assert in_lane and all(_in_ego_frame(f, a["pose"])[0] > 1.0 for f, a in in_lane)  # ahead, never beside
    assert any(f.flags["lead_track"] == TRACK for f, _ in in_lane)  # the expert waits for it
    gaps = [_ego_box(f.ego_pose).distance(_box(a["pose"], *a["size"][:2])) for f, a in seen]
    assert min(gaps) > 1.5
    assert any(f.flags["jaywalker"] for f, _ in in_lane)  # the scenario flag


def test_jaywalker_steps_out_only_while_the_ego_can_still_stop():
    jw = Jaywalker("j", np.array([0.0, -5.0]), np.array([0.0, 5.0]), np.array([0.0, 0.0]), 1.5, 5.0, 0.6, 0.6, 1.7)
    front = HALF_LENGTH  # the ego's centre this far behind its front bumper

    def ego_at(distance, speed):
        return np.array([-distance - front, 0.0]), 0.0, speed

    assert jw.ego_in_window(*ego_at(40.0, 10.0))      # it would be there in 4 s < 5 s, and can stop (28 m)
    assert not jw.ego_in_window(*ego_at(60.0, 10.0))  # too far yet: 6 s away
    assert not jw.ego_in_window(*ego_at(25.0, 10.0))  # too close: 10^2 / (2 x 2.5) + 8 = 28 m to stop
    jw.step(DT, False, ego_at(60.0, 10.0))
    assert jw.walked == 0.0 and jw.state()[1] == 0.0
    jw.step(DT, False, ego_at(40.0, 10.0))
    assert jw.walked == pytest.approx(1.5 * DT) and jw.state()[1] == 1.5
    jw.step(DT, True, ego_at(60.0, 10.0))  # once on its way the ego does not matter; a car in the way does
    assert jw.walked == pytest.approx(1.5 * DT) and jw.state()[1] == 0.0


def _straight_route(town, lane):
    """Roadblocks from `lane`'s on, straight through the next junction (then as plan_route draws them)."""
    conn = next(town.lanes[f] for f in lane.successors if town.lanes[f].turn == "straight")
    after = town.lanes[conn.successors[0]]
    return [lane.group, conn.group] + expert_mod.plan_route(town, after.fid, np.random.default_rng(3), 300.0)


def _drive_towards(town, anticipate: bool):
    """The expert at 10 m/s on a straight single-lane road, going straight at the junction after it (lights off:
    nothing but the walker slows it), and a jaywalker stepping off the right kerb 40 m ahead of its front bumper
    towards the far side. Per 0.25 s step for 8 s: the expert's speed, gap from its front bumper to the pedestrian,
    the pedestrian's offset from the lane centre."""
    lanes = [ln for ln in town.lanes.values() if not ln.is_connector and ln.right is None and ln.left is None and
             ln.length > 80 and len(ln.successors) > 1 and  # a junction, not a bend
             any(town.lanes[f].turn == "straight" for f in ln.successors)]
    lane = min(lanes, key=lambda ln: float(np.max(LanePath(town, [ln.fid]).kappa)))
    route = _straight_route(town, lane)
    ego = expert_mod.Expert(town, np.random.default_rng(4), lane.fid, 10.0, route, 10.0)
    ego.wobble = (0.0, 10.0, 0.0)
    ego.lane_offset = 0.0
    p = LanePath(town, [lane.fid]).pose(10.0 + FRONT_LENGTH + 40.0)
    left = np.array([-np.sin(p[2]), np.cos(p[2])])
    jw = Jaywalker(TRACK, p[:2] - 4.0 * left, p[:2] + 10.0 * left, p[:2], 1.5, 100.0, 0.6, 0.6, 1.7)
    traffic = Traffic([], [], [], [jw])
    speeds, gaps, offsets = [], [], []
    for k in range(32):
        t = k * DT
        records, agents = traffic.snapshot(t)
        if not anticipate:
            agents.crossing = None
        ego.step(DT, t, agents)
        pose = ego.pose(t)
        centre = pose.copy()
        centre[:2] += REAR_AXLE_TO_CENTER * np.array([np.cos(pose[2]), np.sin(pose[2])])
        ego_record = dict(track="ego", category="vehicle", pose=centre, speed=ego.v, size=(LENGTH, WIDTH, 1.8),
                          static=False)
        traffic.step(DT, t, agent_state(records + [ego_record]), pose[:2])
        xy = jw.state()[0][:2]
        speeds.append(ego.v)
        gaps.append(float((xy - pose[:2]) @ np.array([np.cos(pose[2]), np.sin(pose[2])])) - FRONT_LENGTH)
        offsets.append(float((xy - p[:2]) @ left))
    return np.array(speeds), np.array(gaps), np.array(offsets)


def test_expert_brakes_as_a_jaywalker_steps_off_the_kerb_and_stops_short_of_it():
    town = build_town("us-ma-boston", 0)
    town.signals.clear()  # this test's own town: no red light to stop for
    speeds, gaps, offsets = _drive_towards(town, anticipate=True)
    late, _, _ = _drive_towards(town, anticipate=False)
    corridor = WIDTH / 2 + 0.3 + 0.15
    entered = int(np.argmax(offsets > -corridor - 0.3))  # the first step its box reaches the ego's corridor
    assert entered > 2
    # it slows from the first steps, before the pedestrian reaches its corridor; without anticipation it does not
    assert speeds[entered - 1] < late[entered - 1] - 1.0
    assert np.all(np.diff(speeds) / DT > -4.0)  # comfortably (PDM comfort allows -4.05 m/s^2)
    assert np.min(np.diff(late) / DT) < np.min(np.diff(speeds) / DT)  # later means harder
    in_way = np.abs(offsets) < corridor + 0.3
    assert np.any(in_way) and np.all(gaps[in_way] > 2.0)  # it waits short of the pedestrian
    assert speeds[-1] > 1.0 and offsets[-1] > corridor  # and drives on once it has crossed


def test_jaywalker_log_is_deterministic(town, crossing_log):
    index, trace = crossing_log
    again = simulate_log(town, np.random.default_rng([0, 1, index]), 40, _token, CFG)
    assert [f.ego_pose.tolist() for f in trace.frames] == [f.ego_pose.tolist() for f in again.frames]
    assert [f.flags for f in trace.frames] == [f.flags for f in again.frames]
    assert [[(a["track"], a["pose"].tolist(), a["speed"]) for a in f.agents] for f in trace.frames] == \
        [[(a["track"], a["pose"].tolist(), a["speed"]) for a in f.agents] for f in again.frames]


def test_presets_put_jaywalkers_in_a_tenth_of_the_logs_and_tiny_in_every_log():
    assert TrafficConfig().jaywalker_prob == 0.0  # off unless a preset asks: no draw spent
    assert presets.PRESETS["default"].traffic.jaywalker_prob == 0.1
    assert presets.PRESETS["large"].traffic.jaywalker_prob == 0.1
    assert presets.PRESETS["tiny"].traffic.jaywalker_prob == 1.0


SEED = 5  # its tiny train log has a jaywalker the ego waits for


def test_jaywalker_is_annotated_with_its_velocity_and_counted(tmp_path):
    preset = get_preset("tiny", train_logs=1, val_logs=0, test_logs=0)
    meta = generate_dataset(tmp_path, preset, seed=SEED, workers=1, progress=False)
    assert meta["statistics"]["navtrain"]["share"]["jaywalker"] > 0
    path = next((tmp_path / "navsim_logs" / "trainval").glob("*.pkl"))
    track = token16(SEED, path.stem, "jaywalker", 0)
    positions, velocities = [], []
    for frame in read_log(path):
        tracks = list(frame["anns"]["track_tokens"])
        if track not in tracks:
            positions.append(None)
            velocities.append(None)
            continue
        k = tracks.index(track)
        assert frame["anns"]["gt_names"][k] == "pedestrian"
        rot = frame["ego2global"][:2, :2]
        positions.append(frame["ego2global"][:2, 3] + rot @ frame["anns"]["gt_boxes"][k, :2])
        velocities.append(rot @ frame["anns"]["gt_velocity_3d"][k, :2])
    steady = [i for i in range(1, len(positions)) if positions[i - 1] is not None and positions[i] is not None and
              np.linalg.norm(velocities[i - 1]) > 0 and np.linalg.norm(velocities[i]) > 0]
    assert len(steady) >= 5
    errors = [np.linalg.norm((positions[i] - positions[i - 1]) / 0.5 - velocities[i]) for i in steady]
    assert np.median(errors) < 0.05 and np.mean(np.array(errors) < 0.1) > 0.8  # the motion the boxes show

