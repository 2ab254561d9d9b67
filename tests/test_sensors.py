"""Camera JPEGs, binary PCDs (header honoured, bad files named) and camera projection against hand-computed pixels."""

import re

import numpy as np
import pytest
from io_fixtures import camera_rig

from navsim_io.sensors import (
    PCD_FIELDS,
    CameraCalibration,
    PCDFormatError,
    project_points,
    read_jpeg,
    read_pcd,
    write_jpeg,
    write_pcd,
)


def _header(fields, sizes, types, counts, n, data="binary"):
    return ("VERSION 0.7\n# a comment\n"
            f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
            f"COUNT {' '.join(map(str, counts))}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
            f"DATA {data}\n").encode()


def _points(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return np.vstack([rng.normal(0, 20, (3, n)), rng.uniform(0, 255, (1, n)), rng.integers(0, 64, (1, n)),
                      rng.integers(0, 5, (1, n))]).astype(np.float32)


def test_jpeg_round_trip_keeps_rgb_order(tmp_path):
    yy, xx = np.mgrid[0:48, 0:64]
    image = np.stack([xx * 4, yy * 5, np.full_like(xx, 200)], axis=-1).astype(np.uint8)
    write_jpeg(tmp_path / "a" / "img.jpg", image, quality=95)
    back = read_jpeg(tmp_path / "a" / "img.jpg")
    assert back.dtype == np.uint8 and back.shape == (48, 64, 3)
    assert np.abs(back.astype(int) - image).mean() < 2.0
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 255
    write_jpeg(tmp_path / "red.jpg", red)
    r, g, b = read_jpeg(tmp_path / "red.jpg")[8, 8].tolist()
    assert r > 240 and g < 16 and b < 16


def test_jpeg_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.jpg"):
        read_jpeg(tmp_path / "nothere.jpg")
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(ValueError, match=r"bad\.jpg: not a decodable JPEG"):
        read_jpeg(tmp_path / "bad.jpg")
    with pytest.raises(ValueError, match=r"x\.jpg: expected uint8 \(H, W, 3\) RGB image, got float64"):
        write_jpeg(tmp_path / "x.jpg", np.zeros((4, 4, 3)))


def test_pcd_round_trip_exact(tmp_path):
    points = _points(1234)
    write_pcd(tmp_path / "p.pcd", points)
    back = read_pcd(tmp_path / "p.pcd")
    assert back.dtype == np.float32 and back.shape == (6, 1234)
    np.testing.assert_array_equal(back, points)
    write_pcd(tmp_path / "empty.pcd", np.zeros((6, 0), np.float32))
    assert read_pcd(tmp_path / "empty.pcd").shape == (6, 0)


def test_pcd_reader_honours_header_types_order_and_extra_fields(tmp_path):
    """A file written by another tool: other field order, integer/double types, an extra field, trailing bytes."""
    n = 20
    points = _points(n)
    names = ["ring", "x", "y", "z", "timestamp", "intensity", "lidar_info"]
    formats = ["<u2", "<f8", "<f8", "<f4", "<f8", "u1", "<i4"]
    rec = np.zeros(n, dtype=np.dtype({"names": names, "formats": formats}))
    for row, name in enumerate(PCD_FIELDS):
        rec[name] = points[row]
    rec["timestamp"] = 1.5
    header = _header(names, [2, 8, 8, 4, 8, 1, 4], ["U", "F", "F", "F", "F", "U", "I"], [1] * 7, n)
    (tmp_path / "other.pcd").write_bytes(header + rec.tobytes() + b"\x00" * 7)
    back = read_pcd(tmp_path / "other.pcd")
    expected = np.stack([rec[name].astype(np.float32) for name in PCD_FIELDS])
    np.testing.assert_array_equal(back, expected)
    np.testing.assert_allclose(back[:3], points[:3], rtol=1e-6)


@pytest.mark.parametrize("data, message", [("ascii", "DATA is 'ascii', only 'binary'"),
                                           ("binary_compressed", "DATA is 'binary_compressed'")])
def test_pcd_rejects_non_binary_data(tmp_path, data, message):
    path = tmp_path / "bad.pcd"
    path.write_bytes(_header(PCD_FIELDS, [4] * 6, ["F"] * 6, [1] * 6, 2, data) + b"1 2 3 4 5 6\n")
    with pytest.raises(PCDFormatError, match=re.escape(f"{path}: PCD {message}")):
        read_pcd(path)


def test_pcd_errors_name_file_and_problem(tmp_path):
    good = _header(PCD_FIELDS, [4] * 6, ["F"] * 6, [1] * 6, 10) + _points(10).T.tobytes()
    (tmp_path / "trunc.pcd").write_bytes(good[:-9])
    with pytest.raises(PCDFormatError, match=r"trunc\.pcd: PCD point block truncated: POINTS 10 x 24 bytes = 240 "
                                             r"bytes expected, 231 present"):
        read_pcd(tmp_path / "trunc.pcd")
    (tmp_path / "count.pcd").write_bytes(_header(PCD_FIELDS, [4] * 6, ["F"] * 6, [1, 1, 1, 2, 1, 1], 1))
    with pytest.raises(PCDFormatError, match=r"count\.pcd: PCD COUNT must be 1"):
        read_pcd(tmp_path / "count.pcd")
    (tmp_path / "field.pcd").write_bytes(_header(PCD_FIELDS[:5], [4] * 5, ["F"] * 5, [1] * 5, 0))
    with pytest.raises(PCDFormatError, match=r"field\.pcd: PCD lacks required field\(s\) \['lidar_info'\]"):
        read_pcd(tmp_path / "field.pcd")
    (tmp_path / "type.pcd").write_bytes(_header(PCD_FIELDS, [4, 4, 4, 4, 4, 3], ["F"] * 6, [1] * 6, 0))
    with pytest.raises(PCDFormatError, match=r"type\.pcd: PCD field 'lidar_info' has unsupported TYPE F SIZE 3"):
        read_pcd(tmp_path / "type.pcd")
    (tmp_path / "nodata.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(PCDFormatError, match=r"nodata\.pcd: PCD header has no DATA line"):
        read_pcd(tmp_path / "nodata.pcd")
    with pytest.raises(FileNotFoundError, match="absent.pcd"):
        read_pcd(tmp_path / "absent.pcd")
    with pytest.raises(ValueError, match=r"expected points of shape \(6, N\), got \(3, 4\)"):
        write_pcd(tmp_path / "w.pcd", np.zeros((3, 4)))


def test_project_points_hand_computed():
    # Front camera of the fixture rig: at ego (1.5, 0, 1.6) looking along +x; f = 96 / tan(32 deg), c = (96, 54).
    calib = camera_rig(width=192, height=108)["CAM_F0"]
    f = 96.0 / np.tan(np.radians(32.0))
    points = np.array([
        [11.5, 0.0, 1.6],    # 10 m straight ahead -> principal point
        [11.5, 1.0, 1.6],    # 1 m to the left -> u = 96 - f/10
        [6.5, 0.0, 0.6],     # 5 m ahead, 1 m lower -> v = 54 + f/5
        [-5.0, 0.0, 1.6],    # behind the camera
        [11.5, -20.0, 1.6],  # far right, outside the image
    ])
    uv, valid = project_points(points, calib, (108, 192))
    np.testing.assert_allclose(uv[0], [96.0, 54.0], atol=1e-9)
    np.testing.assert_allclose(uv[1], [96.0 - f / 10.0, 54.0], atol=1e-9)
    np.testing.assert_allclose(uv[2], [96.0, 54.0 + f / 5.0], atol=1e-9)
    assert valid.tolist() == [True, True, True, False, False]


def test_project_points_left_camera_and_calibration_dict_round_trip():
    calib = camera_rig()["CAM_L1"]  # looks along +y (yaw 1.57)
    uv, valid = project_points(np.array([[0.0, 10.0, 1.6], [10.0, 0.0, 1.6]]), calib, (108, 192))
    assert valid.tolist() == [True, False]
    np.testing.assert_allclose(uv[0], [96.0, 54.0], atol=0.2)
    entry = calib.to_cam_dict("log/CAM_L1/x.jpg")
    assert entry["data_path"] == "log/CAM_L1/x.jpg"
    again = CameraCalibration.from_cam_dict(entry)
    for name in ("intrinsics", "sensor2lidar_rotation", "sensor2lidar_translation", "distortion"):
        np.testing.assert_array_equal(getattr(again, name), getattr(calib, name))


@pytest.mark.parametrize("old, new, message", [
    ("POINTS 10", "POINTS -7", "PCD header POINTS must be a non-negative integer, got -7"),
    ("POINTS 10", "POINTS lots", "PCD header POINTS must be a non-negative integer, got lots"),
    ("POINTS 10", "POINTS", "PCD header POINTS must have 1 value, got none"),
    ("WIDTH 10", "WIDTH 5", "PCD header POINTS 10 differs from WIDTH x HEIGHT = 5 x 1 = 5"),
    ("HEIGHT 1", "HEIGHT 0", "PCD header HEIGHT must be a positive integer, got 0"),
    ("SIZE 4 4 4 4 4 4", "SIZE 4 4 -4 4 4 4", "PCD header SIZE must be a positive integer per field, got 4 4 -4"),
    ("COUNT 1 1 1 1 1 1", "COUNT 1 1 1 1 1 x", "PCD header COUNT must be a positive integer per field"),
    ("VIEWPOINT", "WIDTH 10\nVIEWPOINT", "PCD header repeats WIDTH"),
])
def test_pcd_header_counts_are_validated(tmp_path, old, new, message):
    path = tmp_path / "bad.pcd"
    good = _header(PCD_FIELDS, [4] * 6, ["F"] * 6, [1] * 6, 10) + _points(10).T.tobytes()
    assert old.encode() in good
    path.write_bytes(good.replace(old.encode(), new.encode(), 1))
    with pytest.raises(PCDFormatError, match=re.escape(f"{path}: {message}")):
        read_pcd(path)


def test_pcd_point_count_from_width_height_or_points_alone(tmp_path):
    points = _points(12)
    body = points.T.tobytes()
    full = _header(PCD_FIELDS, [4] * 6, ["F"] * 6, [1] * 6, 12)
    for drop in (b"POINTS 12\n", b"WIDTH 12\nHEIGHT 1\n"):
        (tmp_path / "p.pcd").write_bytes(full.replace(drop, b"") + body)
        np.testing.assert_array_equal(read_pcd(tmp_path / "p.pcd"), points)
    organised = full.replace(b"WIDTH 12\nHEIGHT 1", b"WIDTH 4\nHEIGHT 3")  # an organised cloud: 4 x 3 = 12
    (tmp_path / "o.pcd").write_bytes(organised + body)
    np.testing.assert_array_equal(read_pcd(tmp_path / "o.pcd"), points)
