"""Scenes: NAVSIM windowing, trajectories and agent inputs against hand-computed poses, lazy sensors and map."""

import re
import sys
import types

import numpy as np
import pytest
from io_fixtures import camera_rig, write_dataset

from navsim_io.logs import DuplicateTokenError, link_frames, make_frame, write_log
from navsim_io.scene import (
    Annotations,
    SceneFilter,
    SceneFilterError,
    SceneLoader,
    SensorConfig,
    Trajectory,
    TrajectorySampling,
    filter_scenes,
)
from navsim_io.sensors import PCDFormatError, SensorFileError

HALF_PI = np.pi / 2
# Global poses of a log that turns and translates; frame 2 is the current frame of a 3-history / 3-future scene.
POSES = [(10.0, 10.0, HALF_PI), (10.0, 15.0, HALF_PI), (10.0, 20.0, HALF_PI),
         (10.0, 25.0, HALF_PI + 0.1), (7.0, 20.0, np.pi), (10.0, 20.0, -HALF_PI - 0.2)]
# The same poses relative to frame 2, computed by hand: subtract (10, 20), rotate by -pi/2 (x' = dy, y' = -dx),
# subtract and wrap the heading.
HISTORY_EXPECTED = [(-10.0, 0.0, 0.0), (-5.0, 0.0, 0.0), (0.0, 0.0, 0.0)]
FUTURE_EXPECTED = [(5.0, 0.0, 0.1), (0.0, 3.0, HALF_PI), (0.0, 0.0, np.pi - 0.2)]


def _hand_log(tmp_path, log_name="2021.06.01.00.00.00_veh-01_00000_00001"):
    frames = [make_frame(token=f"{i:016x}", log_name=log_name, timestamp=i * 500_000, ego_pose=pose,
                         ego_velocity=(i + 1.0, -0.5 * i), ego_acceleration=(0.1 * i, 0.2), cameras=camera_rig(),
                         map_location="us-ma-boston", roadblock_ids=["9"], driving_command=i % 4)
              for i, pose in enumerate(POSES)]
    link_frames(frames)
    write_log(tmp_path / "logs" / f"{log_name}.pkl", frames)
    scene_filter = SceneFilter(num_history_frames=3, num_future_frames=3)
    return SceneLoader(tmp_path / "logs", tmp_path / "blobs", scene_filter), frames


def test_future_and_history_trajectory_hand_computed(tmp_path):
    loader, frames = _hand_log(tmp_path)
    assert loader.tokens == [frames[2]["token"]]
    scene = loader.get_scene_from_token(frames[2]["token"])
    np.testing.assert_allclose(scene.frames[4].ego_status.ego_pose, POSES[4], atol=1e-12)
    assert scene.frames[4].ego_status.in_global_frame
    future = scene.get_future_trajectory()
    np.testing.assert_allclose(future.poses, FUTURE_EXPECTED, atol=1e-9)
    assert future.poses.dtype == np.float64 and future.trajectory_sampling.num_poses == 3
    assert future.trajectory_sampling.interval_length == 0.5 and future.trajectory_sampling.time_horizon == 1.5
    np.testing.assert_allclose(scene.get_future_trajectory(2).poses, FUTURE_EXPECTED[:2], atol=1e-9)
    np.testing.assert_allclose(scene.get_history_trajectory().poses, HISTORY_EXPECTED, atol=1e-9)
    with pytest.raises(ValueError, match="has 3 future frames, 4 requested"):
        scene.get_future_trajectory(4)
    meta = scene.scene_metadata
    assert (meta.log_name, meta.map_name, meta.initial_token, meta.scene_token) == (
        frames[2]["log_name"], "us-ma-boston", frames[2]["token"], frames[2]["scene_token"])
    assert (meta.num_history_frames, meta.num_future_frames) == (3, 3)


def test_future_trajectory_general_rotation(tmp_path):
    # Current pose (1, 2, pi/6); the next pose is (2, 1) ahead-left in the ego frame with heading +0.3:
    # global = (1 + 2 cos30 - sin30, 2 + 2 sin30 + cos30) = (2.2320508, 3.8660254).
    poses = [(1.0, 2.0, np.pi / 6), (2.2320508075688772, 3.8660254037844384, np.pi / 6 + 0.3)]
    frames = [make_frame(token=f"t{i}", log_name="L", timestamp=i, ego_pose=p, cameras=camera_rig(),
                         map_location="sg-one-north", roadblock_ids=["1"]) for i, p in enumerate(poses)]
    link_frames(frames)
    write_log(tmp_path / "L.pkl", frames)
    loader = SceneLoader(tmp_path, tmp_path, SceneFilter(num_history_frames=1, num_future_frames=1))
    future = loader.get_scene_from_token("t0").get_future_trajectory()
    np.testing.assert_allclose(future.poses, [[2.0, 1.0, 0.3]], atol=1e-9)


def test_agent_input_hand_computed(tmp_path):
    loader, frames = _hand_log(tmp_path)
    token = frames[2]["token"]
    from_scene = loader.get_scene_from_token(token).get_agent_input()
    direct = loader.get_agent_input_from_token(token)
    for agent_input, dtype in ((from_scene, np.float64), (direct, np.float32)):
        assert len(agent_input.ego_statuses) == len(agent_input.cameras) == len(agent_input.lidars) == 3
        for i, status in enumerate(agent_input.ego_statuses):
            assert status.ego_pose.dtype == dtype and not status.in_global_frame
            np.testing.assert_allclose(status.ego_pose, HISTORY_EXPECTED[i], atol=1e-6)
            # velocity / acceleration stay in each frame's own body frame, unrotated
            np.testing.assert_array_equal(status.ego_velocity, np.float32([i + 1.0, -0.5 * i]))
            np.testing.assert_array_equal(status.ego_acceleration, np.float32([0.1 * i, 0.2]))
            assert status.ego_velocity.dtype == np.float32
            assert status.driving_command.tolist() == np.eye(4, dtype=int)[i % 4].tolist()
        assert agent_input.cameras[0].cam_f0.image is None and agent_input.lidars[-1].lidar_pc is None


@pytest.mark.parametrize("kwargs, expected_frames", [
    ({}, {0: [3], 1: [3]}),                                   # frame_interval None -> 14: one window per log
    ({"frame_interval": 1}, {0: [3, 4, 5, 6, 7, 8, 9], 1: [3, 4, 5, 6, 7, 8, 9]}),
    ({"frame_interval": 5}, {0: [3, 8], 1: [3, 8]}),          # start 10 would need 24 frames
    ({"frame_interval": 1, "max_scenes": 9}, {0: [3, 4, 5, 6, 7, 8, 9], 1: [3, 4]}),
    ({"frame_interval": 1, "log_names": ["LOG1"]}, {1: [3, 4, 5, 6, 7, 8, 9]}),
    ({"frame_interval": 1, "tokens": ["T0:4", "T1:9", "ffffffffffffffff"]}, {0: [4], 1: [9]}),
    ({"frame_interval": 1, "num_history_frames": 2, "num_future_frames": 17}, {0: [1, 2], 1: [1, 2]}),
])
def test_windowing_matches_navsim(tmp_path, kwargs, expected_frames):
    logs = write_dataset(tmp_path, num_logs=2, num_frames=20)
    names = list(logs)
    kwargs = dict(kwargs)
    if "log_names" in kwargs:
        kwargs["log_names"] = [names[1]]
    if "tokens" in kwargs:
        kwargs["tokens"] = [logs[names[int(t[1])]][int(t[3:])]["token"] if t.startswith("T") else t
                            for t in kwargs["tokens"]]
    loader = SceneLoader(tmp_path / "navsim_logs" / "mini", tmp_path / "sensor_blobs" / "mini", SceneFilter(**kwargs))
    expected = [logs[names[k]][i]["token"] for k, idx in expected_frames.items() for i in idx]
    assert loader.tokens == expected
    assert loader.get_tokens_list_per_log() == {names[k]: [logs[names[k]][i]["token"] for i in idx]
                                                for k, idx in expected_frames.items()}
    assert len(loader) == len(expected)


def test_has_route_drops_windows_whose_current_frame_has_no_route(tmp_path):
    logs = write_dataset(tmp_path, num_logs=1, num_frames=20, route_free=(5, 8, 0))
    frames = next(iter(logs.values()))
    with_route = filter_scenes(logs, SceneFilter(frame_interval=1))
    assert list(with_route) == [frames[i]["token"] for i in (3, 4, 6, 7, 9)]  # frame 0 is history only: kept
    without = filter_scenes(logs, SceneFilter(frame_interval=1, has_route=False))
    assert list(without) == [frames[i]["token"] for i in range(3, 10)]
    assert without[frames[5]["token"]] == (next(iter(logs)), 2)


def test_sensors_load_only_as_configured(tmp_path):
    logs = write_dataset(tmp_path, num_logs=1, num_frames=14, sensors=True, image_hw=(36, 64), num_points=100)
    frames = next(iter(logs.values()))
    config = SensorConfig.build_no_sensors()
    config.cam_f0, config.lidar_pc = [3], True
    loader = SceneLoader(tmp_path / "navsim_logs/mini", tmp_path / "sensor_blobs/mini", SceneFilter(), config)
    scene = loader.get_scene_from_token(frames[3]["token"])
    cam = scene.frames[3].cameras.cam_f0
    assert cam.image.shape == (36, 64, 3) and cam.image.dtype == np.uint8
    np.testing.assert_array_equal(cam.intrinsics, frames[3]["cams"]["CAM_F0"]["cam_intrinsic"])
    assert str(cam.camera_path) == frames[3]["cams"]["CAM_F0"]["data_path"]
    assert scene.frames[2].cameras.cam_f0.image is None and scene.frames[2].cameras.cam_f0.intrinsics is None
    assert all(f.cameras.cam_b0.image is None for f in scene.frames)
    assert all(f.lidar.lidar_pc.shape == (6, 100) for f in scene.frames)  # True = every frame, future included
    agent_input = loader.get_agent_input_from_token(frames[3]["token"])
    assert agent_input.cameras[3].cam_f0.image is not None and agent_input.cameras[0].cam_f0.image is None
    assert len(agent_input.lidars) == 4 and all(lidar.lidar_pc is not None for lidar in agent_input.lidars)


def test_missing_or_broken_sensor_names_file_token_channel(tmp_path):
    logs = write_dataset(tmp_path, num_logs=1, num_frames=14, sensors=True, image_hw=(36, 64), num_points=10)
    frames = next(iter(logs.values()))
    blobs = tmp_path / "sensor_blobs" / "mini"
    image = blobs / frames[1]["cams"]["CAM_L0"]["data_path"]
    image.unlink()
    token = frames[3]["token"]
    loader = SceneLoader(tmp_path / "navsim_logs/mini", blobs, SceneFilter(),
                         SensorConfig.build_all_sensors(include=[0, 1, 2, 3]))
    expected = f"{image}: missing camera image (token {frames[1]['token']}, channel CAM_L0)"
    with pytest.raises(SensorFileError, match=re.escape(expected)):
        loader.get_scene_from_token(token)
    with pytest.raises(SensorFileError, match=re.escape(expected)):
        loader.get_agent_input_from_token(token)
    lidar_only = SensorConfig.build_no_sensors()
    lidar_only.lidar_pc = [2]
    cloud = blobs / frames[2]["lidar_path"]
    cloud.write_bytes(cloud.read_bytes()[:-10])
    loader = SceneLoader(tmp_path / "navsim_logs/mini", blobs, SceneFilter(), lidar_only)
    with pytest.raises(PCDFormatError, match=re.escape(f"token {frames[2]['token']}, channel MergedPointCloud: "
                                                       f"{cloud}: PCD point block truncated")):
        loader.get_scene_from_token(token)
    cloud.unlink()
    with pytest.raises(SensorFileError, match=re.escape(f"{cloud}: missing point cloud (token {frames[2]['token']}")):
        loader.get_agent_input_from_token(token)


def test_map_api_is_lazy_and_cached(tmp_path, monkeypatch):
    calls = []
    fake = types.ModuleType("navsim_io.maps")
    fake.get_map_api = lambda root, name: calls.append((root, name)) or f"map:{name}"
    monkeypatch.setitem(sys.modules, "navsim_io.maps", fake)
    loader, frames = _hand_log(tmp_path)
    loader.maps_root = tmp_path / "maps"
    scene = loader.get_scene_from_token(frames[2]["token"])
    assert calls == []
    assert scene.map_api == "map:us-ma-boston" and scene.map_api == "map:us-ma-boston"
    assert calls == [(tmp_path / "maps", "us-ma-boston")]


def test_sensor_config_helpers():
    config = SensorConfig.build_all_sensors(include=[1, 3])
    assert config.get_sensors_at_iteration(0) == []
    assert config.get_sensors_at_iteration(3) == ["cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1",
                                                  "cam_r2", "cam_b0", "lidar_pc"]
    assert SensorConfig.build_no_sensors().get_sensors_at_iteration(0) == []
    assert SensorConfig.build_all_sensors().get_sensors_at_iteration(13) == config.get_sensors_at_iteration(1)


def test_dataclass_validation():
    with pytest.raises(ValueError, match="Trajectory has 7 poses, its sampling says 8"):
        Trajectory(np.zeros((7, 3)))
    with pytest.raises(ValueError, match=r"shape \(num_poses, 3\)"):
        Trajectory(np.zeros((8, 2)))
    assert TrajectorySampling(num_poses=10, interval_length=0.1).time_horizon == pytest.approx(1.0)
    assert TrajectorySampling(time_horizon=4, interval_length=0.5).num_poses == 8
    with pytest.raises(ValueError, match="inconsistent"):
        TrajectorySampling(num_poses=8, time_horizon=3, interval_length=0.5)
    with pytest.raises(ValueError, match="boxes 2, names 1"):
        Annotations(np.zeros((2, 7)), np.array(["vehicle"]), np.zeros((2, 3)), ["a", "b"], ["a", "b"])
    assert SceneFilter().frame_interval == 14 and SceneFilter().num_frames == 14
    with pytest.raises(ValueError, match="num_history_frames must be >= 1"):
        SceneFilter(num_history_frames=0)
    with pytest.raises(ValueError, match="not supported"):
        SceneLoader(".", ".", SceneFilter(include_synthetic_scenes=True))


def test_loader_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="log directory does not exist"):
        SceneLoader(tmp_path / "nope", tmp_path, SceneFilter())
    loader, _ = _hand_log(tmp_path)
    with pytest.raises(KeyError, match="token 0000000000000001 is not a scene of"):
        loader.get_scene_from_token("0000000000000001")


def test_map_api_with_a_real_maps_root_and_pickling(tmp_path):
    import pickle

    from test_maps import build_fixture_layers

    from navsim_io.maps import MapAPI, SemanticMapLayer
    from navsim_io.maps.writer import write_maps_root

    write_maps_root(tmp_path / "maps", {"us-nv-las-vegas-strip": build_fixture_layers()})
    write_dataset(tmp_path, num_logs=1, num_frames=14)
    loader = SceneLoader(tmp_path / "navsim_logs/mini", tmp_path / "sensor_blobs/mini", SceneFilter(),
                         maps_root=tmp_path / "maps")
    scene = loader.get_scene_from_token(loader.tokens[0])
    assert isinstance(scene.map_api, MapAPI)
    assert scene.map_api.get_map_object("100", SemanticMapLayer.ROADBLOCK).id == "100"
    clone = pickle.loads(pickle.dumps(scene))
    assert "map_api" not in clone.__dict__ and clone.frames[3].token == scene.frames[3].token
    assert clone.map_api.get_map_object("510", SemanticMapLayer.ROADBLOCK_CONNECTOR).id == "510"


@pytest.mark.parametrize("kwargs, message", [
    ({"num_history_frames": "four"}, "SceneFilter.num_history_frames must be an int, got str 'four'"),
    ({"num_history_frames": True}, "SceneFilter.num_history_frames must be an int, got bool True"),
    ({"num_future_frames": 2.5}, "SceneFilter.num_future_frames must be an int, got float 2.5"),
    ({"num_future_frames": -1}, "SceneFilter.num_future_frames must be >= 0, got -1"),
    ({"frame_interval": "1"}, "SceneFilter.frame_interval must be an int or null, got str '1'"),
    ({"has_route": 1}, "SceneFilter.has_route must be true or false, got int 1"),
    ({"max_scenes": 0}, "SceneFilter.max_scenes must be >= 1, got 0"),
    ({"log_names": "log_a"}, "SceneFilter.log_names must be a list of strings or null, got str 'log_a'"),
    ({"tokens": ["a", None]}, "SceneFilter.tokens must be a list of strings; entry 1 is NoneType None"),
    ({"include_synthetic_scenes": "no"}, "SceneFilter.include_synthetic_scenes must be true or false"),
    ({"all_mapping": {"a": "b"}}, "SceneFilter.all_mapping must be a list or null, got dict"),
])
def test_scene_filter_types_are_checked_and_the_field_named(kwargs, message):
    with pytest.raises(SceneFilterError, match=re.escape(message)) as info:
        SceneFilter(**kwargs)
    assert info.value.field == next(iter(kwargs))
    assert isinstance(info.value, ValueError)


def test_scene_filter_accepts_numpy_scalars_and_tuples():
    scene_filter = SceneFilter(num_history_frames=np.int64(2), has_route=np.bool_(False), tokens=("a", "b"))
    assert type(scene_filter.num_history_frames) is int and scene_filter.has_route is False
    assert scene_filter.frame_interval == 12 and scene_filter.tokens == ("a", "b")


def test_a_token_in_two_logs_is_refused_naming_both_files(tmp_path):
    logs = write_dataset(tmp_path, num_logs=1, num_frames=14)
    folder = tmp_path / "navsim_logs" / "mini"
    original = folder / f"{next(iter(logs))}.pkl"
    copy = folder / "2099.01.01.00.00.00_veh-99_00000_00001.pkl"  # sorted after the original
    copy.write_bytes(original.read_bytes())
    token = next(iter(logs.values()))[0]["token"]
    with pytest.raises(DuplicateTokenError, match=re.escape(
            f"{copy}: frame 0 token {token}: field 'token' is also a frame token of {original} "
            "(14 of this log's 14 tokens are in earlier logs)")):
        SceneLoader(folder, tmp_path, SceneFilter())
    # a filter that names only one of the two logs reads only that one: no clash
    assert len(SceneLoader(folder, tmp_path, SceneFilter(log_names=[copy.stem]))) == 1
    frames = next(iter(logs.values()))
    with pytest.raises(DuplicateTokenError, match=f"scene token {frames[3]['token']} is the current frame of a "
                                                  "window in log a and in log b"):
        filter_scenes({"a": frames, "b": frames}, SceneFilter())


def test_max_scenes_budget_across_logs_keeps_the_filter(tmp_path):
    write_dataset(tmp_path, num_logs=3, num_frames=20)
    scene_filter = SceneFilter(frame_interval=1, max_scenes=9, tokens=None)
    loader = SceneLoader(tmp_path / "navsim_logs" / "mini", tmp_path, scene_filter)
    assert len(loader) == 9 and loader.scene_filter is scene_filter and scene_filter.max_scenes == 9
