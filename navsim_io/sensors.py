"""Sensor blobs of a NAVSIM/OpenScene dataset: camera JPEGs, merged-LiDAR binary PCDs, camera calibration.

The PCD reader follows nuPlan's parser (what NAVSIM calls): header FIELDS/SIZE/TYPE/COUNT/POINTS, DATA must be
`binary`, every COUNT 1, exactly POINTS packed records, the six fields x y z intensity ring lidar_info cast to
float32 and returned as rows (6, N). Real files may use other SIZE/TYPE per field, so the header is honoured rather
than assumed. Every header count is checked before use (SIZE and COUNT positive integers, POINTS and WIDTH
non-negative, HEIGHT positive, POINTS = WIDTH x HEIGHT, no repeated header line), so a corrupt header is a
PCDFormatError naming the file and the header field, never a bare int() error. Writers use float32 for all six
fields, which that reader accepts.

Calibration: `sensor2lidar_*` are camera->ego extrinsics (NAVSIM applies no lidar->ego transform, see
docs/data_format.md, 'Cameras'), so projecting ego-frame points is p_cam = R^T (p - t) then K.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from navsim_io.fileio import atomic_write_bytes

PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8",
              ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
_MIN_DEPTH = 1e-3  # NAVSIM's visualisation keeps points with camera depth above this


class PCDFormatError(ValueError):
    """A PCD file that the NAVSIM reader cannot parse; the message names the file and the problem."""


class SensorFileError(FileNotFoundError):
    """A sensor blob referenced by a log is missing or unreadable; the message names file, token and channel."""


# ----------------------------------------------------------------------------------------------------- cameras

def read_jpeg(path) -> np.ndarray:
    """Camera image as uint8 (H, W, 3) RGB, like NAVSIM's `np.array(Image.open(path))`."""
    path = Path(path)
    raw = np.fromfile(path, dtype=np.uint8)  # raises FileNotFoundError naming the path
    image = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
    if image is None:
        raise ValueError(f"{path}: not a decodable JPEG image ({raw.size} bytes)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_jpeg(path, image: np.ndarray, quality: int = 90) -> None:
    """Write a uint8 (H, W, 3) RGB image as JPEG (atomically)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{path}: expected uint8 (H, W, 3) RGB image, got {image.dtype} {image.shape}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"{path}: JPEG encoding failed")
    atomic_write_bytes(path, buf.tobytes())


# ----------------------------------------------------------------------------------------------------- lidar

def _parse_pcd_header(path: Path, data: bytes) -> tuple[dict[str, list[str]], int]:
    """Header entries (upper-case key -> tokens) and the byte offset of the point block."""
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = data.find(b"\n", offset)
        if end < 0:
            raise PCDFormatError(f"{path}: PCD header has no DATA line (file truncated or not a PCD)")
        try:
            line = data[offset:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise PCDFormatError(f"{path}: PCD header is not ASCII text (not a PCD file?)") from None
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key.upper() in header:
            raise PCDFormatError(f"{path}: PCD header repeats {key.upper()} (corrupt header)")
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, offset


def _header_ints(path: Path, header: dict[str, list[str]], key: str, minimum: int, count: int | None) -> list[int]:
    """Header entry `key` as integers >= minimum (`count` of them, or any number >= 1 if None)."""
    values = header[key]
    if (count is not None and len(values) != count) or not values:
        want = f"{count} value{'s' if count != 1 else ''}" if count is not None else "a value per field"
        raise PCDFormatError(f"{path}: PCD header {key} must have {want}, got {' '.join(values) or 'none'}")
    for value in values:
        # ASCII digits only (the header is ASCII): no sign, no exponent, no fraction
        if not value.isdigit() or int(value) < minimum:
            kind = "a positive integer" if minimum > 0 else "a non-negative integer"
            raise PCDFormatError(f"{path}: PCD header {key} must be {kind}"
                                 f"{' per field' if count is None else ''}, got {' '.join(values)}")
    return [int(v) for v in values]


def _point_count(path: Path, header: dict[str, list[str]]) -> int:
    """POINTS, checked against WIDTH x HEIGHT where those are given (the PCD spec: POINTS = WIDTH * HEIGHT)."""
    points = _header_ints(path, header, "POINTS", 0, 1)[0] if "POINTS" in header else None
    width = _header_ints(path, header, "WIDTH", 0, 1)[0] if "WIDTH" in header else None
    height = _header_ints(path, header, "HEIGHT", 1, 1)[0] if "HEIGHT" in header else None
    if width is not None and height is not None:
        if points is not None and points != width * height:
            raise PCDFormatError(f"{path}: PCD header POINTS {points} differs from WIDTH x HEIGHT = {width} x "
                                 f"{height} = {width * height} (corrupt header)")
        return width * height if points is None else points
    if points is None:
        raise PCDFormatError(f"{path}: PCD header lacks POINTS (and WIDTH/HEIGHT)")
    return points


def read_pcd(path) -> np.ndarray:
    """Merged point cloud as float32 (6, N): rows x, y, z, intensity, ring, lidar_info (ego frame)."""
    path = Path(path)
    data = path.read_bytes()  # raises FileNotFoundError naming the path
    header, offset = _parse_pcd_header(path, data)
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    if kind != "binary":
        raise PCDFormatError(f"{path}: PCD DATA is '{kind}', only 'binary' is supported (as in nuPlan/NAVSIM)")
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in header:
            raise PCDFormatError(f"{path}: PCD header lacks {key}")
    names, types = header["FIELDS"], header["TYPE"]
    if "COUNT" not in header:
        header["COUNT"] = ["1"] * len(names)
    sizes = _header_ints(path, header, "SIZE", 1, None)
    counts = _header_ints(path, header, "COUNT", 1, None)
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise PCDFormatError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ "
                             f"({len(names)}/{len(sizes)}/{len(types)}/{len(counts)})")
    if any(c != 1 for c in counts):
        raise PCDFormatError(f"{path}: PCD COUNT must be 1 for every field, got {' '.join(header['COUNT'])}")
    formats = []
    for name, size, typ in zip(names, sizes, types):
        fmt = _PCD_TYPES.get((typ.upper(), size))
        if fmt is None:
            raise PCDFormatError(f"{path}: PCD field '{name}' has unsupported TYPE {typ} SIZE {size}")
        formats.append(fmt)
    missing = [f for f in PCD_FIELDS if f not in names]
    if missing:
        raise PCDFormatError(f"{path}: PCD lacks required field(s) {missing}; has {names}")
    if len(set(names)) != len(names):
        raise PCDFormatError(f"{path}: PCD FIELDS has duplicate names {names}")
    dtype = np.dtype({"names": names, "formats": formats})
    num_points = _point_count(path, header)
    needed = num_points * dtype.itemsize
    if len(data) - offset < needed:
        raise PCDFormatError(f"{path}: PCD point block truncated: POINTS {num_points} x {dtype.itemsize} bytes "
                             f"= {needed} bytes expected, {len(data) - offset} present")
    if names[:6] == list(PCD_FIELDS) and len(names) == 6 and all(f == "<f4" for f in formats):
        # The common layout (and ours): one reshape instead of six field gathers.
        flat = np.frombuffer(data, dtype="<f4", count=num_points * 6, offset=offset)
        return np.ascontiguousarray(flat.reshape(num_points, 6).T)
    records = np.frombuffer(data, dtype=dtype, count=num_points, offset=offset)
    out = np.empty((6, num_points), dtype=np.float32)
    for row, name in enumerate(PCD_FIELDS):
        out[row] = records[name]
    return out


def write_pcd(path, points: np.ndarray) -> None:
    """Write (6, N) points (x, y, z, intensity, ring, lidar_info) as a binary float32 PCD (atomically)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[0] != 6:
        raise ValueError(f"{path}: expected points of shape (6, N), got {points.shape}")
    n = points.shape[1]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(PCD_FIELDS)}\n"
        "SIZE 4 4 4 4 4 4\n"
        "TYPE F F F F F F\n"
        "COUNT 1 1 1 1 1 1\n"
        f"WIDTH {n}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\n"
        "DATA binary\n"
    )
    body = np.ascontiguousarray(points.T, dtype="<f4").tobytes()
    atomic_write_bytes(path, header.encode("ascii") + body)


# ----------------------------------------------------------------------------------------------------- calibration

@dataclass
class CameraCalibration:
    """Pinhole camera with its camera->ego extrinsics, as stored in a frame's `cams[<CHANNEL>]` entry."""

    intrinsics: np.ndarray  # (3, 3) K
    sensor2lidar_rotation: np.ndarray  # (3, 3), p_ego = R p_cam + t
    sensor2lidar_translation: np.ndarray  # (3,)
    distortion: np.ndarray  # (5,) k1 k2 p1 p2 k3; NAVSIM never undistorts

    def __post_init__(self):
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64).reshape(3, 3)
        self.sensor2lidar_rotation = np.asarray(self.sensor2lidar_rotation, dtype=np.float64).reshape(3, 3)
        self.sensor2lidar_translation = np.asarray(self.sensor2lidar_translation, dtype=np.float64).reshape(3)
        self.distortion = np.asarray(self.distortion, dtype=np.float64).reshape(5)

    @classmethod
    def from_cam_dict(cls, cam: dict) -> "CameraCalibration":
        """Build from a pickle `cams[<CHANNEL>]` dict (keys cam_intrinsic, sensor2lidar_*, distortion)."""
        return cls(intrinsics=cam["cam_intrinsic"], sensor2lidar_rotation=cam["sensor2lidar_rotation"],
                   sensor2lidar_translation=cam["sensor2lidar_translation"], distortion=cam["distortion"])

    def to_cam_dict(self, data_path: str) -> dict:
        """The pickle `cams[<CHANNEL>]` entry for an image at `data_path` (relative to the sensor folder)."""
        return {
            "data_path": str(data_path),
            "sensor2lidar_rotation": self.sensor2lidar_rotation.copy(),
            "sensor2lidar_translation": self.sensor2lidar_translation.copy(),
            "cam_intrinsic": self.intrinsics.copy(),
            "distortion": self.distortion.copy(),
        }


def project_points(points_ego: np.ndarray, calib: CameraCalibration, image_hw) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) (u right, v down) of ego-frame points (N, 3) and whether each is visible.

    Visible = in front of the camera (depth > 1e-3 m, NAVSIM's threshold) and inside the image of size (H, W).
    Pixel coordinates of points behind the camera are meaningless; use `valid`.
    """
    points = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3)
    # p_cam = R^T (p - t), written for row vectors as (p - t) @ R
    p_cam = (points - calib.sensor2lidar_translation) @ calib.sensor2lidar_rotation
    depth = p_cam[:, 2]
    in_front = depth > _MIN_DEPTH
    safe_depth = np.where(in_front, depth, 1.0)
    pix = p_cam @ calib.intrinsics.T
    uv = pix[:, :2] / safe_depth[:, None]
    height, width = image_hw[0], image_hw[1]
    valid = in_front & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return uv, valid
