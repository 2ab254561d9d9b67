"""NAVSIM's scene layer: scene windows over logs, what an agent sees (`AgentInput`) and the full `Scene`.

Names, fields, shapes and frames mirror `navsim/common/dataclasses.py` and `navsim/common/dataloader.py`
(docs/data_format.md) so that NAVSIM agents port unchanged. The loader indexes scene windows once at construction
and keeps each log's frame list in memory; a scene is then a handful of dataclasses pointing into those frames, and
sensor blobs are read only when a scene is requested and only for what the `SensorConfig` asks.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from navsim_io.geometry import absolute_to_relative_se2, yaw_from_quaternion
from navsim_io.logs import CAMERA_CHANNELS, LIDAR_CHANNEL, DuplicateTokenError, read_log, register_tokens
from navsim_io.sensors import PCDFormatError, SensorFileError, read_jpeg, read_pcd

NAVSIM_INTERVAL_LENGTH = 0.5  # seconds between 2 Hz keyframes


# ----------------------------------------------------------------------------------------------------- trajectories

@dataclass
class TrajectorySampling:
    """nuPlan's trajectory sampling: any two of num_poses, time_horizon, interval_length determine the third."""

    num_poses: int | None = None
    time_horizon: float | None = None
    interval_length: float | None = None

    def __post_init__(self):
        given = sum(v is not None for v in (self.num_poses, self.time_horizon, self.interval_length))
        if given < 2:
            raise ValueError("TrajectorySampling needs two of num_poses, time_horizon, interval_length")
        if self.num_poses is None:
            ratio = self.time_horizon / self.interval_length
            if not math.isclose(ratio, round(ratio), abs_tol=1e-6):
                raise ValueError(f"time_horizon {self.time_horizon} is not a multiple of {self.interval_length}")
            self.num_poses = int(round(ratio))
        elif self.time_horizon is None:
            self.time_horizon = self.num_poses * self.interval_length
        elif self.interval_length is None:
            self.interval_length = self.time_horizon / self.num_poses
        elif not math.isclose(self.num_poses * self.interval_length, self.time_horizon, rel_tol=1e-6):
            raise ValueError(f"inconsistent TrajectorySampling: {self.num_poses} x {self.interval_length} s "
                             f"!= {self.time_horizon} s")

    @property
    def step_time(self) -> float:
        return self.interval_length


@dataclass
class Trajectory:
    """Poses (num_poses, 3) (x, y, heading) in the current ego frame, current pose excluded."""

    poses: np.ndarray
    trajectory_sampling: TrajectorySampling = field(
        default_factory=lambda: TrajectorySampling(time_horizon=4, interval_length=0.5))

    def __post_init__(self):
        poses = np.asarray(self.poses)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"Trajectory poses must have shape (num_poses, 3), got {poses.shape}")
        if poses.shape[0] != self.trajectory_sampling.num_poses:
            raise ValueError(f"Trajectory has {poses.shape[0]} poses, its sampling says "
                             f"{self.trajectory_sampling.num_poses}")


# ----------------------------------------------------------------------------------------------------- sensors

def _read_blob(reader, path: Path, what: str, token: str, channel: str, format_error: type[ValueError]):
    """Read one sensor blob; errors name file, token and channel (a missing file becomes SensorFileError)."""
    try:
        return reader(path)
    except FileNotFoundError:
        raise SensorFileError(f"{path}: missing {what} (token {token}, channel {channel})") from None
    except format_error as exc:
        raise format_error(f"token {token}, channel {channel}: {exc}") from None


@dataclass
class Camera:
    """One camera at one frame; every field is None when the SensorConfig did not request it."""

    image: np.ndarray | None = None  # uint8 (H, W, 3) RGB
    sensor2lidar_rotation: np.ndarray | None = None
    sensor2lidar_translation: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    distortion: np.ndarray | None = None
    camera_path: Path | None = None  # relative data_path


@dataclass
class Cameras:
    cam_f0: Camera
    cam_l0: Camera
    cam_l1: Camera
    cam_l2: Camera
    cam_r0: Camera
    cam_r1: Camera
    cam_r2: Camera
    cam_b0: Camera

    @classmethod
    def from_camera_dict(cls, sensor_blobs_path, camera_dict: dict, sensor_names: list[str],
                         token: str = "?") -> "Cameras":
        """Load the requested cameras (lower-case names, e.g. "cam_f0") of one frame's `cams` dict."""
        out = {}
        for channel in CAMERA_CHANNELS:
            name = channel.lower()
            if name not in sensor_names:
                out[name] = Camera()
                continue
            cam = camera_dict[channel]
            image_path = Path(sensor_blobs_path) / cam["data_path"]
            image = _read_blob(read_jpeg, image_path, "camera image", token, channel, ValueError)
            out[name] = Camera(image=image, sensor2lidar_rotation=cam["sensor2lidar_rotation"],
                               sensor2lidar_translation=cam["sensor2lidar_translation"],
                               intrinsics=cam["cam_intrinsic"], distortion=cam["distortion"],
                               camera_path=Path(cam["data_path"]))
        return cls(**out)


@dataclass
class Lidar:
    """Merged point cloud at one frame: float32 (6, N) rows x, y, z, intensity, ring, lidar_id (ego frame)."""

    lidar_pc: np.ndarray | None = None
    lidar_path: Path | None = None

    @classmethod
    def from_paths(cls, sensor_blobs_path, lidar_path: str, sensor_names: list[str], token: str = "?") -> "Lidar":
        if "lidar_pc" not in sensor_names:
            return cls()
        full_path = Path(sensor_blobs_path) / lidar_path
        points = _read_blob(read_pcd, full_path, "point cloud", token, LIDAR_CHANNEL, PCDFormatError)
        return cls(lidar_pc=points, lidar_path=Path(lidar_path))


@dataclass
class SensorConfig:
    """Which sensors to load: per field True/False (every frame) or a list of frame indices of the window."""

    cam_f0: bool | list[int]
    cam_l0: bool | list[int]
    cam_l1: bool | list[int]
    cam_l2: bool | list[int]
    cam_r0: bool | list[int]
    cam_r1: bool | list[int]
    cam_r2: bool | list[int]
    cam_b0: bool | list[int]
    lidar_pc: bool | list[int]

    def get_sensors_at_iteration(self, iteration: int) -> list[str]:
        names = []
        for f in fields(self):
            include = getattr(self, f.name)
            if (isinstance(include, bool) and include) or (isinstance(include, (list, tuple)) and iteration in include):
                names.append(f.name)
        return names

    @classmethod
    def build_all_sensors(cls, include: bool | list[int] = True) -> "SensorConfig":
        return cls(**{f.name: include for f in fields(cls)})

    @classmethod
    def build_no_sensors(cls) -> "SensorConfig":
        return cls.build_all_sensors(include=False)


# ----------------------------------------------------------------------------------------------------- frames

@dataclass
class EgoStatus:
    ego_pose: np.ndarray  # (3,) x, y, heading: global in a Scene, relative to the current frame in AgentInput
    ego_velocity: np.ndarray  # (2,) float32, this frame's body frame
    ego_acceleration: np.ndarray  # (2,) float32
    driving_command: np.ndarray  # (4,) one-hot left, straight, right, unknown
    in_global_frame: bool = False


@dataclass
class Annotations:
    boxes: np.ndarray  # (N, 7) ego frame x, y, z, length, width, height, heading
    names: np.ndarray  # (N,) nuPlan categories
    velocity_3d: np.ndarray  # (N, 3)
    instance_tokens: list[str]
    track_tokens: list[str]

    def __post_init__(self):
        lengths = {len(self.boxes), len(self.names), len(self.velocity_3d), len(self.instance_tokens),
                   len(self.track_tokens)}
        if len(lengths) != 1:
            raise ValueError(f"Annotations fields differ in length: boxes {len(self.boxes)}, names "
                             f"{len(self.names)}, velocity_3d {len(self.velocity_3d)}, instance_tokens "
                             f"{len(self.instance_tokens)}, track_tokens {len(self.track_tokens)}")


@dataclass
class Frame:
    token: str
    timestamp: int
    roadblock_ids: list[str]
    traffic_lights: list[tuple[int, bool]]
    annotations: Annotations | None  # None where the log has no `anns` (private test sets)
    ego_status: EgoStatus
    lidar: Lidar
    cameras: Cameras


def _global_ego_status(frame: dict) -> EgoStatus:
    """Global rear-axle pose (x, y, yaw) and body-frame dynamics of a log frame (docs/data_format.md)."""
    t = frame["ego2global_translation"]
    dynamics = frame["ego_dynamic_state"]
    return EgoStatus(
        ego_pose=np.array([t[0], t[1], yaw_from_quaternion(frame["ego2global_rotation"])], dtype=np.float64),
        ego_velocity=np.array(dynamics[0:2], dtype=np.float32),
        ego_acceleration=np.array(dynamics[2:4], dtype=np.float32),
        driving_command=frame["driving_command"],
        in_global_frame=True,
    )


def _annotations(frame: dict) -> Annotations | None:
    anns = frame.get("anns")
    if anns is None:
        return None
    return Annotations(boxes=anns["gt_boxes"], names=anns["gt_names"], velocity_3d=anns["gt_velocity_3d"],
                       instance_tokens=anns["instance_tokens"], track_tokens=anns["track_tokens"])


# ----------------------------------------------------------------------------------------------------- scenes

@dataclass
class SceneMetadata:
    log_name: str
    scene_token: str
    map_name: str
    initial_token: str  # token of the current frame (index num_history_frames - 1)
    num_history_frames: int
    num_future_frames: int


@dataclass
class AgentInput:
    """What an agent sees: num_history_frames entries each, oldest first, index -1 = current frame."""

    ego_statuses: list[EgoStatus]
    cameras: list[Cameras]
    lidars: list[Lidar]

    @classmethod
    def from_scene_dict_list(cls, scene_dict_list: list[dict], sensor_blobs_path, num_history_frames: int,
                             sensor_config: SensorConfig) -> "AgentInput":
        """Build from a window's frame dicts; ego poses become float32 and relative to the current frame."""
        if num_history_frames < 1 or len(scene_dict_list) < num_history_frames:
            raise ValueError(f"need >= {max(num_history_frames, 1)} frames, got {len(scene_dict_list)}")
        history = scene_dict_list[:num_history_frames]
        statuses = [_global_ego_status(f) for f in history]
        global_poses = np.stack([s.ego_pose for s in statuses])
        local_poses = absolute_to_relative_se2(global_poses[-1], global_poses).astype(np.float32)
        ego_statuses, cameras, lidars = [], [], []
        for i, (frame, status) in enumerate(zip(history, statuses)):
            ego_statuses.append(EgoStatus(ego_pose=local_poses[i], ego_velocity=status.ego_velocity,
                                          ego_acceleration=status.ego_acceleration,
                                          driving_command=status.driving_command))
            names = sensor_config.get_sensors_at_iteration(i)
            cameras.append(Cameras.from_camera_dict(sensor_blobs_path, frame["cams"], names, frame["token"]))
            lidars.append(Lidar.from_paths(sensor_blobs_path, frame["lidar_path"], names, frame["token"]))
        return cls(ego_statuses=ego_statuses, cameras=cameras, lidars=lidars)


@dataclass
class Scene:
    """A scene window with privileged information (future frames, annotations, map).

    NAVSIM builds `map_api` eagerly; here it is loaded on first access from `maps_root` (or NUPLAN_MAPS_ROOT),
    so scenes used without a map (training targets, checks) never open a GeoPackage.
    """

    scene_metadata: SceneMetadata
    frames: list[Frame]
    maps_root: Path | None = None

    @cached_property
    def map_api(self) -> Any:
        from navsim_io.maps import get_map_api  # lazy: the map reader is only needed when a map is asked for
        from navsim_io.paths import resolve_maps_root

        return get_map_api(resolve_maps_root(self.maps_root), self.scene_metadata.map_name)

    def __getstate__(self):
        """Pickle (e.g. to a worker process) without the opened map; the receiver reopens it on first use."""
        state = dict(self.__dict__)
        state.pop("map_api", None)
        return state

    def get_future_trajectory(self, num_trajectory_frames: int | None = None) -> Trajectory:
        """Ground-truth future poses relative to the current frame, t = 0.5 s ... n * 0.5 s."""
        if num_trajectory_frames is None:
            num_trajectory_frames = self.scene_metadata.num_future_frames
        start = self.scene_metadata.num_history_frames - 1
        if start + num_trajectory_frames > len(self.frames) - 1:
            raise ValueError(f"scene {self.scene_metadata.initial_token} has {len(self.frames) - start - 1} future "
                             f"frames, {num_trajectory_frames} requested")
        poses = np.stack([self.frames[i].ego_status.ego_pose for i in range(start, start + num_trajectory_frames + 1)])
        local = absolute_to_relative_se2(poses[0], poses[1:])
        return Trajectory(local, TrajectorySampling(num_poses=len(local), interval_length=NAVSIM_INTERVAL_LENGTH))

    def get_history_trajectory(self, num_trajectory_frames: int | None = None) -> Trajectory:
        """Poses of the first frames relative to the last of them (the current frame, which is (0, 0, 0))."""
        if num_trajectory_frames is None:
            num_trajectory_frames = self.scene_metadata.num_history_frames
        poses = np.stack([self.frames[i].ego_status.ego_pose for i in range(num_trajectory_frames)])
        local = absolute_to_relative_se2(poses[-1], poses)
        return Trajectory(local, TrajectorySampling(num_poses=len(local), interval_length=NAVSIM_INTERVAL_LENGTH))

    def get_agent_input(self) -> AgentInput:
        """The agent's view of this scene (history frames only; float64 relative poses, as NAVSIM's Scene)."""
        local_poses = self.get_history_trajectory().poses
        history = self.frames[: self.scene_metadata.num_history_frames]
        return AgentInput(
            ego_statuses=[EgoStatus(ego_pose=local_poses[i], ego_velocity=f.ego_status.ego_velocity,
                                    ego_acceleration=f.ego_status.ego_acceleration,
                                    driving_command=f.ego_status.driving_command) for i, f in enumerate(history)],
            cameras=[f.cameras for f in history],
            lidars=[f.lidar for f in history],
        )

    @classmethod
    def from_scene_dict_list(cls, scene_dict_list: list[dict], sensor_blobs_path, num_history_frames: int,
                             num_future_frames: int, sensor_config: SensorConfig,
                             maps_root: Path | None = None) -> "Scene":
        """Build from a window's frame dicts; the sensor config is evaluated for every frame, future included."""
        current = scene_dict_list[num_history_frames - 1]
        metadata = SceneMetadata(log_name=current["log_name"], scene_token=current["scene_token"],
                                 map_name=current["map_location"], initial_token=current["token"],
                                 num_history_frames=num_history_frames, num_future_frames=num_future_frames)
        frames = []
        for i, d in enumerate(scene_dict_list):
            names = sensor_config.get_sensors_at_iteration(i)
            frames.append(Frame(
                token=d["token"], timestamp=d["timestamp"], roadblock_ids=d["roadblock_ids"],
                traffic_lights=d["traffic_lights"], annotations=_annotations(d), ego_status=_global_ego_status(d),
                lidar=Lidar.from_paths(sensor_blobs_path, d["lidar_path"], names, d["token"]),
                cameras=Cameras.from_camera_dict(sensor_blobs_path, d["cams"], names, d["token"]),
            ))
        return cls(scene_metadata=metadata, frames=frames, maps_root=maps_root)


# ----------------------------------------------------------------------------------------------------- filtering

class SceneFilterError(ValueError):
    """A SceneFilter field of the wrong type or out of range; `field` names it (the split reader adds file/line)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


def _shown(value) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text[:60] + '...' if len(text) > 60 else text}"


def _is_count(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


# field -> (kind, minimum of an int); kinds "int", "bool", "str_list" (list of str), "list"; "?" also accepts None
_FILTER_FIELD_KINDS = {
    "num_history_frames": ("int", 1),
    "num_future_frames": ("int", 0),
    "frame_interval": ("int?", 1),
    "has_route": ("bool", None),
    "max_scenes": ("int?", 1),
    "log_names": ("str_list?", None),
    "tokens": ("str_list?", None),
    "include_synthetic_scenes": ("bool", None),
    "all_mapping": ("list?", None),
    "synthetic_scene_tokens": ("str_list?", None),
    "reactive_synthetic_initial_tokens": ("str_list?", None),
    "non_reactive_synthetic_initial_tokens": ("str_list?", None),
}


def _check_filter_field(name: str, value):
    """The field value (numpy ints/bools as Python ones), or SceneFilterError naming the field."""
    kind, minimum = _FILTER_FIELD_KINDS[name]
    optional = kind.endswith("?")
    kind = kind.rstrip("?")
    if value is None and optional:
        return None
    where = f"SceneFilter.{name}"
    if kind == "int":
        if not _is_count(value):
            raise SceneFilterError(name, f"{where} must be an int{' or null' if optional else ''}, "
                                         f"got {_shown(value)}")
        if value < minimum:
            raise SceneFilterError(name, f"{where} must be >= {minimum}, got {value}")
        return int(value)
    if kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise SceneFilterError(name, f"{where} must be true or false, got {_shown(value)}")
        return bool(value)
    if not isinstance(value, (list, tuple)):
        raise SceneFilterError(name, f"{where} must be a list{' of strings' if kind == 'str_list' else ''} or "
                                     f"null, got {_shown(value)}")
    if kind == "str_list":
        bad = next((i for i, item in enumerate(value) if not isinstance(item, str)), None)
        if bad is not None:
            raise SceneFilterError(name, f"{where} must be a list of strings; entry {bad} is {_shown(value[bad])}")
    return value


@dataclass
class SceneFilter:
    """Which scene windows to form from the logs (NAVSIM's fields and defaults, docs/data_format.md).

    Every field is type-checked on construction (ints >= their minimum, true/false flags, lists of strings);
    a bad one raises SceneFilterError naming it.
    """

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None  # None -> num_frames (non-overlapping windows)
    has_route: bool = True
    max_scenes: int | None = None
    log_names: list[str] | None = None
    tokens: list[str] | None = None
    # NAVSIM v2 two-stage fields: parsed so v2 split files load; synthetic scenes themselves are not supported.
    include_synthetic_scenes: bool = False
    all_mapping: list | None = None
    synthetic_scene_tokens: list[str] | None = None
    reactive_synthetic_initial_tokens: list[str] | None = None
    non_reactive_synthetic_initial_tokens: list[str] | None = None

    def __post_init__(self):
        for name in _FILTER_FIELD_KINDS:
            setattr(self, name, _check_filter_field(name, getattr(self, name)))
        if self.frame_interval is None:
            self.frame_interval = self.num_frames

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames


def filter_scenes(logs: dict[str, list[dict]], scene_filter: SceneFilter) -> dict[str, tuple[str, int]]:
    """NAVSIM's windowing (docs/data_format.md): current-frame token -> (log name, window start index).

    `logs` maps pickle stem -> frames, in the order the logs are visited. A scene token found in two logs raises
    DuplicateTokenError (NAVSIM would silently keep one of them).
    """
    n, h = scene_filter.num_frames, scene_filter.num_history_frames
    wanted_logs = None if scene_filter.log_names is None else set(scene_filter.log_names)
    wanted_tokens = None if scene_filter.tokens is None else set(scene_filter.tokens)
    windows: dict[str, tuple[str, int]] = {}
    for log_name, frames in logs.items():
        if wanted_logs is not None and log_name not in wanted_logs:
            continue
        for start in range(0, len(frames), scene_filter.frame_interval):
            if start + n > len(frames):
                continue
            current = frames[start + h - 1]
            if scene_filter.has_route and len(current["roadblock_ids"]) == 0:
                continue
            token = current["token"]
            if wanted_tokens is not None and token not in wanted_tokens:
                continue
            if token in windows and windows[token][0] != log_name:
                raise DuplicateTokenError(f"scene token {token} is the current frame of a window in log "
                                          f"{windows[token][0]} and in log {log_name}; a frame token must be unique "
                                          "across a split, remove the duplicate log file")
            windows[token] = (log_name, start)
            if scene_filter.max_scenes is not None and len(windows) >= scene_filter.max_scenes:
                return windows
    return windows


class SceneLoader:
    """Scenes and agent inputs of one split directory, keyed by current-frame token.

    Logs are visited in sorted file-name order (NAVSIM uses `Path.iterdir()` order, which is filesystem-dependent;
    sorted makes `max_scenes` reproducible). Logs whose name the filter excludes are never opened. A frame token
    found in two of the logs read raises DuplicateTokenError naming both files (NAVSIM would merge them silently).
    """

    def __init__(self, data_path, sensor_blobs_path, scene_filter: SceneFilter,
                 sensor_config: SensorConfig | None = None, maps_root=None):
        if scene_filter.include_synthetic_scenes:
            raise ValueError("SceneFilter.include_synthetic_scenes: NAVSIM v2 synthetic (two-stage) scenes are not "
                             "supported by this loader; use the original-scene split")
        self.data_path = Path(data_path)
        self.sensor_blobs_path = Path(sensor_blobs_path)
        self.scene_filter = scene_filter
        self.sensor_config = SensorConfig.build_no_sensors() if sensor_config is None else sensor_config
        self.maps_root = None if maps_root is None else Path(maps_root)
        if not self.data_path.is_dir():
            raise FileNotFoundError(f"{self.data_path}: log directory does not exist")
        wanted = None if scene_filter.log_names is None else set(scene_filter.log_names)
        self._logs: dict[str, list[dict]] = {}
        self._windows: dict[str, tuple[str, int]] = {}
        token_files: dict[str, str] = {}  # every frame token read -> its log file: tokens are unique in a split
        for path in sorted(self.data_path.glob("*.pkl")):
            if wanted is not None and path.stem not in wanted:
                continue
            self._logs[path.stem] = read_log(path)
            register_tokens(token_files, self._logs[path.stem], path)
            remaining = None if scene_filter.max_scenes is None else scene_filter.max_scenes - len(self._windows)
            found = filter_scenes({path.stem: self._logs[path.stem]},
                                  _with_max_scenes(scene_filter, remaining))
            self._windows.update(found)
            if not found:
                del self._logs[path.stem]  # nothing of this log is used; do not keep it in memory
            if scene_filter.max_scenes is not None and len(self._windows) >= scene_filter.max_scenes:
                break

    @property
    def tokens(self) -> list[str]:
        return list(self._windows)

    def __len__(self) -> int:
        return len(self._windows)

    def get_scene_dict_list(self, token: str) -> list[dict]:
        """The raw frame dicts of a scene window (not copies: do not modify them)."""
        try:
            log_name, start = self._windows[token]
        except KeyError:
            raise KeyError(f"token {token} is not a scene of {self.data_path} under this scene filter") from None
        return self._logs[log_name][start: start + self.scene_filter.num_frames]

    def get_scene_from_token(self, token: str) -> Scene:
        return Scene.from_scene_dict_list(self.get_scene_dict_list(token), self.sensor_blobs_path,
                                          self.scene_filter.num_history_frames, self.scene_filter.num_future_frames,
                                          self.sensor_config, maps_root=self.maps_root)

    def get_agent_input_from_token(self, token: str) -> AgentInput:
        return AgentInput.from_scene_dict_list(self.get_scene_dict_list(token), self.sensor_blobs_path,
                                               self.scene_filter.num_history_frames, self.sensor_config)

    def get_tokens_list_per_log(self) -> dict[str, list[str]]:
        h = self.scene_filter.num_history_frames
        out: dict[str, list[str]] = {}
        for token in self._windows:
            out.setdefault(self.get_scene_dict_list(token)[h - 1]["log_name"], []).append(token)
        return out


def _with_max_scenes(scene_filter: SceneFilter, max_scenes: int | None) -> SceneFilter:
    """The same filter with a different scene budget (the loader filters one log at a time)."""
    if max_scenes == scene_filter.max_scenes:
        return scene_filter
    # not dataclasses.replace: that would re-validate every token list once per log; the budget is >= 1 here
    narrowed = copy.copy(scene_filter)
    narrowed.max_scenes = max_scenes
    return narrowed
