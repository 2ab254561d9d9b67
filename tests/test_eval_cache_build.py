import json

import numpy as np
import pytest

from navsim_io.dataset import LoaderSpec
from navsim_io.logs import link_frames, make_frame
from navsim_io.maps import get_map_api
from navsim_io.pdm import cache_builder as cb
from navsim_io.pdm import metric_cache as mc
from navsim_io.pdm.metric_cache import MetricCache
from navsim_io.pdm.route import correct_route, load_route_blocks
from navsim_io.pdm.world_builder import agent_tracks, build_world, map_polygons
from navsim_io.scene import Scene, SensorConfig
from navsim_io.splits import read_split
from tests.eval_world_fixtures import EGO_SPEED, LEAD_GAP_M, MAP_NAME, ORIGIN, SPEED_LIMIT, write_straight_dataset
from tests.io_fixtures import camera_rig


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("straight")
    frames = write_straight_dataset(root, bad_route_frame=5)
    data_split, scene_filter = read_split(root / "splits", "navtest")
    spec = LoaderSpec(root / "navsim_logs" / data_split, root / "sensor_blobs" / data_split, scene_filter,
                         root / "maps")
    return root, frames, spec


def test_world_from_a_scene_matches_the_log_and_map(dataset):
    root, frames, spec = dataset
    loader = spec.open()
    token = frames[3]["token"]
    world = build_world(loader.get_scene_from_token(token))
    ego_x = ORIGIN[0] - 40.0 + EGO_SPEED * 0.5 * 3
    np.testing.assert_allclose(world.ego_state, [ego_x, ORIGIN[1], 0, EGO_SPEED, 0, 0, 0, 0, 0, 0, 0])
    assert world.token == token and world.timestamp_us == frames[3]["timestamp"]
    assert world.route_lane_ids == ["101", "501", "201"] and world.speed_limit_mps == SPEED_LIMIT
    np.testing.assert_allclose(world.centerline[[0, -1], :2], [ORIGIN + (-100, 0), ORIGIN + (300, 0)])
    assert np.all(np.diff(world.centerline[:, 0]) >= 0)
    assert sorted((p.id, p.layer) for p in world.map_polygons) == [
        ("100", "roadblock"), ("101", "lane"), ("200", "roadblock"), ("201", "lane"), ("501", "lane_connector"),
        ("600", "intersection")]
    assert world.red_light_ids == [["501"]] * 11
    tracks = world.agents
    assert tracks.tokens == ["lead000000000001"] and tracks.types == ["vehicle"] and tracks.present.all()
    expected_x = ego_x + LEAD_GAP_M + EGO_SPEED * 0.5 * np.arange(11)
    np.testing.assert_allclose(tracks.boxes[:, 0, 0], expected_x)
    np.testing.assert_allclose(tracks.velocities[:, 0], [[EGO_SPEED, 0.0]] * 11)
    np.testing.assert_allclose(world.human_poses, [[EGO_SPEED * 0.5 * (k + 1), 0, 0] for k in range(8)], atol=1e-9)
    np.testing.assert_allclose(world.history_times_s, [-1.5, -1.0, -0.5])
    np.testing.assert_allclose(world.history_states[:, 0], ego_x - EGO_SPEED * np.array([1.5, 1.0, 0.5]))
    assert world.reference_poses.shape == (51, 3) and world.reference_times_s[-1] == pytest.approx(5.0)
    assert np.all(np.diff(world.reference_poses[:, 0]) >= 0)  # PDM-Closed follows the lane forwards


def test_boxes_and_velocities_are_rotated_into_the_global_frame(tmp_path):
    rig = camera_rig()
    frames = []
    for i in range(14):
        boxes, names, vels, tracks = [[10.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.3]], ["vehicle"], [[3.0, 1.0, 0.0]], ["car"]
        boxes.append([5.0, -1.0, 0.3, 0.5, 0.5, 1.0, 0.0])
        names.append("traffic_cone")
        vels.append([1.0, 1.0, 0.0])  # garbage velocity on a static object must be dropped
        tracks.append("cone")
        if i == 5:  # a pedestrian seen in the frame 2 frames after the current one (index 3)
            boxes.append([1.0, 1.0, 0.0, 0.5, 0.5, 1.8, 0.0])
            names.append("pedestrian")
            vels.append([0.0, 1.0, 0.0])
            tracks.append("ped")
        frames.append(make_frame(token=f"{i:016x}", log_name="log", timestamp=i * 500_000,
                                 ego_pose=(100.0, 200.0 + i, np.pi / 2), cameras=rig, map_location=MAP_NAME,
                                 roadblock_ids=["1"], boxes=boxes, box_names=names, box_velocities=vels,
                                 track_tokens=tracks))
    link_frames(frames)
    scene = Scene.from_scene_dict_list(frames, tmp_path, 4, 10, SensorConfig.build_no_sensors())
    tracks = agent_tracks(scene)
    assert tracks.tokens == ["car", "cone", "ped"] and tracks.types == ["vehicle", "traffic_cone", "pedestrian"]
    k = 0  # the current frame, ego at (100, 203) facing +y
    np.testing.assert_allclose(tracks.boxes[k, 0], [98.0, 213.0, np.pi / 2 + 0.3, 4.0, 2.0, 1.5])
    np.testing.assert_allclose(tracks.velocities[k, 0], [-1.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(tracks.velocities[:, 1], 0.0)
    np.testing.assert_allclose(tracks.boxes[2, 2, :2], [99.0, 206.0])
    assert tracks.present[:, 2].tolist() == [False, False, True] + [False] * 8


def test_route_correction_prepends_and_bridges_blocks(dataset):
    root, _, _ = dataset
    api = get_map_api(root / "maps", MAP_NAME)
    pose = np.array([ORIGIN[0] - 30.0, ORIGIN[1], 0.0])  # in lane 101 of roadblock 100
    off_route = correct_route(api, pose, load_route_blocks(api, ["200"], "t"))
    assert [b.id for b in off_route] == ["100", "510", "200"]  # backward search from the route to the ego
    gap = correct_route(api, pose, load_route_blocks(api, ["100", "200"], "t"))
    assert [b.id for b in gap] == ["100", "510", "200"]  # missing connector inserted
    with pytest.raises(ValueError, match="route roadblock id 999"):
        load_route_blocks(api, ["100", "999"], "t")


def test_parallel_build_reuses_rebuilds_stale_and_records_failures(dataset, tmp_path, monkeypatch):
    _, frames, spec = dataset
    cache = MetricCache(tmp_path / "cache", metric="v1.1")
    first = cb.build_metric_cache(spec, cache, tokens=[frames[3]["token"]], progress=False)
    assert (first.built, first.reused, first.failed) == (1, 0, {})
    report = cb.build_metric_cache(spec, cache, workers=2, progress=False, chunk_size=1)
    assert (report.built, report.reused) == (2, 1)
    assert list(report.failed) == [frames[5]["token"]] and "route roadblock id 999" in report.failed[frames[5]["token"]]
    cache.refresh()
    assert sorted(cache.tokens) == sorted(f["token"] for f in (frames[3], frames[4], frames[6]))
    info = json.loads((cache.root / mc.INFO_FILE).read_text())
    assert info["entries"] == 3 and info["metric"] == "v1.1" and info["version"] == mc.cache_version()
    with pytest.raises(KeyError, match="its build failed"):
        cache.load(frames[5]["token"])
    # Serial and parallel builds write identical worlds.
    serial = MetricCache(tmp_path / "serial", metric="v1.1")
    cb.build_metric_cache(spec, serial, workers=1, progress=False)
    serial.refresh()
    for token in serial.tokens:
        a, b = serial.load(token), cache.load(token)
        np.testing.assert_array_equal(a.reference_poses, b.reference_poses)
        np.testing.assert_array_equal(a.agents.boxes, b.agents.boxes)
    # A version change makes every entry stale: the next build redoes them instead of reusing them.
    monkeypatch.setattr(mc, "CACHE_FORMAT", mc.CACHE_FORMAT + 1)
    assert cb.build_metric_cache(spec, cache, progress=False).built == 3
    # A v2 evaluation never reads v1.1 references.
    v2 = MetricCache(tmp_path / "cache", metric="v2")
    assert not v2.is_current(frames[3]["token"])
    with pytest.raises(mc.MetricCacheVersionError, match="built for metric=v1.1"):
        v2.load(frames[3]["token"])


def test_red_light_connectors_beyond_the_map_square_keep_their_polygon(dataset, monkeypatch):
    _, frames, spec = dataset
    scene = spec.open().get_scene_from_token(frames[3]["token"])
    near_only = map_polygons
    monkeypatch.setattr("navsim_io.pdm.world_builder.map_polygons",
                        lambda api, state: [p for p in near_only(api, state) if p.id != "501"])
    world = build_world(scene, metric="v2")
    (light,) = [p for p in world.map_polygons if p.id == "501"]
    assert light.layer == "lane_connector" and light.polygon.area == pytest.approx(20.0 * 4.0, rel=1e-3)
    assert world.red_light_ids[0] == ["501"]
