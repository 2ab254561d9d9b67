"""Per-log pickles of NAVSIM/OpenScene (`navsim_logs/<split>/<log_name>.pkl`): schema, validated read, write.

A log is a time-ordered list of frame dicts with the OpenScene v1.1 keys (docs/data_format.md). Bad data is found
here, at read time, and reported as the first bad field with file, log, frame index and token, instead of as a
KeyError deep inside a training job. The reader accepts what real downloads contain (any float width for float
arrays, lists or arrays for short vectors, no `anns` in private test sets); the writer is strict so that what we
write is exactly the reference schema.
"""

from __future__ import annotations

import hashlib
import io
import math
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from navsim_io.geometry import (
    quaternion_from_rotation_matrix,
    quaternion_from_yaw,
    rotation_matrix_from_quaternion,
    wrap_angle,
)
from navsim_io.fileio import atomic_write_bytes
from navsim_io.pickles import portable_dumps
from navsim_io.sensors import CameraCalibration

CAMERA_CHANNELS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
LIDAR_CHANNEL = "MergedPointCloud"  # sensor_blobs sub-folder of the merged point clouds


class LogFormatError(ValueError):
    """A log pickle that does not follow the OpenScene schema; the message names file, log, frame, token, field."""


class DuplicateTokenError(LogFormatError):
    """A frame token found in two log files of one split (NAVSIM keys scenes by token: one would silently win)."""


# ----------------------------------------------------------------------------------------------------- validation
# Each checker returns None when the value is fine, else a short description of the problem.

def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"ndarray {value.dtype} shape {value.shape}"
    text = repr(value)
    return f"{type(value).__name__} {text[:60] + '...' if len(text) > 60 else text}"


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _check_str(v, strict):
    return None if isinstance(v, str) else f"expected str, got {_describe(v)}"


def _check_opt_str(v, strict):
    return None if v is None or isinstance(v, str) else f"expected str or None, got {_describe(v)}"


def _check_int(v, strict):
    return None if _is_int(v) else f"expected int, got {_describe(v)}"


def _check_str_list(v, strict):
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
        return f"expected list of str, got {_describe(v)}"
    return None


def _array_checker(shape: tuple, kind: str, strict_dtype: str):
    """Checker for an ndarray of dtype kind `kind` ('f' float, 'i' integer) and `shape` (None = any length).

    Called ~40 times per frame when indexing a split, so the happy path does no formatting.
    """
    exact_dtype = np.dtype(strict_dtype)
    kinds = "f" if kind == "f" else "iu"
    fixed = None not in shape

    def check(v, strict):
        if type(v) is np.ndarray:
            ok_kind = v.dtype == exact_dtype if strict else v.dtype.kind in kinds
            ok_shape = v.shape == shape if fixed else (
                v.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, v.shape)))
            if ok_kind and ok_shape:
                if kind == "f" and not np.isfinite(v).all():
                    bad = np.argwhere(~np.isfinite(v))
                    return (f"contains non-finite values ({_describe(v)}: {len(bad)} of {v.size}, first at index "
                            f"{tuple(int(i) for i in bad[0])} = {v[tuple(bad[0])]})")
                return None
        want = f"{strict_dtype if strict else ('float' if kind == 'f' else 'int')} ndarray of shape {shape}"
        return f"expected {want}, got {_describe(v)}"
    return check


def _finite_reals(values) -> bool:
    """All of a short sequence of reals finite (a Python int beyond float range counts as not finite)."""
    try:
        return all(math.isfinite(x) for x in values)
    except OverflowError:
        return False


def _real_vector_checker(length: int):
    """Checker for a short float vector stored as a list (real data) or an ndarray; values must be finite."""
    def check(v, strict):
        want = f"list of {length} floats"
        if isinstance(v, np.ndarray):
            if strict or v.shape != (length,) or v.dtype.kind not in "fiu":
                return f"expected {want}, got {_describe(v)}"
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                return f"contains non-finite values ({v.tolist()})"
            return None
        if not isinstance(v, (list, tuple)) or len(v) != length or not all(_is_real(x) for x in v):
            return f"expected {want}, got {_describe(v)}"
        if not _finite_reals(v):
            return f"contains non-finite values ({list(v)})"
        return None
    return check


def _quaternion_checker():
    """ego2global_rotation: OpenScene writes a float64 ndarray (can_bus[3:7]); a reader also takes a list of 4
    floats, which NAVSIM's `Quaternion(*q)` accepts too."""
    as_array, as_list = _array_checker((4,), "f", "float64"), _real_vector_checker(4)

    def check(v, strict):
        return as_array(v, strict) if strict or isinstance(v, np.ndarray) else as_list(v, strict)
    return check


def _check_traffic_lights(v, strict):
    if not isinstance(v, (list, tuple)):
        return f"expected list of (lane_connector_id: int, is_red: bool), got {_describe(v)}"
    for i, entry in enumerate(v):
        # OpenScene writes int ids; NAVSIM's type hint says str, so a reader accepts both
        if (not isinstance(entry, (list, tuple)) or len(entry) != 2
                or not (_is_int(entry[0]) or (not strict and isinstance(entry[0], str)))
                or not isinstance(entry[1], (bool, np.bool_))):
            return f"entry {i} expected (lane_connector_id: int, is_red: bool), got {_describe(entry)}"
    return None


_FLOAT3 = _array_checker((3,), "f", "float64")
_CAM_FIELDS = {
    "sensor2lidar_rotation": _array_checker((3, 3), "f", "float64"),
    "sensor2lidar_translation": _FLOAT3,
    "cam_intrinsic": _array_checker((3, 3), "f", "float64"),
    "distortion": _array_checker((5,), "f", "float64"),
}


def _check_cams(v, strict):
    if not isinstance(v, dict):
        return None, f"expected dict of the 8 camera channels, got {_describe(v)}"
    for channel in CAMERA_CHANNELS:
        if channel not in v:
            return f"cams.{channel}", "is missing"
        cam = v[channel]
        if not isinstance(cam, dict):
            return f"cams.{channel}", f"expected dict, got {_describe(cam)}"
        if "data_path" not in cam:
            return f"cams.{channel}.data_path", "is missing"
        if not isinstance(cam["data_path"], str):
            return f"cams.{channel}.data_path", f"expected str, got {_describe(cam['data_path'])}"
        for key, checker in _CAM_FIELDS.items():
            if key not in cam:
                return f"cams.{channel}.{key}", "is missing"
            problem = checker(cam[key], strict)
            if problem:
                return f"cams.{channel}.{key}", problem
    return None


_ANN_ARRAYS = {"gt_boxes": _array_checker((None, 7), "f", "float64"),
               "gt_velocity_3d": _array_checker((None, 3), "f", "float64")}


def _check_anns(v, strict):
    if not isinstance(v, dict):
        return None, f"expected dict, got {_describe(v)}"
    for key in ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens"):
        if key not in v:
            return f"anns.{key}", "is missing"
    for key, checker in _ANN_ARRAYS.items():
        problem = checker(v[key], strict)
        if problem:
            return f"anns.{key}", problem
    n = v["gt_boxes"].shape[0]
    names = v["gt_names"]
    # OpenScene writes np.array(names): a frame without boxes gets np.array([]), a float64 array of shape (0,)
    text_ok = isinstance(names, np.ndarray) and (names.dtype.kind == "U" or (not strict and (
        names.size == 0 or (names.dtype == object and all(isinstance(x, str) for x in names)))))
    if not text_ok or names.shape != (n,):
        return "anns.gt_names", f"expected str ndarray of shape ({n},), got {_describe(names)}"
    if v["gt_velocity_3d"].shape[0] != n:
        return "anns.gt_velocity_3d", f"has {v['gt_velocity_3d'].shape[0]} rows but gt_boxes has {n}"
    for key in ("instance_tokens", "track_tokens"):
        problem = _check_str_list(v[key], strict)
        if problem:
            return f"anns.{key}", problem
        if len(v[key]) != n:
            return f"anns.{key}", f"has {len(v[key])} entries but gt_boxes has {n}"
    return None


# key -> checker; checkers of nested dicts return (field path, problem) so the message names the leaf field.
_SCHEMA = {
    "token": _check_str,
    "frame_idx": _check_int,
    "timestamp": _check_int,
    "log_name": _check_str,
    "log_token": _check_str,
    "scene_name": _check_str,
    "scene_token": _check_str,
    "map_location": _check_str,
    "roadblock_ids": _check_str_list,
    "vehicle_name": _check_str,
    "can_bus": _array_checker((18,), "f", "float64"),
    "lidar_path": _check_str,
    "lidar2ego_translation": _FLOAT3,
    "lidar2ego_rotation": _real_vector_checker(4),
    "ego2global_translation": _FLOAT3,
    "ego2global_rotation": _quaternion_checker(),
    "ego_dynamic_state": _real_vector_checker(4),
    "traffic_lights": _check_traffic_lights,
    "driving_command": _array_checker((4,), "i", "int64"),
    "cams": _check_cams,
    "sample_prev": _check_opt_str,
    "sample_next": _check_opt_str,
    "ego2global": _array_checker((4, 4), "f", "float64"),
    "lidar2ego": _array_checker((4, 4), "f", "float64"),
    "lidar2global": _array_checker((4, 4), "f", "float64"),
    "anns": _check_anns,
}
FRAME_KEYS = tuple(_SCHEMA)  # every key the OpenScene v1.1 converter writes
# Keys NAVSIM itself reads (docs/data_format.md); a real log must have them. `anns` is absent in private test sets.
NAVSIM_KEYS = ("token", "timestamp", "log_name", "scene_token", "map_location", "roadblock_ids", "lidar_path",
               "ego2global_translation", "ego2global_rotation", "ego_dynamic_state", "traffic_lights",
               "driving_command", "cams")


def validate_frame(frame, log_name: str, index: int, complete: bool = False) -> None:
    """Raise LogFormatError naming the first bad field of `frame` (the `index`-th frame of log `log_name`).

    Reading (complete=False): the keys NAVSIM uses are required, others are checked when present, float arrays
    may be any float width. Writing (complete=True): every OpenScene key is required with the reference dtypes.
    """
    token = frame.get("token", "?") if isinstance(frame, dict) else "?"
    where = f"log {log_name}, frame {index} token {token}"
    if not isinstance(frame, dict):
        raise LogFormatError(f"{where}: expected a frame dict, got {_describe(frame)}")
    for key in (FRAME_KEYS if complete else NAVSIM_KEYS):
        if key not in frame:
            raise LogFormatError(f"{where}: field '{key}' is missing")
    for key, checker in _SCHEMA.items():
        if key not in frame:
            continue
        result = checker(frame[key], complete)
        if result is None:
            continue
        field, problem = result if isinstance(result, tuple) else (key, result)
        raise LogFormatError(f"{where}: field '{field or key}' {problem}")
    command = frame["driving_command"]
    if sorted(command.tolist()) != [0, 0, 0, 1]:
        raise LogFormatError(f"{where}: field 'driving_command' must be one-hot (left, straight, right, unknown), "
                             f"got {command.tolist()}")
    quaternion = np.asarray(frame["ego2global_rotation"], dtype=np.float64)
    if abs(float(quaternion @ quaternion) - 1.0) > 2e-3:
        raise LogFormatError(f"{where}: field 'ego2global_rotation' is not a unit quaternion [w, x, y, z]: "
                             f"{np.asarray(frame['ego2global_rotation']).tolist()}")


# ----------------------------------------------------------------------------------------------------- read / write

class _LogUnpickler(pickle.Unpickler):
    """Unpickler that only builds what a log holds (containers, numbers, strings, numpy arrays).

    A log is data; refusing arbitrary globals turns a corrupt or hostile file into a clear error instead of code
    execution or an obscure failure.
    """

    _NUMPY_MODULES = {"numpy", "numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric",
                      "numpy._core.numeric", "numpy.dtypes"}
    _NUMPY_NAMES = {"ndarray", "dtype", "_reconstruct", "scalar", "_frombuffer"}
    _BUILTINS = {"list", "dict", "tuple", "set", "frozenset", "int", "float", "complex", "str", "bytes",
                 "bytearray", "bool"}
    # Real logs are numpy 1.x pickles (numpy.core.*); numpy >= 2 reaches those only through a deprecated shim
    # that warns on every access and is slated for removal, so resolve them in numpy._core directly.
    _NUMPY_RENAMES = ({"numpy.core.multiarray": "numpy._core.multiarray", "numpy.core.numeric": "numpy._core.numeric"}
                      if int(np.__version__.split(".")[0]) >= 2 else {})

    def find_class(self, module, name):
        if module in self._NUMPY_MODULES and (name in self._NUMPY_NAMES or name.endswith("DType")):
            return super().find_class(self._NUMPY_RENAMES.get(module, module), name)
        if module == "builtins" and name in self._BUILTINS:
            return super().find_class(module, name)
        if module == "collections" and name == "OrderedDict":
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load global {module}.{name}: a log holds only lists, dicts, "
                                     "strings, numbers and numpy arrays")


def read_log(path) -> list[dict]:
    """Frames of one log pickle, validated, with box yaw wrapped to [-pi, pi]."""
    path = Path(path)
    data = path.read_bytes()  # FileNotFoundError names the path
    try:
        frames = _LogUnpickler(io.BytesIO(data)).load()
    except Exception as exc:  # any unpickling failure means a corrupt file; say which and why
        raise LogFormatError(f"{path}: not a readable log pickle ({type(exc).__name__}: {exc}); "
                             "the file is truncated, corrupt or not a NAVSIM log") from exc
    if not isinstance(frames, list):
        raise LogFormatError(f"{path}: expected a list of frame dicts, got {_describe(frames)}")
    log_name = path.stem
    seen: set[str] = set()
    previous_timestamp = None
    for index, frame in enumerate(frames):
        try:
            validate_frame(frame, log_name, index)
        except LogFormatError as exc:
            raise LogFormatError(f"{path}: {exc}") from None
        if frame["token"] in seen:
            raise LogFormatError(f"{path}: log {log_name}, frame {index} token {frame['token']}: "
                                 "field 'token' duplicates an earlier frame's token")
        seen.add(frame["token"])
        timestamp = frame["timestamp"]
        if previous_timestamp is not None and timestamp <= previous_timestamp:
            raise LogFormatError(f"{path}: log {log_name}, frame {index} token {frame['token']}: field 'timestamp' "
                                 f"{timestamp} is not after frame {index - 1}'s {previous_timestamp} (the frames "
                                 "of a log must be in strictly increasing time order)")
        previous_timestamp = timestamp
        anns = frame.get("anns")
        if anns is not None and anns["gt_names"].dtype.kind != "U" and anns["gt_names"].size == 0:
            anns["gt_names"] = np.zeros(0, dtype="<U1")
        if anns is not None and len(anns["gt_boxes"]):
            boxes = anns["gt_boxes"]
            boxes[:, 6] = wrap_angle(boxes[:, 6])
    return frames


def register_tokens(seen: dict[str, str], frames: Sequence[dict], source) -> None:
    """Record the frame tokens of one log (read from `source`, a file path) in `seen` (token -> source).

    A NAVSIM split keys scenes by frame token, so a token must be unique across all its logs; a token already
    recorded from another log raises DuplicateTokenError naming both files, an example token and the count.
    Call once per log with the same `seen` dict; the check is set arithmetic, not a per-frame Python loop.
    """
    tokens = [frame["token"] for frame in frames]
    clash = seen.keys() & tokens
    if clash:
        index, token = next((i, t) for i, t in enumerate(tokens) if t in clash)
        raise DuplicateTokenError(
            f"{source}: frame {index} token {token}: field 'token' is also a frame token of {seen[token]} "
            f"({len(clash)} of this log's {len(tokens)} tokens are in earlier logs); a frame token must be unique "
            "across a split, remove the duplicate log file")
    seen.update(dict.fromkeys(tokens, str(source)))


def write_log(path, frames: Sequence[dict]) -> None:
    """Write frames as a log pickle, atomically, after strict validation.

    Protocol 4 with numpy-1 module paths (`navsim_io.pickles`), so NAVSIM's own numpy-1.x devkit opens it too.
    """
    path = Path(path)
    frames = list(frames)
    for index, frame in enumerate(frames):
        try:
            validate_frame(frame, path.stem, index, complete=True)
        except LogFormatError as exc:
            raise LogFormatError(f"{path}: {exc}") from None
    atomic_write_bytes(path, portable_dumps(frames))


# ----------------------------------------------------------------------------------------------------- building frames

def _homogeneous(rotation: np.ndarray, translation) -> np.ndarray:
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def _hex_token(*parts) -> str:
    """Deterministic 16-hex-char token (the length of nuPlan tokens) from any parts."""
    return hashlib.sha1(":".join(str(p) for p in parts).encode()).hexdigest()[:16]


def make_frame(
    *,
    token: str,
    log_name: str,
    timestamp: int,
    ego_pose,
    ego_velocity=(0.0, 0.0),
    ego_acceleration=(0.0, 0.0),
    cameras: Mapping[str, CameraCalibration],
    map_location: str,
    roadblock_ids: Sequence[str] = (),
    driving_command=3,
    boxes=None,
    box_names: Sequence[str] = (),
    box_velocities=None,
    track_tokens: Sequence[str] = (),
    instance_tokens: Sequence[str] | None = None,
    traffic_lights: Sequence[tuple[int, bool]] = (),
    frame_idx: int = 0,
    scene_token: str | None = None,
    scene_name: str | None = None,
    log_token: str | None = None,
    vehicle_name: str = "synthetic",
    sample_prev: str | None = None,
    sample_next: str | None = None,
    ego_z: float = 0.0,
    yaw_rate: float = 0.0,
    lidar2ego: np.ndarray | None = None,
    blob_name: str | None = None,
) -> dict:
    """A complete, self-consistent OpenScene frame dict, so writers never re-derive the redundant keys.

    Arguments (all keyword-only):
      token: the frame token (16 hex chars in real data).
      log_name: the log (= pickle stem); also the first component of every sensor path.
      timestamp: µs since the epoch.
      ego_pose: global rear-axle pose (x, y, heading); z is `ego_z`. Fills ego2global_*, ego2global, can_bus,
        lidar2global.
      ego_velocity, ego_acceleration: (vx, vy), (ax, ay) in this frame's ego frame -> ego_dynamic_state, can_bus.
      cameras: channel -> CameraCalibration for all 8 CAMERA_CHANNELS; image paths become
        "<log_name>/<CHANNEL>/<blob_name>.jpg".
      map_location: nuPlan map name, e.g. "us-nv-las-vegas-strip".
      roadblock_ids: route roadblock ids (str); empty = no route.
      driving_command: index 0 left, 1 straight, 2 right, 3 unknown, or a one-hot of length 4.
      boxes: (N, 7) ego-frame [x, y, z, length, width, height, yaw]; box_names (N) nuPlan categories;
        box_velocities (N, 3) ego-frame; track_tokens (N) stable ids; instance_tokens (N) per-frame ids
        (default: derived from token and track token).
      traffic_lights: (lane_connector_id: int, is_red: bool) pairs.
      frame_idx, scene_token, scene_name, log_token, vehicle_name: nuPlan bookkeeping (defaults derived from the log).
      sample_prev, sample_next: neighbour tokens (see `link_frames`).
      yaw_rate: ego angular rate about z (rad/s), stored in can_bus.
      lidar2ego: 4x4 lidar->ego transform (default identity: the merged cloud is in the ego frame).
      blob_name: file stem of this frame's sensor blobs (default: the token).
    """
    x, y, heading = (float(v) for v in ego_pose)
    quaternion = quaternion_from_yaw(heading)
    rotation = rotation_matrix_from_quaternion(quaternion)
    translation = np.array([x, y, float(ego_z)], dtype=np.float64)
    ego2global = _homogeneous(rotation, translation)
    lidar2ego = np.eye(4, dtype=np.float64) if lidar2ego is None else np.asarray(lidar2ego, dtype=np.float64)
    vx, vy = (float(v) for v in ego_velocity)
    ax, ay = (float(v) for v in ego_acceleration)
    can_bus = np.zeros(18, dtype=np.float64)
    can_bus[0:3] = translation
    can_bus[3:7] = quaternion
    can_bus[7:10] = (ax, ay, 0.0)
    can_bus[10:13] = (vx, vy, 0.0)
    can_bus[13:16] = (0.0, 0.0, float(yaw_rate))
    if np.ndim(driving_command) == 0:
        command = np.zeros(4, dtype=np.int64)
        command[int(driving_command)] = 1
    else:
        command = np.asarray(driving_command, dtype=np.int64)
    blob = blob_name or token
    missing = [c for c in CAMERA_CHANNELS if c not in cameras]
    if missing:
        raise ValueError(f"make_frame token {token}: calibration missing for camera(s) {missing}")
    cams = {c: cameras[c].to_cam_dict(f"{log_name}/{c}/{blob}.jpg") for c in CAMERA_CHANNELS}

    boxes = np.zeros((0, 7)) if boxes is None else np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    velocities = (np.zeros((n, 3)) if box_velocities is None
                  else np.asarray(box_velocities, dtype=np.float64).reshape(-1, 3))
    track_tokens = [str(t) for t in track_tokens]
    if instance_tokens is None:
        instance_tokens = [_hex_token(token, t) for t in track_tokens]
    anns = {
        "gt_boxes": boxes.copy(),
        "gt_names": np.array([str(s) for s in box_names], dtype=str).reshape(-1),
        "gt_velocity_3d": velocities.copy(),
        "instance_tokens": [str(t) for t in instance_tokens],
        "track_tokens": track_tokens,
    }
    scene_token = scene_token or _hex_token(log_name, "scene")
    return {
        "token": token,
        "frame_idx": int(frame_idx),
        "timestamp": int(timestamp),
        "log_name": log_name,
        "log_token": log_token or _hex_token(log_name, "log"),
        "scene_name": scene_name or f"log-0000-{scene_token}",
        "scene_token": scene_token,
        "map_location": map_location,
        "roadblock_ids": [str(r) for r in roadblock_ids],
        "vehicle_name": vehicle_name,
        "can_bus": can_bus,
        "lidar_path": f"{log_name}/{LIDAR_CHANNEL}/{blob}.pcd",
        "lidar2ego_translation": lidar2ego[:3, 3].copy(),
        "lidar2ego_rotation": [float(v) for v in quaternion_from_rotation_matrix(lidar2ego[:3, :3])],
        "ego2global_translation": translation.copy(),
        "ego2global_rotation": quaternion.copy(),
        "ego_dynamic_state": [vx, vy, ax, ay],
        "traffic_lights": [(int(i), bool(r)) for i, r in traffic_lights],
        "driving_command": command,
        "cams": cams,
        "sample_prev": sample_prev,
        "sample_next": sample_next,
        "ego2global": ego2global,
        "lidar2ego": lidar2ego.copy(),
        "lidar2global": ego2global @ lidar2ego,
        "anns": anns,
    }


def link_frames(frames: Sequence[dict]) -> None:
    """Fill sample_prev / sample_next of consecutive frames in place (None at the ends), as OpenScene does."""
    for i, frame in enumerate(frames):
        frame["sample_prev"] = frames[i - 1]["token"] if i > 0 else None
        frame["sample_next"] = frames[i + 1]["token"] if i + 1 < len(frames) else None
