"""The synthetic world: a tiny generated dataset loads through the NAVSIM readers, is byte-identical for the same
seed (whatever the worker count), and its maps, driving commands, LiDAR and camera agree with hand computation."""

from __future__ import annotations

import hashlib
import re

import numpy as np
import pytest

from navsim_io.logs import CAMERA_CHANNELS, read_log
from navsim_io.maps import SemanticMapLayer, get_map_api
from navsim_io.scene import SceneLoader, SensorConfig
from navsim_io.sensors import project_points
from navsim_io.splits import read_split
from navsim_io.synthetic import generate_dataset, get_preset
from navsim_io.synthetic.camera import CameraRenderer, camera_rig
from navsim_io.synthetic.commands import LEFT, RIGHT, STRAIGHT, UNKNOWN, driving_command
from navsim_io.synthetic.ground import GRASS, GroundRaster
from navsim_io.synthetic.lidar import LIDAR_ORIGIN, LidarScanner, LidarSpec, ray_box_distance
from navsim_io.synthetic.scenery import BoxPart
from navsim_io.synthetic.town import LaneSeg, build_town

HEX16 = re.compile(r"^[0-9a-f]{16}$")
CATEGORIES = {"vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object"}
TINY = get_preset("tiny", frames_per_log=20)


def _tree_hashes(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic_a")
    meta = generate_dataset(root, TINY, seed=3, workers=1, progress=False)
    return root, meta


def test_tiny_dataset_loads_through_scene_loader(tiny):
    root, meta = tiny
    data_split, scene_filter = read_split(root / "splits", "navtrain")
    assert data_split == "trainval"
    loader = SceneLoader(root / "navsim_logs" / data_split, root / "sensor_blobs" / data_split, scene_filter,
                         SensorConfig.build_all_sensors(include=[3]), maps_root=root / "maps")
    assert len(loader.tokens) == meta["statistics"]["navtrain"]["scenes"] == TINY.frames_per_log - 13
    scene = loader.get_scene_from_token(loader.tokens[0])
    assert len(scene.frames) == 14
    current = scene.frames[3]
    assert current.cameras.cam_f0.image.shape == (144, 256, 3)
    assert current.cameras.cam_b0.image.shape == (36, 64, 3)
    assert current.lidar.lidar_pc.shape[0] == 6 and current.lidar.lidar_pc.shape[1] > 500
    assert scene.get_future_trajectory(8).poses.shape == (8, 3)
    assert current.roadblock_ids and scene.map_api.get_map_object(current.roadblock_ids[0],
                                                                  SemanticMapLayer.ROADBLOCK) is not None
    frames = read_log(next((root / "navsim_logs" / "trainval").glob("*.pkl")))
    tracks_seen = {}
    for i, frame in enumerate(frames):
        assert HEX16.match(frame["token"]) and frame["frame_idx"] == i
        assert set(frame["cams"]) == set(CAMERA_CHANNELS)
        assert set(frame["anns"]["gt_names"]) <= CATEGORIES
        assert all(HEX16.match(t) for t in frame["anns"]["track_tokens"])
        for track, box in zip(frame["anns"]["track_tokens"], frame["anns"]["gt_boxes"]):
            tracks_seen.setdefault(track, []).append(box[3:6])
    # track tokens are stable: the size of a track never changes between frames
    assert all(np.allclose(sizes[0], s) for sizes in tracks_seen.values() for s in sizes)
    assert frames[1]["timestamp"] - frames[0]["timestamp"] == 500_000
    assert frames[0]["sample_next"] == frames[1]["token"] and frames[1]["sample_prev"] == frames[0]["token"]


def test_same_seed_gives_byte_identical_dataset(tiny, tmp_path):
    root, _ = tiny
    generate_dataset(tmp_path, TINY, seed=3, workers=2, progress=False)
    a, b = _tree_hashes(root), _tree_hashes(tmp_path)
    assert a.keys() == b.keys() and len(a) > 100
    assert [k for k in a if a[k] != b[k]] == []


def test_maps_read_back_and_match_the_town(tiny):
    root, _ = tiny
    frames = read_log(next((root / "navsim_logs" / "test").glob("*.pkl")))
    location = frames[0]["map_location"]
    api = get_map_api(root / "maps", location)
    town = build_town(location, 3)
    for rid in frames[0]["roadblock_ids"]:
        obj = api.get_map_object(rid, SemanticMapLayer.ROADBLOCK) or \
            api.get_map_object(rid, SemanticMapLayer.ROADBLOCK_CONNECTOR)
        assert obj is not None, rid
        assert sorted(int(e.id) for e in obj.interior_edges) == sorted(town.groups[int(rid)].lanes)
    lane_fid = next(f for f, ln in sorted(town.lanes.items()) if not ln.is_connector)
    lane = api.get_map_object(str(lane_fid), SemanticMapLayer.LANE)
    assert np.allclose(lane.baseline_path[:, :2], town.lanes[lane_fid].centerline, atol=1e-6)
    assert sorted(int(e.id) for e in lane.outgoing_edges) == sorted(town.lanes[lane_fid].successors)
    for fid, _ in frames[0]["traffic_lights"]:
        connector = api.get_map_object(str(fid), SemanticMapLayer.LANE_CONNECTOR)
        assert connector is not None and town.lanes[fid].stop_line is not None
    # drivable-area rule: every roadblock connector lies inside its intersection polygon
    for g in town.groups.values():
        if g.is_connector:
            assert town.intersections[g.intersection].buffer(1e-6).contains(g.polygon)


def _lane(fid, group, pts, succ=(), pred=()):
    return LaneSeg(fid, False, group, np.asarray(pts, dtype=float), 3.5, 10.0, successors=list(succ),
                   predecessors=list(pred))


def _turn_graph(sign: float):
    """East-bound lane ending at the origin, a radius-12 quarter turn (left if sign=+1), then a straight lane."""
    theta = np.linspace(0, np.pi / 2, 60)
    arc = np.stack([12 * np.sin(theta), sign * 12 * (1 - np.cos(theta))], axis=1)
    lanes = {
        1: _lane(1, 10, np.stack([np.linspace(-60, 0, 61), np.zeros(61)], axis=1), succ=[2]),
        2: _lane(2, 20, arc, succ=[3], pred=[1]),
        3: _lane(3, 30, np.stack([np.full(61, 12.0), sign * np.linspace(12, 72, 61)], axis=1), pred=[2]),
    }
    return lanes, [10, 20, 30]


def test_driving_command_on_hand_built_turns():
    lanes, route = _turn_graph(+1.0)
    # 20 m ahead of x=-40 is still on the straight lane
    assert driving_command(lanes, route, np.array([-40.0, 0.0, 0.0])) == STRAIGHT
    # from x=-10: 10 m to the turn + 10 m on the arc -> lateral 12 (1 - cos(10/12)) = 3.93 m >= 2 m
    assert driving_command(lanes, route, np.array([-10.0, 0.0, 0.0])) == LEFT
    # from x=-14: 6 m on the arc -> lateral 12 (1 - cos 0.5) = 1.47 m < 2 m
    assert driving_command(lanes, route, np.array([-14.0, 0.3, 0.0])) == STRAIGHT
    right_lanes, route = _turn_graph(-1.0)
    assert driving_command(right_lanes, route, np.array([-10.0, 0.0, 0.0])) == RIGHT
    assert driving_command(lanes, [], np.array([-10.0, 0.0, 0.0])) == UNKNOWN
    # off every route lane (20 m to the side) the command is unknown
    assert driving_command(lanes, route, np.array([-10.0, 20.0, 0.0])) == UNKNOWN


def _flat_ground():
    return GroundRaster(np.full((10, 10), GRASS, dtype=np.uint8), -1000.0, -1000.0, 1.0)


def test_lidar_beam_hits_box_at_expected_range():
    box = BoxPart(np.array([10.0, 0.0, 1.0]), np.array([4.0, 2.0, 2.0]), 0.0, (0, 0, 0), "vehicle")
    horizontal = np.array([[1.0, 0.0, 0.0]])
    dist, which = ray_box_distance(LIDAR_ORIGIN, horizontal, [box])
    assert which[0] == 0 and dist[0] == pytest.approx(8.0 - LIDAR_ORIGIN[0])  # rear face at x = 10 - 2
    rotated = BoxPart(box.center, box.size, np.pi / 2, (0, 0, 0), "vehicle")  # now 2 m long along x
    assert ray_box_distance(LIDAR_ORIGIN, horizontal, [rotated])[0][0] == pytest.approx(9.0 - LIDAR_ORIGIN[0])
    spec = LidarSpec(rings=3, azimuth_steps=8, min_elevation_deg=-10.0, max_elevation_deg=10.0, range_noise=0.0,
                     dropout=0.0)
    points = LidarScanner(spec, _flat_ground()).scan(np.zeros(3), [box], np.random.default_rng(0))
    ahead = points[:, (points[4] == 1) & (np.abs(points[1]) < 1e-6) & (points[0] > 0)]  # ring 1 = 0 deg
    assert ahead.shape[1] == 1 and ahead[0, 0] == pytest.approx(8.0) and ahead[2, 0] == pytest.approx(1.9)
    low = points[:, points[4] == 0]
    # the -10 deg beam straight ahead meets the box's rear face (x = 8) at z = 1.9 - 6.5 tan(10 deg)
    straight_ahead = (np.abs(low[1]) < 1e-6) & (low[0] > 0)
    hit = low[:, straight_ahead]
    assert hit.shape[1] == 1 and hit[0, 0] == pytest.approx(8.0) and hit[2, 0] == pytest.approx(
        1.9 - 6.5 * np.tan(np.radians(10.0)), abs=1e-5)
    ground = low[:, ~straight_ahead]  # the other beams meet the ground at 1.9 / tan 10
    assert ground.shape[1] == 7
    assert np.allclose(np.hypot(ground[0] - LIDAR_ORIGIN[0], ground[1]), 1.9 / np.tan(np.radians(10.0)),
                       atol=1e-4)
    assert np.allclose(ground[2], 0.0, atol=1e-6)


def test_box_projects_where_the_renderer_painted_it():
    calib, hw = camera_rig((144, 256), (36, 64))["CAM_F0"]
    renderer = CameraRenderer(calib, hw, _flat_ground())
    red = BoxPart(np.array([15.0, 2.0, 0.8]), np.array([4.5, 1.9, 1.6]), 0.0, (250, 10, 10), "vehicle")
    behind = BoxPart(np.array([-15.0, 0.0, 0.8]), np.array([4.5, 1.9, 1.6]), 0.0, (10, 10, 250), "vehicle")
    image = renderer.render(np.zeros(3), [red, behind])
    # the centre of the rear face (what the camera sees) projects onto red pixels
    uv, valid = project_points(np.array([[12.76, 2.0, 0.8]]), calib, hw)
    assert valid[0]
    u, v = np.round(uv[0]).astype(int)
    r, g, b = image[v, u].astype(int)
    assert r > 100 and g < 40 and b < 40
    # nothing blue anywhere (the box behind the camera is not drawn); the far right column is not red
    assert not np.any((image[..., 2] > 150) & (image[..., 0] < 60))
    assert image[v, -1, 0] < 150 or image[v, -1, 1] > 60


def test_signals_pair_opposite_arms_and_cycle():
    from navsim_io.synthetic.town import Signal, signal_phases
    assert signal_phases([0.0, np.pi / 2, np.pi, -np.pi / 2]) == [[0, 2], [1, 3]]
    assert signal_phases([0.0, np.pi / 2, np.pi]) == [[0, 2], [1]]  # T: through road + protected stem
    sig = Signal([[0, 2], [1, 3]], offset=0.0, green_s=10.0)  # slot = 10 green + 2 yellow + 1 all-red
    assert [sig.state(0, t) for t in (0.0, 9.9, 10.5, 12.5, 13.0)] == ["green", "green", "yellow", "red", "red"]
    assert sig.state(1, 13.0) == "green" and sig.state(3, 5.0) == "red" and sig.opposite(1) == 3


def test_idm_vehicle_stops_before_a_red_light():
    from navsim_io.synthetic.lanepath import LanePath
    from navsim_io.synthetic.town import STOP_LINE_FROM_END
    from navsim_io.synthetic.traffic import Vehicle, agent_state
    town = build_town("us-ma-boston", 0)
    conn = next(ln for _, ln in sorted(town.lanes.items()) if ln.is_connector and ln.node in town.signals)
    src = town.lanes[conn.predecessors[0]]
    signal = town.signals[conn.node]
    red_from = (signal.phase_of(conn.arm) + 1) * signal.slot - signal.offset  # this arm's red starts here
    car = Vehicle("car", "vehicle", LanePath(town, [src.fid, conn.fid]), max(0.0, src.length - 45.0), 8.0, 1.0,
                  4.5, 1.9, 1.6)
    t = red_from + signal.cycle * 10
    for _ in range(80):  # 20 s, all within the red part of the cycle (red lasts cycle - green - yellow)
        if town.light_state(conn.fid, t) != "red":
            break
        car.step(0.25, t, agent_state([]), -1)
        t += 0.25
    front = car.s + car.length / 2
    assert car.v < 0.3
    assert src.length - STOP_LINE_FROM_END[1] - 2.5 < front <= src.length - STOP_LINE_FROM_END[1] + 0.05


def test_ensure_dataset_reuses_and_never_replaces_an_existing_dataset(tiny, capsys):
    from navsim_io.synthetic import ensure_dataset
    root, _ = tiny
    marker = root / "synthetic_dataset.json"
    before = marker.stat().st_mtime_ns
    assert ensure_dataset(root, preset="tiny", seed=3) == root
    assert ensure_dataset(root, preset="default", seed=0) == root  # other preset: kept, with a note
    assert marker.stat().st_mtime_ns == before
    assert "holds the 'tiny' dataset (seed 3)" in capsys.readouterr().out
