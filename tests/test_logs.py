"""Log pickles: writer/reader round trip, make_frame consistency, and every kind of bad input named precisely."""

import copy
import datetime
import pickle
import re

import numpy as np
import pytest
from io_fixtures import assert_same, build_log_frames, camera_rig

from navsim_io.geometry import wrap_angle, yaw_from_quaternion
from navsim_io.logs import (
    CAMERA_CHANNELS,
    FRAME_KEYS,
    DuplicateTokenError,
    LogFormatError,
    make_frame,
    read_log,
    register_tokens,
    validate_frame,
    write_log,
)

LOG = "2021.05.12.22.00.38_veh-35_01008_01518"


@pytest.fixture()
def frames():
    return build_log_frames(LOG, 6)


def _dump_raw(path, frames):
    """Pickle without the writer's validation, to produce bad files."""
    with open(path, "wb") as f:
        pickle.dump(frames, f, protocol=pickle.HIGHEST_PROTOCOL)


def test_round_trip_identical_except_wrapped_yaw(tmp_path, frames):
    path = tmp_path / f"{LOG}.pkl"
    original = copy.deepcopy(frames)
    write_log(path, frames)
    back = read_log(path)
    raw_yaw = np.concatenate([f["anns"]["gt_boxes"][:, 6] for f in original])
    assert np.abs(raw_yaw).max() > np.pi  # the fixture really has unwrapped yaw
    for f in original:
        f["anns"]["gt_boxes"][:, 6] = wrap_angle(f["anns"]["gt_boxes"][:, 6])
    assert_same(original, back, "frames")
    read_yaw = np.concatenate([f["anns"]["gt_boxes"][:, 6] for f in back])
    assert np.all(np.abs(read_yaw) <= np.pi)
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write left no temporary file


def test_make_frame_is_consistent_and_complete():
    rig = camera_rig()
    frame = make_frame(token="a" * 16, log_name=LOG, timestamp=123, ego_pose=(10.0, -4.0, 2.5),
                       ego_velocity=(3.0, 0.5), ego_acceleration=(0.25, -0.5), cameras=rig,
                       map_location="sg-one-north", roadblock_ids=["7"], driving_command=2,
                       boxes=[[1, 2, 0.5, 4, 2, 1.5, 0.3]], box_names=["vehicle"], box_velocities=[[1, 0, 0]],
                       track_tokens=["t1"], traffic_lights=[(5, True)], ego_z=0.4, yaw_rate=0.2)
    assert set(frame) == set(FRAME_KEYS)
    validate_frame(frame, LOG, 0, complete=True)
    assert yaw_from_quaternion(frame["ego2global_rotation"]) == pytest.approx(2.5)
    c, s = np.cos(2.5), np.sin(2.5)
    np.testing.assert_allclose(frame["ego2global"][:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(frame["ego2global"][:3, 3], [10.0, -4.0, 0.4])
    np.testing.assert_allclose(frame["lidar2global"], frame["ego2global"])  # lidar2ego = identity
    np.testing.assert_allclose(frame["can_bus"][:7], np.r_[frame["ego2global_translation"],
                                                           frame["ego2global_rotation"]])
    np.testing.assert_allclose(frame["can_bus"][7:16], [0.25, -0.5, 0, 3.0, 0.5, 0, 0, 0, 0.2])
    assert frame["ego_dynamic_state"] == [3.0, 0.5, 0.25, -0.5]
    assert frame["driving_command"].tolist() == [0, 0, 1, 0] and frame["driving_command"].dtype == np.int64
    assert frame["cams"]["CAM_L2"]["data_path"] == f"{LOG}/CAM_L2/{'a' * 16}.jpg"
    assert frame["lidar_path"] == f"{LOG}/MergedPointCloud/{'a' * 16}.pcd"
    assert frame["lidar2ego_rotation"] == [1.0, 0.0, 0.0, 0.0]
    assert frame["anns"]["gt_names"].dtype.kind == "U" and len(frame["anns"]["instance_tokens"][0]) == 16
    assert frame["traffic_lights"] == [(5, True)]


def test_make_frame_requires_all_cameras():
    rig = camera_rig()
    del rig["CAM_B0"]
    with pytest.raises(ValueError, match=r"token tok: calibration missing for camera\(s\) \['CAM_B0'\]"):
        make_frame(token="tok", log_name=LOG, timestamp=0, ego_pose=(0, 0, 0), cameras=rig, map_location="x")


def test_truncated_pickle_names_file(tmp_path, frames):
    path = tmp_path / f"{LOG}.pkl"
    write_log(path, frames)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(LogFormatError, match=re.escape(str(path)) + r": not a readable log pickle.*truncated"):
        read_log(path)


def test_missing_key_names_log_frame_token_field(tmp_path, frames):
    del frames[2]["ego2global_rotation"]
    path = tmp_path / f"{LOG}.pkl"
    _dump_raw(path, frames)
    expected = f"{path}: log {LOG}, frame 2 token {frames[2]['token']}: field 'ego2global_rotation' is missing"
    with pytest.raises(LogFormatError, match=re.escape(expected)):
        read_log(path)


@pytest.mark.parametrize("mutate, field, problem", [
    (lambda f: f["anns"].__setitem__("gt_boxes", f["anns"]["gt_boxes"].astype(np.int64)),
     "anns.gt_boxes", "expected float ndarray of shape (None, 7), got ndarray int64"),
    (lambda f: f["cams"]["CAM_F0"].__setitem__("cam_intrinsic", np.eye(3, 4)),
     "cams.CAM_F0.cam_intrinsic", "expected float ndarray of shape (3, 3), got ndarray float64 shape (3, 4)"),
    (lambda f: f.__setitem__("ego2global_translation", np.zeros(2)),
     "ego2global_translation", "shape (2,)"),
    (lambda f: f.__setitem__("driving_command", np.array([0.0, 1.0, 0.0, 0.0])),
     "driving_command", "expected int ndarray of shape (4,), got ndarray float64"),
    (lambda f: f.__setitem__("driving_command", np.array([1, 1, 0, 0])), "driving_command", "must be one-hot"),
    (lambda f: f.__setitem__("roadblock_ids", [1001]), "roadblock_ids", "expected list of str"),
    (lambda f: f.__setitem__("ego_dynamic_state", [1.0, 2.0]), "ego_dynamic_state", "expected list of 4 floats"),
    (lambda f: f.__setitem__("traffic_lights", [(3, "red")]), "traffic_lights", "entry 0 expected"),
    (lambda f: f["anns"]["track_tokens"].pop(), "anns.track_tokens", "has 2 entries but gt_boxes has 3"),
    (lambda f: f["cams"].pop("CAM_R2"), "cams.CAM_R2", "is missing"),
    (lambda f: f.__setitem__("ego2global_rotation", np.array([1.0, 1.0, 0.0, 0.0])), "ego2global_rotation",
     "is not a unit quaternion"),
    (lambda f: f.__setitem__("can_bus", np.full(18, np.nan)), "can_bus", "non-finite"),
    # every numeric field must be finite, whether stored as a list (real data) or as an ndarray
    (lambda f: f.__setitem__("ego_dynamic_state", [float("inf"), 0.0, 0.0, 0.0]), "ego_dynamic_state",
     "contains non-finite values ([inf, 0.0, 0.0, 0.0])"),
    (lambda f: f.__setitem__("ego_dynamic_state", np.array([1.0, np.nan, 0.0, 0.0])), "ego_dynamic_state",
     "contains non-finite values"),
    (lambda f: f.__setitem__("lidar2ego_rotation", [1.0, 0.0, float("nan"), 0.0]), "lidar2ego_rotation",
     "contains non-finite values"),
    (lambda f: f.__setitem__("ego2global_rotation", [float("nan"), 0.0, 0.0, 1.0]), "ego2global_rotation",
     "contains non-finite values"),
    (lambda f: f["ego2global"].__setitem__((1, 3), np.inf), "ego2global", "1 of 16, first at index (1, 3) = inf"),
    (lambda f: f["anns"]["gt_boxes"].__setitem__((2, 4), np.nan), "anns.gt_boxes", "first at index (2, 4) = nan"),
    (lambda f: f["anns"]["gt_velocity_3d"].__setitem__((0, 0), -np.inf), "anns.gt_velocity_3d", "non-finite"),
    (lambda f: f["cams"]["CAM_L1"]["distortion"].__setitem__(0, np.nan), "cams.CAM_L1.distortion", "non-finite"),
])
def test_bad_field_is_named(tmp_path, frames, mutate, field, problem):
    mutate(frames[4])
    path = tmp_path / f"{LOG}.pkl"
    _dump_raw(path, frames)
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    message = str(info.value)
    assert message.startswith(f"{path}: log {LOG}, frame 4 token {frames[4]['token']}: field '{field}'"), message
    assert problem in message


def test_first_bad_field_is_reported(tmp_path, frames):
    frames[1]["timestamp"] = "late"
    frames[3]["token"] = 7
    _dump_raw(tmp_path / "x.pkl", frames)
    with pytest.raises(LogFormatError, match=r"frame 1 token .*field 'timestamp' expected int"):
        read_log(tmp_path / "x.pkl")


def test_not_a_list_and_duplicate_tokens_and_foreign_objects(tmp_path, frames):
    _dump_raw(tmp_path / "a.pkl", {"frames": frames})
    with pytest.raises(LogFormatError, match=r"a\.pkl: expected a list of frame dicts, got dict"):
        read_log(tmp_path / "a.pkl")
    frames[3]["token"] = frames[1]["token"]
    _dump_raw(tmp_path / "b.pkl", frames)
    with pytest.raises(LogFormatError, match=r"b\.pkl: log b, frame 3 token .*duplicates"):
        read_log(tmp_path / "b.pkl")
    frames[3]["extra"] = datetime.date(2021, 1, 1)
    _dump_raw(tmp_path / "c.pkl", frames)
    with pytest.raises(LogFormatError, match=r"c\.pkl: .*refusing to load global datetime\.date"):
        read_log(tmp_path / "c.pkl")


@pytest.mark.parametrize("offset", [-1, 0, -500_000])
def test_timestamps_must_increase_strictly(tmp_path, frames, offset):
    frames[3]["timestamp"] = frames[2]["timestamp"] + offset
    path = tmp_path / f"{LOG}.pkl"
    _dump_raw(path, frames)
    expected = (f"{path}: log {LOG}, frame 3 token {frames[3]['token']}: field 'timestamp' {frames[3]['timestamp']} "
                f"is not after frame 2's {frames[2]['timestamp']}")
    with pytest.raises(LogFormatError, match=re.escape(expected)):
        read_log(path)


def test_register_tokens_names_both_files_and_counts(frames):
    seen: dict[str, str] = {}
    register_tokens(seen, frames, "/d/a.pkl")
    assert seen == {f["token"]: "/d/a.pkl" for f in frames}
    register_tokens(seen, [{"token": "fresh"}], "/d/b.pkl")  # new tokens: fine
    again = [{"token": "x0"}, {"token": frames[4]["token"]}, {"token": frames[1]["token"]}]
    with pytest.raises(DuplicateTokenError, match=re.escape(
            f"/d/c.pkl: frame 1 token {frames[4]['token']}: field 'token' is also a frame token of /d/a.pkl "
            "(2 of this log's 3 tokens are in earlier logs)")):
        register_tokens(seen, again, "/d/c.pkl")
    assert "x0" not in seen  # a refused log records nothing
    assert issubclass(DuplicateTokenError, LogFormatError)


def test_reader_accepts_real_data_variants(tmp_path, frames):
    """float32 arrays, object-dtype names, ndarray short vectors, no anns, no NAVSIM-unused keys: all readable."""
    f = frames[0]
    f["can_bus"] = f["can_bus"].astype(np.float32)
    f["cams"]["CAM_F0"]["cam_intrinsic"] = f["cams"]["CAM_F0"]["cam_intrinsic"].astype(np.float32)
    f["anns"]["gt_names"] = f["anns"]["gt_names"].astype(object)
    f["ego_dynamic_state"] = np.asarray(f["ego_dynamic_state"])
    f["traffic_lights"] = [("42", np.bool_(True))]
    del frames[1]["anns"], frames[1]["vehicle_name"], frames[1]["lidar2global"]
    _dump_raw(tmp_path / f"{LOG}.pkl", frames)
    back = read_log(tmp_path / f"{LOG}.pkl")
    assert "anns" not in back[1] and back[0]["can_bus"].dtype == np.float32


def test_writer_is_strict_about_reference_dtypes_and_keys(tmp_path, frames):
    frames[2]["can_bus"] = frames[2]["can_bus"].astype(np.float32)
    with pytest.raises(LogFormatError, match=r"frame 2 token .*field 'can_bus' expected float64 ndarray"):
        write_log(tmp_path / f"{LOG}.pkl", frames)
    frames[2]["can_bus"] = frames[2]["can_bus"].astype(np.float64)
    del frames[5]["sample_next"]
    with pytest.raises(LogFormatError, match=r"frame 5 token .*field 'sample_next' is missing"):
        write_log(tmp_path / f"{LOG}.pkl", frames)
    assert not (tmp_path / f"{LOG}.pkl").exists()


def test_link_frames_sets_neighbours(frames):
    assert frames[0]["sample_prev"] is None and frames[-1]["sample_next"] is None
    assert [f["sample_next"] for f in frames[:-1]] == [f["token"] for f in frames[1:]]
    assert [f["sample_prev"] for f in frames[1:]] == [f["token"] for f in frames[:-1]]
    assert sorted(frames[0]["cams"]) == sorted(CAMERA_CHANNELS)
