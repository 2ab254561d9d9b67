"""The fault table: every bad input the project's readers refuse, with the error class and what the message says.

One row per fault. Its builder writes a valid file with the project's own writers (`write_log`, `write_pcd`,
`write_jpeg`, `write_split`, plain YAML text for configs), applies one targeted corruption and returns the call that
must fail plus the names the message must contain (file, log, frame index, token). The test checks the error class,
that every fragment is in the message and, for hostile inputs, that nothing was executed.

Readers covered: log pickles (`navsim_io.logs.read_log`, the scene loader's cross-log token check), sensor blobs
(`read_jpeg`, `read_pcd`, and through the scene loader), split YAMLs (`read_split`), `SceneFilter`, tool configs
(`read_yaml`, `load_yaml`, `parse_tool_args`, overrides, option checks). A new reader joins by adding rows.
"""

from __future__ import annotations

import builtins
import os
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from io_fixtures import build_log_frames, write_dataset

from navsim_io.config import (
    ConfigError,
    load_yaml,
    parse_tool_args,
    read_yaml,
    validate_options,
)
from navsim_io.logs import DuplicateTokenError, LogFormatError, read_log, write_log
from navsim_io.scene import (
    SceneFilter,
    SceneFilterError,
    SceneLoader,
    SensorConfig,
    filter_scenes,
)
from navsim_io.sensors import (
    PCDFormatError,
    SensorFileError,
    read_jpeg,
    read_pcd,
    write_jpeg,
    write_pcd,
)
from navsim_io.splits import SplitFormatError, read_split, write_split

LOG = "2021.05.12.22.00.38_veh-35_01008_01518"
BAD = 4  # the frame a frame-level corruption is applied to


@dataclass(frozen=True)
class Fault:
    """build(tmp_path) -> (the call that must fail, names for the fragments: file, log, index, token, ...)."""

    id: str
    build: Callable[[Path], tuple[Callable[[], object], dict]]
    error: type[BaseException]
    fragments: tuple[str, ...]
    must_not_exist: str | None = None  # a context key: a path that a hostile input would have created


# ----------------------------------------------------------------------------------------------------- logs

def _valid_log(tmp_path: Path, name: str = LOG) -> Path:
    path = tmp_path / f"{name}.pkl"
    write_log(path, build_log_frames(name, 6))
    return path


def _load_own(path: Path):
    with open(path, "rb") as f:  # our own file, just written: plain pickle is fine here
        return pickle.load(f)


def _dump(path: Path, obj) -> None:
    path.write_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _log_bytes(corrupt: Callable[[bytes], bytes]):
    def build(tmp_path):
        path = _valid_log(tmp_path)
        path.write_bytes(corrupt(path.read_bytes()))
        return (lambda: read_log(path)), {"file": path}
    return build


def _log_frames(mutate: Callable[[list], object], index: int = BAD):
    """Rewrite the valid log after `mutate(frames)`; the context names frame `index`."""
    def build(tmp_path):
        path = _valid_log(tmp_path)
        frames = _load_own(path)
        mutate(frames)
        _dump(path, frames)
        token = frames[index].get("token", "?") if isinstance(frames, list) and isinstance(frames[index], dict) else "?"
        return (lambda: read_log(path)), {"file": path, "log": LOG, "index": index, "token": token}
    return build


def _set(field_path: str, value):
    """A mutation setting frames[BAD][a][b]... = value (value may be a function of the old value)."""
    keys = field_path.split(".")

    def mutate(frames):
        node = frames[BAD]
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value(node[keys[-1]]) if callable(value) else value
    return mutate


def _with_nan(index, fill=np.nan):
    def corrupt(array):
        array = np.array(array, dtype=np.float64)
        array[index] = fill
        return array
    return corrupt


def _frame_fault(id_, field_path, value, problem, error=LogFormatError):
    where = f"{{file}}: log {{log}}, frame {{index}} token {{token}}: field '{field_path}'"
    return Fault(id_, _log_frames(_set(field_path, value)), error, (where, problem))


class _MakeDir:
    """Unpickling this object calls os.mkdir(marker): it must never happen."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.mkdir, (self.marker,)


class _Eval:
    def __init__(self, marker):
        self.code = f"__import__('os').mkdir({str(marker)!r})"

    def __reduce__(self):
        return builtins.eval, (self.code,)


def _hostile_log(make, top_level: bool):
    def build(tmp_path):
        path = _valid_log(tmp_path)
        marker = tmp_path / "pwned"
        frames = _load_own(path)
        if top_level:
            frames = make(marker)
        else:
            frames[2]["extra"] = make(marker)
        _dump(path, frames)
        return (lambda: read_log(path)), {"file": path, "marker": marker}
    return build


def _loader_duplicates(tmp_path):
    """Two logs whose names end alike: the fixture derives tokens from the last 4 characters, so they collide."""
    folder = tmp_path / "logs"
    first, second = (folder / f"{name}.pkl" for name in ("2021.01.01.00.00.00_veh-01_00000_0001",
                                                         "2021.02.02.00.00.00_veh-02_00000_0001"))
    for path in (first, second):
        write_log(path, build_log_frames(path.stem, 20))
    token = _load_own(first)[0]["token"]
    return (lambda: SceneLoader(folder, tmp_path, SceneFilter())), {"first": first, "second": second, "token": token}


def _filter_scenes_duplicates(tmp_path):
    frames = build_log_frames(LOG, 14)
    logs = {"log_a": frames, "log_b": [dict(f) for f in frames]}
    return (lambda: filter_scenes(logs, SceneFilter())), {"token": frames[3]["token"]}


LOG_FAULTS = [
    # the file itself
    Fault("log/truncated", _log_bytes(lambda b: b[: len(b) // 2]), LogFormatError,
          ("{file}: not a readable log pickle", "truncated")),
    Fault("log/garbage", _log_bytes(lambda b: b"this is not a pickle at all\n" * 3), LogFormatError,
          ("{file}: not a readable log pickle",)),
    Fault("log/empty-file", _log_bytes(lambda b: b""), LogFormatError, ("{file}: not a readable log pickle",)),
    Fault("log/bit-flip-opcode", _log_bytes(lambda b: b[:2] + b"\xff" + b[3:]), LogFormatError,
          ("{file}: not a readable log pickle",)),
    Fault("log/malicious-reduce-in-frame", _hostile_log(_MakeDir, top_level=False), LogFormatError,
          ("{file}: not a readable log pickle", "refusing to load global", "mkdir"), must_not_exist="marker"),
    Fault("log/malicious-reduce-top-level", _hostile_log(_MakeDir, top_level=True), LogFormatError,
          ("{file}: not a readable log pickle", "refusing to load global"), must_not_exist="marker"),
    Fault("log/malicious-builtins-eval", _hostile_log(_Eval, top_level=False), LogFormatError,
          ("{file}: not a readable log pickle", "refusing to load global builtins.eval"), must_not_exist="marker"),
    Fault("log/not-a-list", _log_bytes(lambda b: pickle.dumps({"frames": []})), LogFormatError,
          ("{file}: expected a list of frame dicts, got dict",)),
    Fault("log/frame-not-a-dict", _log_frames(lambda f: f.__setitem__(BAD, ["token", "x"])), LogFormatError,
          ("{file}: log {log}, frame 4 token ?: expected a frame dict, got list",)),
    # schema: presence and types
    Fault("log/missing-field", _log_frames(lambda f: f[BAD].pop("ego2global_rotation")), LogFormatError,
          ("{file}: log {log}, frame {index} token {token}: field 'ego2global_rotation' is missing",)),
    Fault("log/missing-camera", _log_frames(lambda f: f[BAD]["cams"].pop("CAM_R2")), LogFormatError,
          ("frame {index} token {token}: field 'cams.CAM_R2' is missing",)),
    Fault("log/missing-anns-key", _log_frames(lambda f: f[BAD]["anns"].pop("gt_velocity_3d")), LogFormatError,
          ("frame {index} token {token}: field 'anns.gt_velocity_3d' is missing",)),
    _frame_fault("log/int-boxes", "anns.gt_boxes", lambda v: v.astype(np.int64), "expected float ndarray"),
    _frame_fault("log/boxes-wrong-shape", "anns.gt_boxes", np.zeros((3, 6)), "shape (3, 6)"),
    _frame_fault("log/token-not-str", "token", 7, "expected str, got int 7"),
    _frame_fault("log/timestamp-not-int", "timestamp", "late", "expected int, got str"),
    _frame_fault("log/timestamp-float", "timestamp", 1.6e15, "expected int, got float"),
    _frame_fault("log/roadblock-ids-not-str", "roadblock_ids", [1001], "expected list of str"),
    _frame_fault("log/dynamic-state-short", "ego_dynamic_state", [1.0, 2.0], "expected list of 4 floats"),
    _frame_fault("log/dynamic-state-str", "ego_dynamic_state", [1.0, "fast", 0.0, 0.0], "expected list of 4 floats"),
    _frame_fault("log/traffic-light-bad", "traffic_lights", [(3, "red")], "entry 0 expected"),
    _frame_fault("log/command-not-one-hot", "driving_command", np.array([1, 1, 0, 0]), "must be one-hot"),
    _frame_fault("log/command-float", "driving_command", np.array([0.0, 1.0, 0.0, 0.0]), "expected int ndarray"),
    _frame_fault("log/quaternion-not-unit", "ego2global_rotation", np.array([1.0, 1.0, 0.0, 0.0]),
                 "is not a unit quaternion"),
    Fault("log/track-tokens-count", _log_frames(lambda f: f[BAD]["anns"]["track_tokens"].pop()), LogFormatError,
          ("frame {index} token {token}: field 'anns.track_tokens' has 2 entries but gt_boxes has 3",)),
    # finiteness of every numeric field
    _frame_fault("log/inf-dynamic-state-list", "ego_dynamic_state", [np.inf, 0.0, 0.0, 0.0],
                 "contains non-finite values"),
    _frame_fault("log/nan-dynamic-state-list", "ego_dynamic_state", [5.0, 0.0, float("nan"), 0.0],
                 "contains non-finite values"),
    _frame_fault("log/nan-dynamic-state-array", "ego_dynamic_state", np.array([5.0, np.nan, 0.0, 0.0]),
                 "contains non-finite values"),
    _frame_fault("log/huge-int-dynamic-state", "ego_dynamic_state", [10 ** 400, 0, 0, 0],
                 "contains non-finite values"),
    _frame_fault("log/nan-ego2global", "ego2global", _with_nan((0, 3)), "contains non-finite values"),
    _frame_fault("log/inf-ego2global-translation", "ego2global_translation", _with_nan(1, np.inf),
                 "contains non-finite values"),
    _frame_fault("log/nan-quaternion-list", "ego2global_rotation", [float("nan"), 0.0, 0.0, 1.0],
                 "contains non-finite values"),
    _frame_fault("log/nan-quaternion-array", "ego2global_rotation", _with_nan(0), "contains non-finite values"),
    _frame_fault("log/inf-lidar2ego-rotation", "lidar2ego_rotation", [1.0, 0.0, 0.0, float("inf")],
                 "contains non-finite values"),
    _frame_fault("log/nan-lidar2ego", "lidar2ego", _with_nan((2, 2)), "contains non-finite values"),
    _frame_fault("log/nan-can-bus", "can_bus", _with_nan(10), "contains non-finite values"),
    _frame_fault("log/nan-boxes", "anns.gt_boxes", _with_nan((1, 0)), "first at index (1, 0)"),
    _frame_fault("log/inf-velocities", "anns.gt_velocity_3d", _with_nan((2, 1), -np.inf),
                 "contains non-finite values"),
    _frame_fault("log/nan-intrinsics", "cams.CAM_F0.cam_intrinsic", _with_nan((0, 0)), "contains non-finite values"),
    _frame_fault("log/inf-extrinsics", "cams.CAM_B0.sensor2lidar_translation", _with_nan(2, np.inf),
                 "contains non-finite values"),
    # order and uniqueness
    Fault("log/timestamp-backwards",
          _log_frames(lambda f: f[BAD].__setitem__("timestamp", f[BAD - 1]["timestamp"] - 1)), LogFormatError,
          ("{file}: log {log}, frame {index} token {token}: field 'timestamp'", "is not after frame 3's",
           "strictly increasing")),
    Fault("log/timestamp-repeated",
          _log_frames(lambda f: f[BAD].__setitem__("timestamp", f[BAD - 1]["timestamp"])), LogFormatError,
          ("frame {index} token {token}: field 'timestamp'", "is not after frame 3's")),
    Fault("log/duplicate-token-in-log", _log_frames(lambda f: f[BAD].__setitem__("token", f[1]["token"])),
          LogFormatError, ("{file}: log {log}, frame {index} token {token}: field 'token' duplicates",)),
    Fault("log/duplicate-tokens-across-logs", _loader_duplicates, DuplicateTokenError,
          ("{second}: frame 0 token {token}: field 'token' is also a frame token of {first}",
           "20 of this log's 20 tokens", "unique across a split")),
    Fault("log/duplicate-scene-token-filter-scenes", _filter_scenes_duplicates, DuplicateTokenError,
          ("scene token {token} is the current frame of a window in log log_a and in log log_b",)),
]


# ----------------------------------------------------------------------------------------------------- sensors

def _valid_pcd(tmp_path: Path, n: int = 10) -> Path:
    rng = np.random.default_rng(0)
    path = tmp_path / "cloud.pcd"
    write_pcd(path, rng.uniform(-5, 5, (6, n)).astype(np.float32))
    return path


def _pcd_header(old: str, new: str):
    def build(tmp_path):
        path = _valid_pcd(tmp_path)
        data = path.read_bytes()
        assert old.encode() in data, old
        path.write_bytes(data.replace(old.encode(), new.encode(), 1))
        return (lambda: read_pcd(path)), {"file": path}
    return build


def _pcd_bytes(corrupt: Callable[[bytes], bytes]):
    def build(tmp_path):
        path = _valid_pcd(tmp_path)
        path.write_bytes(corrupt(path.read_bytes()))
        return (lambda: read_pcd(path)), {"file": path}
    return build


def _jpeg_bytes(corrupt: Callable[[bytes], bytes]):
    def build(tmp_path):
        path = tmp_path / "image.jpg"
        write_jpeg(path, np.full((16, 24, 3), 128, np.uint8))
        path.write_bytes(corrupt(path.read_bytes()))
        return (lambda: read_jpeg(path)), {"file": path}
    return build


def _missing(reader, name):
    def build(tmp_path):
        path = tmp_path / name
        return (lambda: reader(path)), {"file": path}
    return build


def _loader_sensor(corrupt: str, channel: str):
    """A one-log dataset with sensors; frame 3's blob of `channel` is deleted or truncated; load scene 3."""
    def build(tmp_path):
        logs = write_dataset(tmp_path, num_logs=1, num_frames=14, sensors=True, image_hw=(18, 32), num_points=10,
                             channels=("CAM_F0",))
        frame = next(iter(logs.values()))[3]
        blobs = tmp_path / "sensor_blobs" / "mini"
        relative = frame["lidar_path"] if channel == "MergedPointCloud" else frame["cams"][channel]["data_path"]
        path = blobs / relative
        if corrupt == "delete":
            path.unlink()
        elif corrupt == "truncate":
            path.write_bytes(path.read_bytes()[:-5])
        else:
            path.write_bytes(b"garbage" * 10)
        config = SensorConfig.build_no_sensors()
        config.cam_f0, config.lidar_pc = [3], [3]
        loader = SceneLoader(tmp_path / "navsim_logs" / "mini", blobs, SceneFilter(), config)
        return (lambda: loader.get_scene_from_token(frame["token"])), {"file": path, "token": frame["token"],
                                                                        "channel": channel}
    return build


SENSOR_FAULTS = [
    Fault("jpeg/garbage", _jpeg_bytes(lambda b: b"\xff\xd8 definitely not a jpeg"), ValueError,
          ("{file}: not a decodable JPEG image",)),
    Fault("jpeg/empty-file", _jpeg_bytes(lambda b: b""), ValueError, ("{file}: not a decodable JPEG image (0 bytes)",)),
    Fault("jpeg/header-only", _jpeg_bytes(lambda b: b[:20]), ValueError, ("{file}: not a decodable JPEG image",)),
    Fault("jpeg/missing", _missing(read_jpeg, "absent.jpg"), FileNotFoundError, ("{file}",)),
    Fault("pcd/points-negative", _pcd_header("POINTS 10", "POINTS -7"), PCDFormatError,
          ("{file}: PCD header POINTS must be a non-negative integer, got -7",)),
    Fault("pcd/points-word", _pcd_header("POINTS 10", "POINTS lots"), PCDFormatError,
          ("{file}: PCD header POINTS must be a non-negative integer, got lots",)),
    Fault("pcd/points-fraction", _pcd_header("POINTS 10", "POINTS 10.0"), PCDFormatError,
          ("{file}: PCD header POINTS must be a non-negative integer, got 10.0",)),
    Fault("pcd/points-exponent", _pcd_header("POINTS 10", "POINTS 1e1"), PCDFormatError,
          ("{file}: PCD header POINTS must be a non-negative integer",)),
    Fault("pcd/points-no-value", _pcd_header("POINTS 10", "POINTS"), PCDFormatError,
          ("{file}: PCD header POINTS must have 1 value, got none",)),
    Fault("pcd/points-two-values", _pcd_header("POINTS 10", "POINTS 10 10"), PCDFormatError,
          ("{file}: PCD header POINTS must have 1 value, got 10 10",)),
    Fault("pcd/width-height-mismatch", _pcd_header("WIDTH 10", "WIDTH 9"), PCDFormatError,
          ("{file}: PCD header POINTS 10 differs from WIDTH x HEIGHT = 9 x 1 = 9",)),
    Fault("pcd/width-negative", _pcd_header("WIDTH 10", "WIDTH -10"), PCDFormatError,
          ("{file}: PCD header WIDTH must be a non-negative integer",)),
    Fault("pcd/height-zero", _pcd_header("HEIGHT 1", "HEIGHT 0"), PCDFormatError,
          ("{file}: PCD header HEIGHT must be a positive integer, got 0",)),
    Fault("pcd/no-point-count", _pcd_header("WIDTH 10\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 10\n", ""),
          PCDFormatError, ("{file}: PCD header lacks POINTS (and WIDTH/HEIGHT)",)),
    Fault("pcd/size-zero", _pcd_header("SIZE 4 4 4 4 4 4", "SIZE 4 4 4 0 4 4"), PCDFormatError,
          ("{file}: PCD header SIZE must be a positive integer per field, got 4 4 4 0 4 4",)),
    Fault("pcd/size-word", _pcd_header("SIZE 4 4 4 4 4 4", "SIZE 4 4 4 four 4 4"), PCDFormatError,
          ("{file}: PCD header SIZE must be a positive integer per field",)),
    Fault("pcd/size-unsupported", _pcd_header("SIZE 4 4 4 4 4 4", "SIZE 4 4 4 4 4 3"), PCDFormatError,
          ("{file}: PCD field 'lidar_info' has unsupported TYPE F SIZE 3",)),
    Fault("pcd/count-zero", _pcd_header("COUNT 1 1 1 1 1 1", "COUNT 1 1 0 1 1 1"), PCDFormatError,
          ("{file}: PCD header COUNT must be a positive integer per field, got 1 1 0 1 1 1",)),
    Fault("pcd/count-negative", _pcd_header("COUNT 1 1 1 1 1 1", "COUNT 1 1 -1 1 1 1"), PCDFormatError,
          ("{file}: PCD header COUNT must be a positive integer per field",)),
    Fault("pcd/count-two", _pcd_header("COUNT 1 1 1 1 1 1", "COUNT 1 1 1 2 1 1"), PCDFormatError,
          ("{file}: PCD COUNT must be 1 for every field",)),
    Fault("pcd/lengths-differ", _pcd_header("SIZE 4 4 4 4 4 4", "SIZE 4 4 4 4 4"), PCDFormatError,
          ("{file}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ (6/5/6/6)",)),
    Fault("pcd/type-unknown", _pcd_header("TYPE F F F F F F", "TYPE F F F X F F"), PCDFormatError,
          ("{file}: PCD field 'intensity' has unsupported TYPE X SIZE 4",)),
    Fault("pcd/missing-field", _pcd_header("FIELDS x y z intensity ring lidar_info",
                                           "FIELDS x y z intensity ring extra"), PCDFormatError,
          ("{file}: PCD lacks required field(s) ['lidar_info']",)),
    Fault("pcd/duplicate-field", _pcd_header("FIELDS x y z intensity ring lidar_info",
                                             "FIELDS x y z intensity ring lidar_info\nFIELDS x x y z ring lidar_info"),
          PCDFormatError, ("{file}: PCD header repeats FIELDS",)),
    Fault("pcd/duplicate-field-name", _pcd_header(
        "FIELDS x y z intensity ring lidar_info\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1",
        "FIELDS x y z intensity ring lidar_info x\nSIZE 4 4 4 4 4 4 4\nTYPE F F F F F F F\nCOUNT 1 1 1 1 1 1 1"),
          PCDFormatError, ("{file}: PCD FIELDS has duplicate names",)),
    Fault("pcd/repeated-header-line", _pcd_header("VIEWPOINT", "POINTS 10\nVIEWPOINT"), PCDFormatError,
          ("{file}: PCD header repeats POINTS",)),
    Fault("pcd/lacks-type", _pcd_header("TYPE F F F F F F\n", ""), PCDFormatError, ("{file}: PCD header lacks TYPE",)),
    Fault("pcd/ascii-data", _pcd_header("DATA binary", "DATA ascii"), PCDFormatError,
          ("{file}: PCD DATA is 'ascii', only 'binary' is supported",)),
    Fault("pcd/compressed-data", _pcd_header("DATA binary", "DATA binary_compressed"), PCDFormatError,
          ("{file}: PCD DATA is 'binary_compressed'",)),
    Fault("pcd/no-data-line", _pcd_bytes(lambda b: b[: b.index(b"DATA")]), PCDFormatError,
          ("{file}: PCD header has no DATA line",)),
    Fault("pcd/not-text-header", _pcd_bytes(lambda b: b"\x89PNG\xff\xfe\n" + b), PCDFormatError,
          ("{file}: PCD header is not ASCII text",)),
    Fault("pcd/truncated-block", _pcd_bytes(lambda b: b[:-9]), PCDFormatError,
          ("{file}: PCD point block truncated: POINTS 10 x 24 bytes = 240 bytes expected, 231 present",)),
    Fault("pcd/points-beyond-file", _pcd_header("WIDTH 10\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 10",
                                                "WIDTH 99999999999\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
                                                "POINTS 99999999999"),
          PCDFormatError, ("{file}: PCD point block truncated: POINTS 99999999999",)),
    Fault("pcd/missing", _missing(read_pcd, "absent.pcd"), FileNotFoundError, ("{file}",)),
    Fault("scene/missing-camera-blob", _loader_sensor("delete", "CAM_F0"), SensorFileError,
          ("{file}: missing camera image (token {token}, channel CAM_F0)",)),
    Fault("scene/missing-lidar-blob", _loader_sensor("delete", "MergedPointCloud"), SensorFileError,
          ("{file}: missing point cloud (token {token}, channel MergedPointCloud)",)),
    Fault("scene/truncated-lidar-blob", _loader_sensor("truncate", "MergedPointCloud"), PCDFormatError,
          ("token {token}, channel MergedPointCloud: {file}: PCD point block truncated",)),
    Fault("scene/garbage-camera-blob", _loader_sensor("garbage", "CAM_F0"), ValueError,
          ("token {token}, channel CAM_F0: {file}: not a decodable JPEG image",)),
]


# ----------------------------------------------------------------------------------------------------- splits

def _valid_split(tmp_path: Path) -> Path:
    splits = tmp_path / "splits"
    write_split(splits, "mysplit", "test", SceneFilter(log_names=["log_a", "log_b"],
                                                        tokens=["0123456789012345", "abcdef0123456789"]))
    return splits


def _split_text(which: str, old: str, new: str):
    """Replace `old` by `new` in the split file (which='split') or its scene filter file (which='filter')."""
    def build(tmp_path):
        splits = _valid_split(tmp_path)
        path = splits / "mysplit.yaml" if which == "split" else splits / "scene_filter" / "mysplit.yaml"
        text = path.read_text()
        assert old in text, (old, text)
        path.write_text(text.replace(old, new, 1))
        marker = tmp_path / "pwned"
        return (lambda: read_split(splits, "mysplit")), {"file": path, "marker": marker, "splits": splits}
    return build


def _split_bytes(which: str, data: bytes):
    def build(tmp_path):
        splits = _valid_split(tmp_path)
        path = splits / "mysplit.yaml" if which == "split" else splits / "scene_filter" / "mysplit.yaml"
        path.write_bytes(data)
        return (lambda: read_split(splits, "mysplit")), {"file": path}
    return build


def _split_missing(which: str):
    def build(tmp_path):
        splits = _valid_split(tmp_path)
        path = splits / "mysplit.yaml" if which == "split" else splits / "scene_filter" / "mysplit.yaml"
        path.unlink()
        return (lambda: read_split(splits, "mysplit")), {"file": path}
    return build


def _hostile_split(which: str, old: str, template: str):
    def build(tmp_path):
        marker = tmp_path / "pwned"
        call, context = _split_text(which, old, template.format(marker=marker))(tmp_path)
        return call, {**context, "marker": marker}
    return build


FILTER = "filter"
SPLIT_FAULTS = [
    Fault("split/python-tag-in-split-file",
          _hostile_split("split", "data_split: test", "data_split: !!python/object/apply:os.mkdir ['{marker}']"),
          SplitFormatError, ("{file}: YAML tag '!!python/object/apply:os.mkdir' at line 3 is not allowed",),
          must_not_exist="marker"),
    Fault("split/python-tag-in-filter",
          _hostile_split(FILTER, "max_scenes: null", "max_scenes: !!python/object/apply:os.mkdir ['{marker}']"),
          SplitFormatError, ("{file}: YAML tag '!!python/object/apply:os.mkdir' at line 7 is not allowed",),
          must_not_exist="marker"),
    Fault("split/python-tag-in-token-list",
          _split_text(FILTER, "- 'abcdef0123456789'", "- !!python/name:os.system abc"), SplitFormatError,
          ("{file}: YAML tag '!!python/name:os.system' at line 13 is not allowed",)),
    Fault("split/custom-tag", _split_text(FILTER, "has_route: true", "has_route: !Route true"), SplitFormatError,
          ("{file}: YAML tag '!Route' at line 6 is not allowed",)),
    Fault("split/invalid-yaml", _split_text(FILTER, "tokens:\n", "tokens: [unclosed\n"), SplitFormatError,
          ("{file}: not valid YAML at line",)),
    Fault("split/two-documents", _split_text("split", "data_split: test", "data_split: test\n---\nx: 1"),
          SplitFormatError, ("{file}: not valid YAML at line 4", "single document")),
    Fault("split/not-utf8", _split_bytes(FILTER, b"tokens:\n- '\xff\xfe'\n"), SplitFormatError,
          ("{file}: not a UTF-8 text file",)),
    Fault("split/not-a-mapping", _split_bytes("split", b"- data_split\n- test\n"), SplitFormatError,
          ("{file}: expected a YAML mapping at top level",)),
    Fault("split/empty-filter", _split_bytes(FILTER, b""), SplitFormatError,
          ("{file}: expected a YAML mapping at top level",)),
    Fault("split/repeated-key", _split_text(FILTER, "has_route: true", "has_route: true\nhas_route: false"),
          SplitFormatError, ("{file}: key 'has_route' at line 7 is repeated (first at line 6)",)),
    Fault("split/missing-split-file", _split_missing("split"), FileNotFoundError,
          ("{file}: split file does not exist (splits in",)),
    Fault("split/missing-filter-file", _split_missing(FILTER), FileNotFoundError,
          ("{file}: split file does not exist",)),
    Fault("split/missing-data-split", _split_text("split", "data_split: test", "other: test"), SplitFormatError,
          ("{file}: key 'data_split' (a string) is missing",)),
    Fault("split/data-split-not-str", _split_text("split", "data_split: test", "data_split: [test]"),
          SplitFormatError, ("{file}: key 'data_split' (a string) is missing",)),
    Fault("split/no-defaults", _split_text("split", "defaults:\n- scene_filter: mysplit\n", ""), SplitFormatError,
          ("{file}: key 'defaults' must contain '- scene_filter: <name>'",)),
    Fault("split/defaults-not-list", _split_text("split", "defaults:\n- scene_filter: mysplit\n", "defaults: 5\n"),
          SplitFormatError, ("{file}: key 'defaults' must contain",)),
    Fault("split/filter-name-not-str", _split_text("split", "scene_filter: mysplit", "scene_filter: [mysplit]"),
          SplitFormatError, ("{file}: key 'defaults' entry 'scene_filter' must be a file name (str), got list",)),
    Fault("split/wrong-target", _split_text(FILTER, "dataclasses.SceneFilter", "dataclasses.Scene"),
          SplitFormatError, ("{file}: key '_target_' must be navsim.common.dataclasses.SceneFilter",)),
    Fault("split/unknown-field", _split_text(FILTER, "has_route: true", "has_route: true\nnum_frames: 3"),
          SplitFormatError, ("{file}: unknown SceneFilter field 'num_frames' (line 7",)),
    Fault("split/unsupported-interpolation", _split_text(FILTER, "max_scenes: null", "max_scenes: ${oc.env:N}"),
          SplitFormatError, ("{file}: key 'max_scenes' uses an unsupported interpolation",)),
    Fault("split/undefined-interpolation",
          _split_text(FILTER, "max_scenes: null", "max_scenes: ${train_test_split.nothing}"), SplitFormatError,
          ("{file}: key 'max_scenes' refers to train_test_split.nothing",)),
    # field types and ranges of the scene filter, named with file and line
    Fault("filter/num-history-word", _split_text(FILTER, "num_history_frames: 4", "num_history_frames: four"),
          SplitFormatError, ("{file}: invalid SceneFilter (SceneFilter.num_history_frames must be an int",
                             "got str 'four') at line 3, field 'num_history_frames'")),
    Fault("filter/num-history-zero", _split_text(FILTER, "num_history_frames: 4", "num_history_frames: 0"),
          SplitFormatError, ("num_history_frames must be >= 1, got 0", "at line 3")),
    Fault("filter/num-history-bool", _split_text(FILTER, "num_history_frames: 4", "num_history_frames: true"),
          SplitFormatError, ("num_history_frames must be an int, got bool True",)),
    Fault("filter/num-future-float", _split_text(FILTER, "num_future_frames: 10", "num_future_frames: 2.5"),
          SplitFormatError, ("SceneFilter.num_future_frames must be an int, got float 2.5", "at line 4")),
    Fault("filter/num-future-negative", _split_text(FILTER, "num_future_frames: 10", "num_future_frames: -1"),
          SplitFormatError, ("SceneFilter.num_future_frames must be >= 0, got -1",)),
    Fault("filter/frame-interval-zero", _split_text(FILTER, "frame_interval: 14", "frame_interval: 0"),
          SplitFormatError, ("{file}: invalid SceneFilter (SceneFilter.frame_interval must be >= 1, got 0)",
                             "at line 5, field 'frame_interval'")),
    Fault("filter/frame-interval-word", _split_text(FILTER, "frame_interval: 14", "frame_interval: every"),
          SplitFormatError, ("SceneFilter.frame_interval must be an int or null, got str 'every'",)),
    Fault("filter/has-route-int", _split_text(FILTER, "has_route: true", "has_route: 3"), SplitFormatError,
          ("SceneFilter.has_route must be true or false, got int 3", "at line 6")),
    Fault("filter/has-route-word", _split_text(FILTER, "has_route: true", "has_route: sometimes"),
          SplitFormatError, ("SceneFilter.has_route must be true or false, got str 'sometimes'",)),
    Fault("filter/max-scenes-zero", _split_text(FILTER, "max_scenes: null", "max_scenes: 0"), SplitFormatError,
          ("SceneFilter.max_scenes must be >= 1, got 0", "at line 7")),
    Fault("filter/max-scenes-word", _split_text(FILTER, "max_scenes: null", "max_scenes: all"), SplitFormatError,
          ("SceneFilter.max_scenes must be an int or null, got str 'all'",)),
    Fault("filter/tokens-not-list", _split_text(FILTER, "tokens:\n- '0123456789012345'\n- 'abcdef0123456789'",
                                                "tokens: abc"), SplitFormatError,
          ("SceneFilter.tokens must be a list of strings or null, got str 'abc'", "field 'tokens'")),
    Fault("filter/tokens-nested", _split_text(FILTER, "- 'abcdef0123456789'", "- [abcdef0123456789]"),
          SplitFormatError, ("{file}: key 'tokens' (line 11) must be a list of strings; entry 1 is list",)),
    Fault("filter/log-names-mapping", _split_text(FILTER, "- 'log_b'", "- {name: log_b}"), SplitFormatError,
          ("{file}: key 'log_names' (line 8) must be a list of strings; entry 1 is dict",)),
    Fault("filter/synthetic-flag-word",
          _split_text(FILTER, "has_route: true", "has_route: true\ninclude_synthetic_scenes: maybe"),
          SplitFormatError, ("SceneFilter.include_synthetic_scenes must be true or false, got str 'maybe'",
                             "at line 7")),
    Fault("filter/all-mapping-not-list",
          _split_text(FILTER, "has_route: true", "has_route: true\nall_mapping: 5"), SplitFormatError,
          ("SceneFilter.all_mapping must be a list or null, got int 5",)),
]


def _scene_filter(**kwargs):
    def build(tmp_path):
        return (lambda: SceneFilter(**kwargs)), {}
    return build


SCENE_FILTER_FAULTS = [
    Fault("scene-filter/history-word", _scene_filter(num_history_frames="four"), SceneFilterError,
          ("SceneFilter.num_history_frames must be an int, got str 'four'",)),
    Fault("scene-filter/history-float", _scene_filter(num_history_frames=4.0), SceneFilterError,
          ("SceneFilter.num_history_frames must be an int, got float 4.0",)),
    Fault("scene-filter/future-none", _scene_filter(num_future_frames=None), SceneFilterError,
          ("SceneFilter.num_future_frames must be an int, got NoneType None",)),
    Fault("scene-filter/has-route-str", _scene_filter(has_route="yes"), SceneFilterError,
          ("SceneFilter.has_route must be true or false, got str 'yes'",)),
    Fault("scene-filter/max-scenes-negative", _scene_filter(max_scenes=-3), SceneFilterError,
          ("SceneFilter.max_scenes must be >= 1, got -3",)),
    Fault("scene-filter/log-names-str", _scene_filter(log_names="2021.05.12_log"), SceneFilterError,
          ("SceneFilter.log_names must be a list of strings or null, got str '2021.05.12_log'",)),
    Fault("scene-filter/tokens-int", _scene_filter(tokens=["abc", 123]), SceneFilterError,
          ("SceneFilter.tokens must be a list of strings; entry 1 is int 123",)),
    Fault("scene-filter/synthetic-tokens-set", _scene_filter(synthetic_scene_tokens={"a"}), SceneFilterError,
          ("SceneFilter.synthetic_scene_tokens must be a list of strings or null, got set",)),
]


# ----------------------------------------------------------------------------------------------------- configs

CONFIG_DEFAULTS = {"workers": 1, "max_tokens": 0, "lr": 0.001, "fraction": 0.5, "flag": False, "shard": [0, 1],
                   "model": {"batch_size": 8}}
CONFIG_CHECKS = {"workers": "positive_int", "max_tokens": "non_negative_int", "lr": "positive_float",
                 "fraction": "fraction", "flag": "bool", "model.batch_size": "positive_int"}


def _config_file(text: str | bytes, reader: str = "read_yaml", extra: dict[str, str] | None = None):
    """Write config.yaml (and `extra` files) and read it with `reader`: read_yaml, load_yaml or the tool parser."""
    def build(tmp_path):
        path = tmp_path / "config.yaml"
        marker = tmp_path / "pwned"
        for name, content in (extra or {}).items():
            (tmp_path / name).write_text(content.format(marker=marker, dir=tmp_path))
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text.format(marker=marker, dir=tmp_path))
        call = {"read_yaml": lambda: read_yaml(path), "load_yaml": lambda: load_yaml(path),
                "tool": lambda: parse_tool_args([f"config={path}"], CONFIG_DEFAULTS, "t", checks=CONFIG_CHECKS)}
        return call[reader], {"file": path, "marker": marker, "dir": tmp_path}
    return build


def _tool_args(*argv: str):
    def build(tmp_path):
        return (lambda: parse_tool_args(list(argv), CONFIG_DEFAULTS, "t", checks=CONFIG_CHECKS)), {}
    return build


def _validate(config: dict, spec: dict):
    def build(tmp_path):
        return (lambda: validate_options(config, spec)), {}
    return build


CONFIG_FAULTS = [
    Fault("config/python-tag", _config_file("workers: 2\nlr: !!python/object/apply:os.mkdir ['{marker}']\n"),
          ConfigError, ("{file}: YAML tag '!!python/object/apply:os.mkdir' at line 2 is not allowed",),
          must_not_exist="marker"),
    Fault("config/python-tag-nested", _config_file("model:\n  batch_size: !!python/name:os.system\n", "tool"),
          ConfigError, ("{file}: YAML tag '!!python/name:os.system' at line 2 is not allowed",)),
    Fault("config/python-tag-in-base",
          _config_file("base: other.yaml\nworkers: 2\n",
                       extra={"other.yaml": "lr: !!python/object/apply:os.mkdir ['{marker}']\n"}),
          ConfigError, ("other.yaml: YAML tag '!!python/object/apply:os.mkdir' at line 1 is not allowed",),
          must_not_exist="marker"),
    Fault("config/invalid-yaml", _config_file("workers: [1, 2\nlr: 3\n"), ConfigError,
          ("{file}: not valid YAML at line",)),
    Fault("config/tab-indent", _config_file("model:\n\tbatch_size: 3\n"), ConfigError,
          ("{file}: not valid YAML at line 2",)),
    Fault("config/not-utf8", _config_file(b"workers: \xff\n"), ConfigError, ("{file}: not a UTF-8 text file",)),
    Fault("config/top-level-list", _config_file("- workers\n- 2\n"), ConfigError,
          ("{file}: top level must be a mapping, got list",)),
    Fault("config/repeated-key", _config_file("workers: 2\nlr: 0.1\nworkers: 4\n"), ConfigError,
          ("{file}: key 'workers' at line 3 is repeated (first at line 1)",)),
    Fault("config/repeated-key-load-yaml", _config_file("model:\n  a: 1\n  a: 2\n", "load_yaml"), ConfigError,
          ("{file}: key 'a' at line 3 is repeated (first at line 2)",)),
    Fault("config/missing-file", lambda tmp_path: ((lambda: read_yaml(tmp_path / "nope.yaml")),
                                                   {"file": tmp_path / "nope.yaml"}),
          ConfigError, ("config file not found: {file}",)),
    Fault("config/missing-base", _config_file("base: nowhere.yaml\n"), ConfigError,
          ("config file not found: {dir}/nowhere.yaml (the 'base' of",)),
    Fault("config/base-loop", _config_file("base: other.yaml\n", extra={"other.yaml": "base: config.yaml\n"}),
          ConfigError, ("'base' chain loops back to {file}",)),
    Fault("config/base-not-str", _config_file("base: [a.yaml]\n"), ConfigError,
          ("{file}: 'base' must be a file name (str), got list",)),
    Fault("config/unknown-key", _config_file("workers: 2\nwrokers: 3\n", "tool"), ConfigError,
          ("{file}: unknown config key 'wrokers'",)),
    Fault("config/file-value-bad", _config_file("workers: four\n", "tool"), ConfigError,
          ("option 'workers' must be an integer >= 1, got str 'four'",)),
    Fault("option/override-not-key-value", _tool_args("workers"), ConfigError,
          ("override 'workers' is not of the form key=value",)),
    Fault("option/override-unknown", _tool_args("model.lrr=1"), ConfigError, ("unknown config key 'model.lrr'",)),
    Fault("option/override-python-tag", _tool_args("lr=!!python/name:os.system"), ConfigError,
          ("override 'lr': value '!!python/name:os.system'", "only plain YAML values")),
    Fault("option/positive-int-word", _tool_args("workers=four"), ConfigError,
          ("option 'workers' must be an integer >= 1, got str 'four'",)),
    Fault("option/positive-int-zero", _tool_args("workers=0"), ConfigError,
          ("option 'workers' must be an integer >= 1, got int 0",)),
    Fault("option/positive-int-fraction", _tool_args("workers=2.5"), ConfigError,
          ("option 'workers' must be an integer >= 1, got float 2.5",)),
    Fault("option/positive-int-bool", _tool_args("workers=true"), ConfigError,
          ("option 'workers' must be an integer >= 1, got bool True",)),
    Fault("option/positive-int-nested", _tool_args("model.batch_size=-8"), ConfigError,
          ("option 'model.batch_size' must be an integer >= 1, got int -8",)),
    Fault("option/non-negative-int", _tool_args("max_tokens=-1"), ConfigError,
          ("option 'max_tokens' must be an integer >= 0, got int -1",)),
    Fault("option/positive-float-zero", _tool_args("lr=0"), ConfigError,
          ("option 'lr' must be a finite number > 0, got int 0",)),
    Fault("option/positive-float-nan", _tool_args("lr=.nan"), ConfigError,
          ("option 'lr' must be a finite number > 0, got float nan",)),
    Fault("option/positive-float-inf", _tool_args("lr=1e999"), ConfigError,
          ("option 'lr' must be a finite number > 0, got float inf",)),
    Fault("option/positive-float-null", _tool_args("lr=null"), ConfigError,
          ("option 'lr' must be a finite number > 0, got NoneType None",)),
    Fault("option/fraction-above-one", _tool_args("fraction=1.5"), ConfigError,
          ("option 'fraction' must be a finite number in [0, 1], got float 1.5",)),
    Fault("option/bool-word", _tool_args("flag=maybe"), ConfigError,
          ("option 'flag' must be true or false, got str 'maybe'",)),
    Fault("option/bool-int", _tool_args("flag=1"), ConfigError, ("option 'flag' must be true or false, got int 1",)),
    Fault("option/shard-bad", _tool_args("--shard", "2/2"), ConfigError, ("--shard 2/2: need 0 <= i < n",)),
    Fault("option/shard-word", _tool_args("--shard=half"), ConfigError, ("--shard must look like i/n",)),
    Fault("option/unknown-flag", _tool_args("--workers=2"), ConfigError, ("unknown option '--workers=2'",)),
    Fault("option/spec-unknown-key", _validate({"a": 1}, {"b": "positive_int"}), ConfigError,
          ("unknown config key 'b'",)),
    Fault("option/spec-not-a-section", _validate({"a": 1}, {"a.b": "positive_int"}), ConfigError,
          ("unknown config key 'a.b': 'a' is not a section",)),
]

FAULTS = LOG_FAULTS + SENSOR_FAULTS + SPLIT_FAULTS + SCENE_FILTER_FAULTS + CONFIG_FAULTS


def test_fault_ids_are_unique():
    ids = [fault.id for fault in FAULTS]
    assert len(ids) == len(set(ids)), sorted(i for i in ids if ids.count(i) > 1)


@pytest.mark.parametrize("fault", FAULTS, ids=[fault.id for fault in FAULTS])
def test_fault_is_refused_clearly(tmp_path, fault):
    call, context = fault.build(tmp_path)
    with pytest.raises(fault.error) as info:
        call()
    assert type(info.value) is fault.error, f"{fault.id}: {type(info.value).__name__}, not {fault.error.__name__}"
    message = str(info.value)
    for fragment in fault.fragments:
        expected = fragment.format(**context)
        assert expected in message, f"{fault.id}: {expected!r} not in {message!r}"
    if fault.must_not_exist:
        assert not Path(context[fault.must_not_exist]).exists(), f"{fault.id}: hostile input was executed"
