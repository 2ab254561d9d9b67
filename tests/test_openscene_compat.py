"""Real-format compatibility: inputs shaped the way OpenScene's converter, NAVSIM's repo and nuPlan write them.

Nothing here uses the project's writers: log pickles are plain `pickle.dump`s of dicts built the way
`create_openscene_metadata.py` builds them (docs/data_format.md), PCDs are hand-written with mixed SIZE/TYPE,
split YAMLs are copies of NAVSIM's layout, and the map is a GeoPackage written with raw sqlite3 the way GDAL writes
nuPlan's files (lon/lat storage, `geom` column, extra columns, TEXT and INTEGER id columns; docs/map_format.md).
The readers, the scene layer, the dataset checker, the map API and the metric-cache builder must accept them and
give the right numbers.
"""

from __future__ import annotations

import json
import pickle
import sqlite3
import struct
import warnings
from pathlib import Path

import cv2
import numpy as np
import pyproj
import pytest
import shapely
from shapely.geometry import LineString, MultiPolygon, box

from navsim_io.dataset import LoaderSpec
from navsim_io.logs import read_log
from navsim_io.maps import MapFormatError, SemanticMapLayer, get_map_api
from navsim_io.pdm.cache_builder import build_metric_cache
from navsim_io.pdm.metric_cache import MetricCache
from navsim_io.pdm.scorer import score_proposals
from navsim_io.pdm.world_builder import build_world
from navsim_io.scene import SceneFilter, SceneLoader, SensorConfig
from navsim_io.sensors import read_pcd
from navsim_io.splits import read_split

from tools import check_dataset as check_dataset_tool

LOCATION = "us-nv-las-vegas-strip"
UTM = 32611
ORIGIN = np.array([664400.0, 3999400.0])  # Las Vegas strip, UTM 11N (devkit fixtures are around here)
LOG = "2021.05.12.22.00.38_veh-35_01008_01518"
CHANNELS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
NUM_FRAMES = 16
SPEED = 5.0  # m/s along +x of the map
START_X = 5.0  # ego x (map-local) at frame 0


def _token(i: int) -> str:
    return f"{0xA1B2C3D4E5F60000 + i:016x}"


# ----------------------------------------------------------------------------------------------- the log pickle

def _quaternion_wxyz(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def _cams(i: int) -> dict:
    cams = {}
    for k, channel in enumerate(CHANNELS):
        yaw = k * np.pi / 4
        c, s = np.cos(yaw), np.sin(yaw)
        rotation = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])  # optical frame in ego
        entry = dict(
            data_path=f"{LOG}/{channel}/{i:04d}c{k}5a0e2b9d1f.jpg",
            sensor2lidar_rotation=rotation,
            sensor2lidar_translation=np.array([1.5 * c, 1.5 * s, 1.6]),
            cam_intrinsic=np.array([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]]),
            distortion=np.array([-0.356, 0.172, -0.00134, -0.00088, -0.0459]),
        )
        if k % 2:  # float32 calibration where a converter run stored single precision
            entry = {key: (v.astype(np.float32) if isinstance(v, np.ndarray) else v) for key, v in entry.items()}
        cams[channel] = entry
    return dict(reversed(list(cams.items())))  # DB order, not CAMERA_CHANNELS order


def _anns(i: int, ego_yaw: float) -> dict:
    """Boxes as the converter writes them: ego-frame centres, yaw = box yaw - ego yaw NOT wrapped."""
    if i % 5 == 4:  # a frame without boxes: np.array([]) names are float64 of shape (0,)
        return dict(gt_boxes=np.concatenate([np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 1))], axis=1),
                    gt_names=np.array([]), gt_velocity_3d=np.array([]).reshape(-1, 3),
                    instance_tokens=[], track_tokens=[])
    lead_global_yaw = 3.0  # stored as 3.0 - ego yaw + 2 pi: outside [-pi, pi], as the converter can leave it
    names = ["vehicle", "traffic_cone"]
    return dict(
        gt_boxes=np.array([[12.0, 0.5, 0.8, 4.6, 1.9, 1.7, lead_global_yaw - ego_yaw + 2 * np.pi],
                           [8.0, -3.0, 0.3, 0.4, 0.4, 0.9, -7.0]]),
        gt_names=np.array(names, dtype=object) if i % 2 else np.array(names),
        gt_velocity_3d=np.array([[4.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=np.float32 if i % 3 else np.float64),
        instance_tokens=[f"{i:04d}aa11bb22cc33", f"{i:04d}dd44ee55ff66"],
        track_tokens=["7d6b0e4a1c2f5e31", "0c1d2e3f40516273"],
    )


def openscene_frames(with_anns: bool = True, route: list[str] | None = None) -> list[dict]:
    """One log's frames exactly as create_openscene_metadata.py assembles them."""
    route = ["100", "300", "200"] if route is None else route
    frames = []
    yaw = 0.0
    for i in range(NUM_FRAMES):
        x, y = ORIGIN[0] + START_X + SPEED * 0.5 * i, ORIGIN[1]
        q = _quaternion_wxyz(yaw)
        can_bus = np.array([x, y, 0.9, *q, 0.1, 0.0, 0.0, SPEED, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        command = np.zeros(4, dtype=int)
        command[1] = 1
        l2e = np.eye(4)
        l2e[:3, 3] = [1.5, 0.0, 1.8]
        e2g = np.eye(4)
        e2g[:3, 3] = can_bus[:3]
        info = {
            "token": _token(i),
            "frame_idx": i,
            "timestamp": 1620857889651124 + i * 500_000,
            "log_name": LOG,
            "log_token": "5c2d9f3e1a7b4c80",
            "scene_name": "log-0007-scene-0001",
            "scene_token": "9e5d1c3b7a2f4e60",
            "map_location": LOCATION,
            "roadblock_ids": list(route),
            "vehicle_name": "veh-35",
            "can_bus": can_bus,
            "lidar_path": f"{LOG}/MergedPointCloud/{i:04d}f3e2d1c0b9a8.pcd",
            "lidar2ego_translation": np.array([1.5, 0.0, 1.8]),
            "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
            "ego2global_translation": can_bus[:3],
            "ego2global_rotation": can_bus[3:7],
            "ego_dynamic_state": [SPEED, 0.0, 0.1, 0.0],
            "traffic_lights": [(301, i == 5), (999001, True)],  # an off-route red light is ignored
            "driving_command": command,
            "cams": _cams(i),
            "sample_prev": _token(i - 1) if i > 0 else None,
            "sample_next": _token(i + 1) if i < NUM_FRAMES - 1 else None,
            "ego2global": e2g,
            "lidar2ego": l2e,
            "lidar2global": e2g @ l2e,
        }
        anns = _anns(i, yaw)
        if with_anns:
            info["anns"] = anns
        frames.append(info)
    return frames


# ----------------------------------------------------------------------------------------------- sensor blobs

def write_real_pcd(path: Path, points: np.ndarray) -> None:
    """A merged-cloud PCD with the layout nuPlan may use: x y z intensity F4, ring U2, lidar_info U1, plus an
    extra field, comment lines and VIEWPOINT; DATA binary, trailing bytes after the point block."""
    n = points.shape[1]
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("timestamp", "<f8"),
                      ("ring", "<u2"), ("lidar_info", "u1")])
    records = np.zeros(n, dtype=dtype)
    for row, name in enumerate(("x", "y", "z", "intensity")):
        records[name] = points[row]
    records["ring"] = points[4].astype(np.uint16)
    records["lidar_info"] = points[5].astype(np.uint8)
    records["timestamp"] = 1.6e9
    header = ("# .PCD v0.7 - Point Cloud Data file format\n# merged by nuPlan\nVERSION 0.7\n"
              "FIELDS x y z intensity timestamp ring lidar_info\nSIZE 4 4 4 4 8 2 1\nTYPE F F F F F U U\n"
              f"COUNT 1 1 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(header.encode("ascii") + records.tobytes() + b"\x00" * 7)


def _cloud(i: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    n = 50 + i
    return np.stack([rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.uniform(-2, 3, n),
                     rng.uniform(0, 255, n).round(), rng.integers(0, 128, n), rng.integers(0, 5, n)]).astype(np.float32)


def write_sensors(blobs: Path, frames: list[dict]) -> None:
    image = np.zeros((18, 32, 3), dtype=np.uint8)
    image[:, :, 0] = 200  # red in RGB
    ok, jpg = cv2.imencode(".jpg", image[:, :, ::-1])
    assert ok
    for i, frame in enumerate(frames):
        for cam in frame["cams"].values():
            path = blobs / cam["data_path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(jpg.tobytes())
        write_real_pcd(blobs / frame["lidar_path"], _cloud(i))


def dump_like_numpy1(frames: list[dict], path: Path) -> None:
    """pickle.dump(HIGHEST_PROTOCOL) as the converter's numpy 1.x environment writes it: arrays reference
    numpy.core.numeric._frombuffer / numpy.core.multiarray._reconstruct (numpy 2 names them numpy._core.*)."""
    functions = [np._core.numeric._frombuffer, np._core.multiarray._reconstruct]
    modules = [f.__module__ for f in functions]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # the numpy.core shim warns while pickling
            for f, module in zip(functions, modules):
                f.__module__ = module.replace("numpy._core", "numpy.core")
            data = pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL)
    finally:
        for f, module in zip(functions, modules):
            f.__module__ = module
    assert b"numpy.core.numeric" in data and b"numpy._core" not in data
    path.write_bytes(data)


def write_openscene_tree(root: Path, split: str = "mini", with_anns: bool = True) -> list[dict]:
    frames = openscene_frames(with_anns)
    logs = root / "navsim_logs" / split
    logs.mkdir(parents=True)
    dump_like_numpy1(frames, logs / f"{LOG}.pkl")
    write_sensors(root / "sensor_blobs" / split, frames)
    return frames


# ----------------------------------------------------------------------------------------------- split YAMLs

def write_navsim_split(splits_dir: Path, name: str, log_names: list[str], tokens: list[str]) -> None:
    """Exactly NAVSIM's two-layer layout, with hydra defaults, _target_/_convert_, comments, trailing spaces."""
    (splits_dir / "scene_filter").mkdir(parents=True, exist_ok=True)
    (splits_dir / f"{name}.yaml").write_text(f"defaults:\n  - scene_filter: {name}\n\ndata_split: mini")
    body = ("_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\n\n"
            "num_history_frames: 4 # number of past frames, frames are at 2Hz\n"
            "num_future_frames: 10 # 10 = 5 seconds\nframe_interval: null\nhas_route: true\n\n"
            "max_scenes: null \nlog_names:\n" + "".join(f'  - "{n}"\n' for n in log_names)
            + "\ntokens:\n" + "".join(f' - "{t}"\n' for t in tokens))
    (splits_dir / "scene_filter" / f"{name}.yaml").write_text(body)


def test_navsim_split_yamls_read_unchanged(tmp_path):
    tokens = [_token(3), "1234567890123456", "00e0000000000000"]  # digit-only / exponent-like hex tokens
    write_navsim_split(tmp_path, "navmini", [LOG, "2021.06.08.12.54.54_veh-26_04262_04732"], tokens)
    data_split, scene_filter = read_split(tmp_path, "navmini")
    assert data_split == "mini"
    assert scene_filter.tokens == tokens and scene_filter.log_names[0] == LOG
    assert (scene_filter.num_history_frames, scene_filter.num_future_frames) == (4, 10)
    assert scene_filter.frame_interval == 14 and scene_filter.has_route and scene_filter.max_scenes is None
    # NAVSIM v2 two-stage filter: unquoted _convert_, quoted key, 17-char synthetic tokens
    (tmp_path / "navhard_two_stage.yaml").write_text(
        "defaults:\n- scene_filter: navhard_two_stage\ndata_split: test\nreactive_all_mapping:\n"
        "- - '00016f8b45c25a1d'\n  - '67bce1e28df25eaa'\n  - - - '0005b7348b80106e2'\n      - 'cfc3b4fce5ba4db5c'\n")
    (tmp_path / "scene_filter" / "navhard_two_stage.yaml").write_text(
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: all\nnum_history_frames: 4\n"
        "num_future_frames: 8\nframe_interval: 1\nhas_route: true\nmax_scenes: null\n"
        "include_synthetic_scenes: true\nlog_names:\n- '2021.05.25.14.16.10_veh-35_01100_01664'\n"
        "tokens:\n- '00016f8b45c25a1d'\n'reactive_synthetic_initial_tokens':\n- '0005b7348b80106e2'\n")
    data_split, scene_filter = read_split(tmp_path, "navhard_two_stage")
    assert data_split == "test" and scene_filter.frame_interval == 1 and scene_filter.include_synthetic_scenes
    assert scene_filter.reactive_synthetic_initial_tokens == ["0005b7348b80106e2"]


# ----------------------------------------------------------------------------------------------- PCD + log reading

def test_real_layout_pcd_reads_six_rows(tmp_path):
    points = _cloud(3)
    write_real_pcd(tmp_path / "a.pcd", points)
    out = read_pcd(tmp_path / "a.pcd")
    assert out.dtype == np.float32 and out.shape == (6, points.shape[1])
    np.testing.assert_array_equal(out, points)
    # ring as signed 1-byte and an 8-byte float x: still honoured from the header
    n = 4
    dtype = np.dtype([("x", "<f8"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1"), ("ring", "i1"),
                      ("lidar_info", "<u2")])
    rec = np.zeros(n, dtype=dtype)
    rec["x"], rec["intensity"], rec["ring"], rec["lidar_info"] = [1.5, -2.0, 3.0, 4.0], 255, -3, 4
    header = ("VERSION .7\nFIELDS x y z intensity ring lidar_info\nSIZE 8 4 4 1 1 2\nTYPE F F F U I U\n"
              f"COUNT 1 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary\n")
    (tmp_path / "b.pcd").write_bytes(header.encode() + rec.tobytes())
    out = read_pcd(tmp_path / "b.pcd")
    np.testing.assert_array_equal(out[0], [1.5, -2.0, 3.0, 4.0])
    assert out[3, 0] == 255 and out[4, 0] == -3 and out[5, 0] == 4


def test_openscene_pickle_reads_with_wrapped_yaw(tmp_path):
    write_openscene_tree(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy 1.x pickle loads without going through numpy's deprecated shim
        frames = read_log(tmp_path / "navsim_logs" / "mini" / f"{LOG}.pkl")
    assert len(frames) == NUM_FRAMES
    boxes = frames[0]["anns"]["gt_boxes"]
    assert np.all(np.abs(boxes[:, 6]) <= np.pi)
    np.testing.assert_allclose(boxes[:, 6], [3.0, -7.0 + 2 * np.pi])
    assert frames[4]["anns"]["gt_boxes"].shape == (0, 7)


def test_ego_yaw_from_tilted_quaternion_and_list_rotation(tmp_path):
    """Real ego quaternions carry pitch and roll; yaw must be pyquaternion's yaw_pitch_roll[0] = atan2(R10, R00).
    A list [w, x, y, z] (what NAVSIM's Quaternion(*q) also takes) is read like the ndarray."""
    frames = openscene_frames()
    yaw, pitch, roll = 0.7, 0.03, -0.02
    cy, sy, cp, sp, cr, sr = (np.cos(yaw / 2), np.sin(yaw / 2), np.cos(pitch / 2), np.sin(pitch / 2),
                              np.cos(roll / 2), np.sin(roll / 2))
    q = np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                  cr * cp * sy - sr * sp * cy])
    frames[3]["ego2global_rotation"] = q
    frames[2]["ego2global_rotation"] = [1.0, 0.0, 0.0, 0.0]
    logs = tmp_path / "logs"
    logs.mkdir()
    with open(logs / f"{LOG}.pkl", "wb") as f:
        pickle.dump(frames, f, protocol=pickle.HIGHEST_PROTOCOL)
    loader = SceneLoader(logs, tmp_path, SceneFilter(num_future_frames=0, has_route=False))
    scene = loader.get_scene_from_token(_token(3))
    w, x, y, z = q
    rotation_yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))  # atan2(R[1,0], R[0,0])
    assert rotation_yaw == pytest.approx(yaw, abs=1e-3)
    assert scene.frames[3].ego_status.ego_pose[2] == pytest.approx(rotation_yaw, abs=1e-12)
    assert scene.frames[2].ego_status.ego_pose[2] == 0.0


def test_private_test_log_without_anns(tmp_path):
    frames = openscene_frames(with_anns=False, route=[])
    logs = tmp_path / "navsim_logs" / "private_test_e2e"
    logs.mkdir(parents=True)
    with open(logs / f"{LOG}.pkl", "wb") as f:
        pickle.dump(frames, f, protocol=pickle.HIGHEST_PROTOCOL)
    loader = SceneLoader(logs, tmp_path / "sensor_blobs" / "private_test_e2e",
                         SceneFilter(num_history_frames=4, num_future_frames=0, has_route=False))
    assert loader.tokens[0] == _token(3) and len(loader) == NUM_FRAMES // 4
    scene = loader.get_scene_from_token(_token(3))
    assert all(f.annotations is None for f in scene.frames)


# ----------------------------------------------------------------------------------------------- the GeoPackage

_TO_LONLAT = pyproj.Transformer.from_crs(UTM, 4326, always_xy=True)


def _gp_blob(geometry, envelope: bool) -> bytes:
    """GeoPackage geometry as GDAL writes it (flags 0x03 + xy envelope) or minimal (flags 0x01)."""
    wkb = shapely.to_wkb(geometry, byte_order=1, flavor="iso", output_dimension=2)
    if not envelope:
        return b"GP\x00\x01" + struct.pack("<i", 4326) + wkb
    min_x, min_y, max_x, max_y = geometry.bounds
    return b"GP\x00\x03" + struct.pack("<i", 4326) + struct.pack("<4d", min_x, max_x, min_y, max_y) + wkb


def _lonlat(geometry):
    """Map-local metres -> UTM -> WGS84 lon/lat (the storage CRS of the real files)."""
    def to_lonlat(coords):
        lon, lat = _TO_LONLAT.transform(coords[:, 0] + ORIGIN[0], coords[:, 1] + ORIGIN[1])
        return np.column_stack([lon, lat])
    return shapely.transform(geometry, to_lonlat)


# Real-file schema (docs/map_format.md): declared types; id FKs are INTEGER in some tables and TEXT in others.
_LAYERS = {
    "lanes_polygons": ("POLYGON", [("lane_fid", "INTEGER"), ("lane_group_fid", "TEXT"), ("lane_index", "MEDIUMINT"),
                                   ("left_boundary_fid", "TEXT"), ("right_boundary_fid", "TEXT"),
                                   ("speed_limit_mps", "REAL"), ("lane_type_fid", "INTEGER"),
                                   ("creator_id", "TEXT"), ("name", "TEXT"), ("width", "REAL")]),
    "lane_connectors": ("LINESTRING", [("exit_lane_fid", "INTEGER"), ("entry_lane_fid", "INTEGER"),
                                       ("lane_group_connector_fid", "INTEGER"),
                                       ("traffic_light_stop_line_fids", "TEXT"), ("speed_limit_mps", "REAL"),
                                       ("intersection_fid", "INTEGER"), ("turn_type_fid", "INTEGER"),
                                       ("bulb_fids", "TEXT"), ("creator_id", "TEXT")]),
    "gen_lane_connectors_scaled_width_polygons": ("POLYGON", [("lane_connector_fid", "INTEGER"),
                                                              ("left_boundary_fid", "INTEGER"),
                                                              ("right_boundary_fid", "INTEGER"),
                                                              ("baseline_path_fid", "INTEGER")]),
    "baseline_paths": ("LINESTRING", [("lane_fid", "INTEGER"), ("lane_connector_fid", "INTEGER"),
                                      ("path_type_fid", "INTEGER"), ("dubins_node_fids", "TEXT")]),
    "boundaries": ("LINESTRING", [("boundary_type_fid", "INTEGER"), ("boundary_segment_fids", "TEXT")]),
    "lane_groups_polygons": ("POLYGON", [("left_boundary_fid", "INTEGER"), ("from_edge_fid", "INTEGER"),
                                         ("creator_id", "TEXT")]),
    "lane_group_connectors": ("POLYGON", [("from_lane_group_fid", "INTEGER"), ("to_lane_group_fid", "INTEGER"),
                                          ("intersection_fid", "INTEGER"), ("creator_id", "TEXT")]),
    "intersections": ("MULTIPOLYGON", [("intersection_type_fid", "INTEGER"), ("is_mini", "BOOLEAN")]),
    "stop_polygons": ("POLYGON", [("stop_polygon_type_fid", "INTEGER"), ("lane_connector_fids", "TEXT")]),
    "crosswalks": ("POLYGON", [("intersection_fids", "TEXT"), ("is_marked", "BOOLEAN")]),
    "walkways": ("POLYGON", [("creator_id", "TEXT")]),
    "carpark_areas": ("POLYGON", [("heading", "REAL")]),
    "generic_drivable_areas": ("POLYGON", [("creator_id", "TEXT")]),
    "road_segments": ("POLYGON", [("lane_group_fids", "TEXT")]),
    "traffic_lights": ("POINT", [("ori_mean_yaw", "REAL")]),
    "dubins_nodes": ("POINT", [("creator_id", "TEXT")]),
}


def _map_rows() -> dict[str, list[tuple]]:
    """(fid, geometry, *columns) per layer: lane group 100 (x 0..50) -> connector group 300 -> group 200 (60..110)."""
    return {
        "lane_groups_polygons": [(100, box(0, -2, 50, 2), 511, None, "creator"),
                                 (200, box(60, -2, 110, 2), 513, None, "creator")],
        "lanes_polygons": [(101, box(0, -2, 50, 2), 101, "100", 1, "511", "512", 13.41, 0, "c", "", 3.7),
                           (201, box(60, -2, 110, 2), 201, "200", 1, "513", "514", None, 0, "c", "", 3.7)],
        "lane_group_connectors": [(300, box(50, -2, 60, 2), 100, 200, 400, "creator")],
        "lane_connectors": [(301, LineString([(50, 0), (60, 0)]), 101, 201, 300, "701", 11.2, 400, 0, "", "c")],
        "gen_lane_connectors_scaled_width_polygons": [(3011, box(50, -2, 60, 2), 301, 515, 516, 803)],
        "baseline_paths": [(801, LineString([(0, 0), (25, 0), (50, 0)]), 101, None, 0, ""),
                           (802, LineString([(60, 0), (110, 0)]), 201, None, 0, ""),
                           (803, LineString([(50, 0), (55, 0), (60, 0)]), None, 301, 1, "")],
        "boundaries": [(511, LineString([(0, 2), (50, 2)]), 2, "1,2"), (512, LineString([(50, -2), (0, -2)]), 0, ""),
                       (513, LineString([(60, 2), (110, 2)]), 2, ""), (514, LineString([(60, -2), (110, -2)]), 0, ""),
                       (515, LineString([(50, 2), (60, 2)]), 3, ""), (516, LineString([(50, -2), (60, -2)]), 3, "")],
        "intersections": [(400, MultiPolygon([box(48, -4, 62, 4), box(48, 6, 52, 9)]), 0, 0)],
        "stop_polygons": [(701, box(49.5, -2, 50.5, 2), 2, "301")],
        "crosswalks": [(901, box(62, -2, 64, 2), "400", 1)],
        "walkways": [(902, box(0, 3, 110, 5), "c")],
        "carpark_areas": [(903, box(0, -20, 20, -10), 1.57)],
        "generic_drivable_areas": [],
        "road_segments": [(904, box(0, -2, 110, 2), "100,200")],
        "traffic_lights": [(905, shapely.Point(49, 3), 0.0)],
        "dubins_nodes": [],
    }


def write_nuplan_gpkg(path: Path, rows: dict[str, list[tuple]] | None = None, envelope: bool = True,
                      layers: dict | None = None) -> None:
    """A map.gpkg built with plain sqlite3 the way GDAL lays out nuPlan's files."""
    rows = _map_rows() if rows is None else rows
    layers = _LAYERS if layers is None else layers
    path.parent.mkdir(parents=True, exist_ok=True)
    db = sqlite3.connect(path)
    db.execute("PRAGMA application_id = 1196444487")
    db.execute("PRAGMA user_version = 10200")
    db.execute("CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER PRIMARY KEY, "
               "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, "
               "description TEXT)")
    db.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?,?,?,?,?,?)", [
        ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", None),
        ("Undefined geographic SRS", 0, "NONE", 0, "undefined", None),
        ("WGS 84 geodetic", 4326, "EPSG", 4326, pyproj.CRS.from_epsg(4326).to_wkt("WKT1_GDAL"), None)])
    db.execute("CREATE TABLE gpkg_contents (table_name TEXT PRIMARY KEY, data_type TEXT NOT NULL, identifier TEXT, "
               "description TEXT DEFAULT '', last_change DATETIME, min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, "
               "max_y DOUBLE, srs_id INTEGER)")
    db.execute("CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
               "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL)")
    db.execute("CREATE TABLE gpkg_ogr_contents (table_name TEXT PRIMARY KEY, feature_count INTEGER)")
    db.execute('CREATE TABLE "meta" ("fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "key" TEXT, "value" TEXT)')
    db.executemany('INSERT INTO "meta" (key, value) VALUES (?, ?)',
                   [("projectedCoordSystem", f"epsg:{UTM}"), ("geographicCoordSystem", "epsg:4326")])
    db.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES ('meta', 'attributes', 'meta')")
    for name, (geometry_type, columns) in layers.items():
        declared = "".join(f', "{c}" {t}' for c, t in columns)
        db.execute(f'CREATE TABLE "{name}" ("fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "geom" {geometry_type}'
                   f'{declared})')
        db.execute("INSERT INTO gpkg_contents VALUES (?, 'features', ?, '', '2021-01-01T00:00:00Z', NULL, NULL, "
                   "NULL, NULL, 4326)", (name, name))
        db.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, 4326, 0, 0)", (name, geometry_type))
        db.execute(f'CREATE VIRTUAL TABLE "rtree_{name}_geom" USING rtree(id, minx, maxx, miny, maxy)')
        marks = ",".join("?" * (2 + len(columns)))
        db.executemany(f'INSERT INTO "{name}" VALUES ({marks})',
                       [(r[0], _gp_blob(_lonlat(r[1]), envelope), *r[2:]) for r in rows.get(name, [])])
    db.commit()
    db.close()


REAL_VERSIONS = {"sg-one-north": "9.17.1964", "us-ma-boston": "9.12.1817",
                 "us-nv-las-vegas-strip": "9.15.1915", "us-pa-pittsburgh-hazelwood": "9.17.1937"}
SHAPES = {"sg-one-north": [21070, 28060], "us-ma-boston": [20380, 28730],
          "us-nv-las-vegas-strip": [69820, 30120], "us-pa-pittsburgh-hazelwood": [22760, 23090]}


def write_maps_root(root: Path) -> Path:
    """nuplan-maps-v1.0.json with per-location version + raster layer metadata, real version folder names."""
    meta = {}
    for location, version in REAL_VERSIONS.items():
        matrix = [[10.0, 0.0, 0.0, -1.0e5], [0.0, -10.0, 0.0, 4.0e6], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
        meta[location] = {"version": version, "layers": {
            "Intensity": {"shape": SHAPES[location], "transform_matrix": matrix},
            "drivable_area": {"transform_matrix": matrix},
            "drivable_area_distance_px": {"transform_matrix": matrix}}}
    root.mkdir(parents=True, exist_ok=True)
    (root / "nuplan-maps-v1.0.json").write_text(json.dumps(meta, indent=2))
    (root / ".maplocks").mkdir()
    write_nuplan_gpkg(root / LOCATION / REAL_VERSIONS[LOCATION] / "map.gpkg")
    for location in REAL_VERSIONS:
        if location != LOCATION:  # other locations present as downloaded, but their content is not read here
            (root / location / REAL_VERSIONS[location]).mkdir(parents=True)
            (root / location / REAL_VERSIONS[location] / "map.gpkg").write_bytes(b"")
    return root


@pytest.mark.parametrize("envelope", [True, False])
def test_real_gpkg_map_api(tmp_path, envelope):
    root = tmp_path / "maps"
    write_maps_root(root)
    if not envelope:
        write_nuplan_gpkg(root / LOCATION / REAL_VERSIONS[LOCATION] / "map.gpkg.tmp", envelope=False)
        (root / LOCATION / REAL_VERSIONS[LOCATION] / "map.gpkg.tmp").replace(
            root / LOCATION / REAL_VERSIONS[LOCATION] / "map.gpkg")
    api = get_map_api(root, LOCATION)
    lane = api.get_map_object("101", SemanticMapLayer.LANE)
    # lon/lat storage reprojected back to UTM to well under 1 cm
    np.testing.assert_allclose(lane.baseline_path[:, :2], ORIGIN + [[0, 0], [25, 0], [50, 0]], atol=5e-3)
    np.testing.assert_allclose(lane.baseline_path[:, 2], 0.0, atol=1e-6)
    assert lane.speed_limit_mps == pytest.approx(13.41)
    assert api.get_map_object("201", SemanticMapLayer.LANE).speed_limit_mps is None
    assert lane.parent.id == "100" and lane.get_roadblock_id() == "100"  # TEXT '100' FK
    assert lane.left_boundary.length == pytest.approx(50.0, abs=1e-2)
    connector = api.get_map_object(301, SemanticMapLayer.LANE_CONNECTOR)
    assert [e.id for e in lane.outgoing_edges] == ["301"]
    assert [e.id for e in connector.outgoing_edges] == ["201"] and connector.parent.id == "300"
    assert connector.has_traffic_lights() and [s.id for s in connector.stop_lines] == ["701"]
    assert connector.polygon.area == pytest.approx(40.0, rel=1e-4)
    roadblock = api.get_map_object("100", SemanticMapLayer.ROADBLOCK)
    assert [c.id for c in roadblock.outgoing_edges] == ["300"]
    assert [e.id for e in api.get_map_object("300", SemanticMapLayer.ROADBLOCK_CONNECTOR).interior_edges] == ["301"]
    near = api.get_proximal_map_objects(ORIGIN + [55, 0], 3.0, [SemanticMapLayer.LANE_CONNECTOR,
                                                                SemanticMapLayer.INTERSECTION,
                                                                SemanticMapLayer.LANE])
    assert [o.id for o in near[SemanticMapLayer.LANE_CONNECTOR]] == ["301"]
    assert [o.id for o in near[SemanticMapLayer.INTERSECTION]] == ["400"]
    assert sorted(o.id for o in near[SemanticMapLayer.LANE]) == []
    assert api.is_in_layer(ORIGIN + [10, -15], SemanticMapLayer.CARPARK_AREA)
    assert api.is_in_layer(ORIGIN + [80, 0], SemanticMapLayer.DRIVABLE_AREA)


def test_real_gpkg_null_stop_line_text_and_float_ids(tmp_path):
    """docs/map_format.md: real connectors without lights may hold NULL traffic_light_stop_line_fids; ids read back
    as REAL (501.0) still resolve."""
    rows = _map_rows()
    connector = list(rows["lane_connectors"][0])
    connector[5] = None
    rows["lane_connectors"] = [tuple(connector)]
    rows["lane_group_connectors"] = [(300, box(50, -2, 60, 2), 100.0, 200.0, 400.0, "creator")]
    layers = dict(_LAYERS)
    layers["lane_group_connectors"] = ("POLYGON", [("from_lane_group_fid", "REAL"), ("to_lane_group_fid", "REAL"),
                                                   ("intersection_fid", "REAL"), ("creator_id", "TEXT")])
    root = write_maps_root(tmp_path / "maps")
    gpkg = root / LOCATION / REAL_VERSIONS[LOCATION] / "null.gpkg"
    write_nuplan_gpkg(gpkg, rows, layers=layers)
    db = sqlite3.connect(gpkg)
    assert db.execute("SELECT typeof(from_lane_group_fid) FROM lane_group_connectors").fetchone() == ("real",)
    db.close()
    (root / LOCATION / REAL_VERSIONS[LOCATION] / "null.gpkg").replace(
        root / LOCATION / REAL_VERSIONS[LOCATION] / "map.gpkg")
    api = get_map_api(root, LOCATION)
    lane_connector = api.get_map_object("301", SemanticMapLayer.LANE_CONNECTOR)
    assert not lane_connector.has_traffic_lights() and api.get_traffic_light_lane_connectors() == []
    with pytest.raises(MapFormatError, match="traffic_light_stop_line_fids"):
        lane_connector.stop_lines
    block_connector = api.get_map_object("300", SemanticMapLayer.ROADBLOCK_CONNECTOR)
    assert [b.id for b in block_connector.incoming_edges] == ["100"]
    assert [b.id for b in block_connector.outgoing_edges] == ["200"]


# ----------------------------------------------------------------------------------------------- end to end

@pytest.fixture(scope="module")
def real_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("openscene")
    frames = write_openscene_tree(root)
    write_maps_root(root / "maps")
    write_navsim_split(root / "splits", "navmini", [LOG], [_token(3), _token(17)])
    return root, frames


def test_scene_loader_on_openscene_tree(real_tree):
    root, frames = real_tree
    _, scene_filter = read_split(root / "splits", "navmini")
    loader = SceneLoader(root / "navsim_logs" / "mini", root / "sensor_blobs" / "mini", scene_filter,
                         SensorConfig.build_all_sensors(include=[3]), maps_root=root / "maps")
    assert loader.tokens == [_token(3)]
    scene = loader.get_scene_from_token(_token(3))
    meta = scene.scene_metadata
    assert (meta.log_name, meta.map_name, meta.scene_token) == (LOG, LOCATION, "9e5d1c3b7a2f4e60")
    future = scene.get_future_trajectory(8).poses
    np.testing.assert_allclose(future[:, 0], SPEED * 0.5 * np.arange(1, 9), atol=1e-9)
    np.testing.assert_allclose(future[:, 1:], 0.0, atol=1e-9)
    current = scene.frames[3]
    assert current.ego_status.ego_pose[0] == pytest.approx(ORIGIN[0] + START_X + 7.5)
    assert current.traffic_lights[0] == (301, False) and scene.frames[5].traffic_lights[0] == (301, True)
    assert current.cameras.cam_f0.image.shape == (18, 32, 3) and current.cameras.cam_f0.image[0, 0, 0] > 150
    assert current.cameras.cam_l0.intrinsics.shape == (3, 3)
    np.testing.assert_array_equal(current.lidar.lidar_pc, _cloud(3))
    assert scene.frames[2].lidar.lidar_pc is None
    agent_input = loader.get_agent_input_from_token(_token(3))
    np.testing.assert_allclose(np.stack([s.ego_pose for s in agent_input.ego_statuses])[:, 0],
                               [-7.5, -5.0, -2.5, 0.0], atol=1e-5)
    assert agent_input.ego_statuses[-1].driving_command.tolist() == [0, 1, 0, 0]
    np.testing.assert_allclose(agent_input.ego_statuses[-1].ego_velocity, [SPEED, 0.0])
    from_scene = scene.get_agent_input()
    np.testing.assert_allclose(np.stack([s.ego_pose for s in from_scene.ego_statuses]),
                               np.stack([s.ego_pose for s in agent_input.ego_statuses]), atol=1e-5)


def test_check_dataset_on_openscene_tree(real_tree):
    root, _ = real_tree
    options = check_dataset_tool.parse_args([
        f"data_root={root}", f"maps_root={root / 'maps'}", f"splits_dir={root / 'splits'}", "split=navmini",
        "sensors=all", "frames=history", f"exp_root={root / 'exp'}"])
    rows, summary = check_dataset_tool.check_dataset(options)
    by_token = {r["token"]: r for r in rows}
    assert by_token[_token(3)]["status"] == "ok", by_token[_token(3)]["problems"]
    assert by_token[_token(17)]["status"] == "missing_token"
    assert summary["ok"] == 1 and summary["corrupt_files"] == 0 and summary["missing_files"] == 0


def test_metric_cache_world_from_real_formats(real_tree):
    root, _ = real_tree
    scene_filter = SceneFilter(frame_interval=1, tokens=[_token(3)])
    loader = SceneLoader(root / "navsim_logs" / "mini", root / "sensor_blobs" / "mini", scene_filter,
                         maps_root=root / "maps")
    world = build_world(loader.get_scene_from_token(_token(3)), with_reference=False)
    assert world.route_lane_ids == ["101", "301", "201"]
    assert world.speed_limit_mps == pytest.approx(13.41)
    np.testing.assert_allclose(world.centerline[0, :2], ORIGIN, atol=5e-3)
    np.testing.assert_allclose(world.centerline[-1, :2], ORIGIN + [110, 0], atol=5e-3)
    # frame 5 (index 2 from the current frame 3) has connector 301 red; the off-route light is dropped
    assert world.red_light_ids[:4] == [[], [], ["301"], []]
    layers = {(p.layer, p.id) for p in world.map_polygons}
    assert {("roadblock", "100"), ("lane", "101"), ("lane_connector", "301"), ("intersection", "400"),
            ("carpark_area", "903")} <= layers
    agents = world.agents
    assert agents.types == ["vehicle", "traffic_cone"]
    ego_x = ORIGIN[0] + START_X + 7.5
    np.testing.assert_allclose(agents.boxes[0, 0, :3], [ego_x + 12.0, ORIGIN[1] + 0.5, 3.0])
    np.testing.assert_allclose(agents.boxes[0, 1, 2], -7.0 + 2 * np.pi)
    np.testing.assert_allclose(agents.velocities[0, 0], [4.0, 0.0])
    # frame 4 (sighting 1) has no boxes: nothing present there
    assert not agents.present[1].any() and agents.present[0].all()


def test_metric_cache_build_and_score_on_real_formats(real_tree, tmp_path):
    """The split's metric cache builds from the real-format tree (PDM-Closed reference included), round-trips
    (the MultiPolygon intersection too), and the logged future scores as a perfect drive."""
    root, _ = real_tree
    spec = LoaderSpec(root / "navsim_logs" / "mini", root / "sensor_blobs" / "mini",
                      SceneFilter(frame_interval=1, tokens=[_token(3)]), root / "maps")
    cache = MetricCache(tmp_path / "cache", metric="v2")
    report = build_metric_cache(spec, cache, progress=False)
    assert (report.built, report.failed) == (1, {})
    world = cache.load(_token(3))
    intersection = next(p.polygon for p in world.map_polygons if p.id == "400")
    assert intersection.geom_type == "MultiPolygon" and intersection.area == pytest.approx(124.0, rel=1e-4)
    assert world.reference_poses is not None and world.red_light_ids[2] == ["301"]
    human = spec.open().get_scene_from_token(_token(3)).get_future_trajectory(8).poses
    scores = score_proposals(world, human[None], metric="v2")[0]
    assert scores["drivable_area_compliance"] == 1.0 and scores["traffic_light_compliance"] == 1.0
    assert scores["no_at_fault_collisions"] == 1.0 and scores["score"] == pytest.approx(1.0)


def test_navsim_environment_variables_with_tilde(real_tree, monkeypatch):
    """A user's NAVSIM setup: OPENSCENE_DATA_ROOT / NUPLAN_MAPS_ROOT (written with ~) and NAVSIM's split folder;
    no path arguments. The checker and a Scene's map both resolve through the variables."""
    root, _ = real_tree
    monkeypatch.setenv("HOME", str(root.parent))
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", f"~/{root.name}")
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", f"~/{root.name}/maps")
    monkeypatch.setenv("NAVSIM_EXP_ROOT", f"~/{root.name}/exp")
    options = check_dataset_tool.parse_args([f"splits_dir={root / 'splits'}", "split=navmini", "sensors=lidar_pc"])
    rows, summary = check_dataset_tool.check_dataset(options)
    assert summary["ok"] == 1 and summary["map_note"] == f"maps: {root / 'maps'}"
    loader = SceneLoader(root / "navsim_logs" / "mini", root / "sensor_blobs" / "mini",
                         SceneFilter(tokens=[_token(3)], frame_interval=1))
    scene = loader.get_scene_from_token(_token(3))
    assert scene.map_api.gpkg_path == root / "maps" / LOCATION / REAL_VERSIONS[LOCATION] / "map.gpkg"
