"""tools/check_dataset.py: finds missing/corrupt sensor files, bad or missing logs, unknown tokens, maps, routes."""

import csv
import enum
import pickle
import sys
import types

import pytest
from io_fixtures import write_dataset

from navsim_io.scene import SceneFilter
from navsim_io.splits import write_split

from tools import check_dataset


@pytest.fixture()
def dataset(tmp_path):
    logs = write_dataset(tmp_path, split="test", num_logs=2, num_frames=15, sensors=True, image_hw=(18, 32),
                         num_points=20, channels=("CAM_F0", "CAM_L0", "CAM_R0"))
    return tmp_path, logs


def _run(root, *args, maps_root=None):
    report = root / "report.csv"
    argv = [f"data_root={root}", f"report={report}", *args]
    if maps_root:
        argv.append(f"maps_root={maps_root}")
    code = check_dataset.main(argv)
    with open(report) as f:
        return code, list(csv.DictReader(f))


def test_clean_dataset_passes(dataset, capsys):
    root, logs = dataset
    code, rows = _run(root, "data_split=test", f"maps_root={root / 'no_maps'}")
    assert code == 1  # an explicitly given maps root that does not exist is a finding
    assert {r["status"] for r in rows} == {"map"}
    code, rows = _run(root, "data_split=test")
    assert code == 0 and len(rows) == 4 and {r["status"] for r in rows} == {"ok"}  # 2 windows per 15-frame log
    out = capsys.readouterr().out
    assert "4 tokens" in out and "ok 4" in out and "maps: skipped" in out


def test_missing_and_corrupt_files_are_reported_per_token(dataset, capsys):
    root, logs = dataset
    names = list(logs)
    frames = logs[names[0]]
    blobs = root / "sensor_blobs" / "test"
    (blobs / frames[3]["cams"]["CAM_L0"]["data_path"]).unlink()  # current frame of window 0
    (blobs / frames[2]["cams"]["CAM_F0"]["data_path"]).unlink()  # history frame of window 0
    cloud = blobs / logs[names[1]][3]["lidar_path"]
    cloud.write_bytes(cloud.read_bytes()[:-4])
    code, rows = _run(root, "data_split=test")
    assert code == 1
    by_token = {r["token"]: r for r in rows}
    bad0 = by_token[frames[3]["token"]]
    assert bad0["status"] == "missing_sensor" and bad0["missing_files"] == "1"
    assert f"frame 3 cam_l0: missing {blobs / frames[3]['cams']['CAM_L0']['data_path']}" in bad0["problems"]
    bad1 = by_token[logs[names[1]][3]["token"]]
    assert bad1["status"] == "corrupt_sensor" and "point block truncated" in bad1["problems"]
    assert sum(r["status"] == "ok" for r in rows) == 2
    code, rows = _run(root, "data_split=test", "frames=history", "parse=false", "sensors=cam_f0")
    # windows start at frames 0 and 1, so history frame 2 belongs to both; CAM_L0 is no longer required
    assert [r["status"] for r in rows] == ["missing_sensor", "missing_sensor", "ok", "ok"] and code == 1
    out = capsys.readouterr().out
    assert "missing sensor files 1 (1 tokens)" in out and "missing sensor files 2 (2 tokens)" in out


def test_split_with_missing_log_bad_log_and_unknown_token(dataset):
    root, logs = dataset
    names = list(logs)
    tokens = [logs[names[0]][3]["token"], "feedfacefeedface"]
    write_split(root / "splits", "mytest", "test",
                SceneFilter(log_names=[names[0], names[1], "2099.01.01_missing"], tokens=tokens))
    with open(root / "navsim_logs" / "test" / f"{names[1]}.pkl", "wb") as f:
        pickle.dump([{"token": "x"}], f)
    code, rows = _run(root, "split=mytest")
    assert code == 1
    status = {(r["status"], r["token"] or r["log_name"]) for r in rows}
    assert status == {("ok", tokens[0]), ("bad_log", names[1]), ("missing_log", "2099.01.01_missing"),
                      ("missing_token", "feedfacefeedface")}
    bad_log = next(r for r in rows if r["status"] == "bad_log")
    assert "field 'frame_idx' expected int" not in bad_log["problems"]  # reading reports NAVSIM's keys first
    assert "field 'timestamp' is missing" in bad_log["problems"]


def test_map_and_route_checks(dataset, monkeypatch):
    root, logs = dataset
    known = {"1001"}  # the fixture routes use 1001 and 1002

    class Layer(enum.IntEnum):
        ROADBLOCK = 17
        ROADBLOCK_CONNECTOR = 18

    class FakeMap:
        def get_map_object(self, object_id, layer):
            return object() if object_id in known else None

    opened = []
    fake = types.ModuleType("navsim_io.maps")
    fake.SemanticMapLayer = Layer
    fake.get_map_api = lambda root, name: opened.append(name) or FakeMap()
    monkeypatch.setitem(sys.modules, "navsim_io.maps", fake)
    (root / "maps").mkdir()
    code, rows = _run(root, "data_split=test")
    assert code == 1 and {r["status"] for r in rows} == {"route"}
    assert "route roadblock ids not in map 'us-nv-las-vegas-strip': ['1002']" in rows[0]["problems"]
    assert opened == ["us-nv-las-vegas-strip"]  # each map opened once
    known.add("1002")
    code, rows = _run(root, "data_split=test", "max_tokens=1")
    assert code == 0 and len(rows) == 1

    def broken(root, name):
        raise ValueError("bad gpkg")

    fake.get_map_api = broken
    code, rows = _run(root, "data_split=test")
    assert {r["status"] for r in rows} == {"map"} and "does not load" in rows[0]["problems"] and code == 1


def test_argument_errors_exit_2_with_a_message(dataset, capsys):
    root, _ = dataset
    report = root / "r.csv"
    for args, message in ((["data_split=test", "sensors=cam_x"], "unknown sensor(s) ['cam_x']"),
                          (["data_split=test", "frames=future"], "frames=future must be one of"),
                          (["data_split=nosuch"], "navsim_logs/nosuch does not exist"),
                          (["split=nosuch"], "nosuch.yaml: split file does not exist (splits in"),
                          (["bogus=1"], "unknown config key 'bogus'")):
        assert check_dataset.main([f"data_root={root}", f"report={report}", *args]) == 2
        assert message in capsys.readouterr().err
    assert not report.exists()


def test_with_a_real_nuplan_maps_root(tmp_path):
    """End to end with the project's GeoPackage writer: roadblock 100 and roadblock connector 510 exist, 999 not."""
    from test_maps import build_fixture_layers

    from navsim_io.maps.writer import write_maps_root

    write_maps_root(tmp_path / "maps", {"us-nv-las-vegas-strip": build_fixture_layers()})
    write_dataset(tmp_path, split="test", num_logs=1, num_frames=14, roadblock_ids=("100", "510"))
    code, rows = _run(tmp_path, "data_split=test", "sensors=none")
    assert code == 0 and [r["status"] for r in rows] == ["ok"]
    write_dataset(tmp_path, split="test", num_logs=1, num_frames=14, roadblock_ids=("100", "999"))
    code, rows = _run(tmp_path, "data_split=test", "sensors=none")
    assert code == 1 and "not in map 'us-nv-las-vegas-strip': ['999']" in rows[0]["problems"]


def test_lidar_with_non_finite_points_is_corrupt_beyond_the_threshold(dataset):
    import numpy as np

    from navsim_io.sensors import read_pcd, write_pcd

    root, logs = dataset
    frames = next(iter(logs.values()))
    cloud = root / "sensor_blobs" / "test" / frames[3]["lidar_path"]
    points = read_pcd(cloud)  # 20 points
    points[0, :10] = np.nan  # half the points have NaN x
    write_pcd(cloud, points)
    code, rows = _run(root, "data_split=test", "sensors=lidar_pc")
    bad = next(r for r in rows if r["token"] == frames[3]["token"])
    assert code == 1 and bad["status"] == "corrupt_sensor" and bad["corrupt_files"] == "1"
    assert (f"frame 3 lidar_pc: corrupt {cloud}: 10 of 20 points (50.0%) have non-finite values, more than "
            "max_nonfinite_lidar=0.001") in bad["problems"]
    points[0, :10] = points[1, :10]
    points[2, 4] = np.inf  # 1 of 20 = 5 %: above the default, below an explicit 0.1
    write_pcd(cloud, points)
    code, rows = _run(root, "data_split=test", "sensors=lidar_pc")
    assert code == 1 and "1 of 20 points (5.0%)" in next(r for r in rows if r["status"] != "ok")["problems"]
    code, rows = _run(root, "data_split=test", "sensors=lidar_pc", "max_nonfinite_lidar=0.1")
    assert code == 0 and {r["status"] for r in rows} == {"ok"}


def test_non_finite_log_values_and_shared_tokens_are_bad_logs(dataset):
    root, logs = dataset
    names = list(logs)
    log_dir = root / "navsim_logs" / "test"
    frames = logs[names[1]]
    frames[6]["ego_dynamic_state"] = [float("inf"), 0.0, 0.0, 0.0]
    with open(log_dir / f"{names[1]}.pkl", "wb") as f:
        pickle.dump(frames, f)
    duplicate = log_dir / "2099.12.31.00.00.00_veh-99_00000_00001.pkl"  # sorted last: a copy of log 0
    duplicate.write_bytes((log_dir / f"{names[0]}.pkl").read_bytes())
    code, rows = _run(root, "data_split=test", "sensors=none")
    assert code == 1
    bad = {r["log_name"]: r["problems"] for r in rows if r["status"] == "bad_log"}
    assert set(bad) == {names[1], duplicate.stem}
    assert (f"frame 6 token {frames[6]['token']}: field 'ego_dynamic_state' contains non-finite values"
            in bad[names[1]])
    assert (f"{duplicate}: frame 0 token {logs[names[0]][0]['token']}: field 'token' is also a frame token of "
            f"{log_dir / (names[0] + '.pkl')}") in bad[duplicate.stem]
    assert [r["status"] for r in rows if r["status"] != "bad_log"] == ["ok", "ok"]  # log 0's windows, once


def test_option_values_are_validated(dataset, capsys):
    root, _ = dataset
    for args, message in ((["max_tokens=-1"], "option 'max_tokens' must be an integer >= 0, got int -1"),
                          (["max_tokens=some"], "option 'max_tokens' must be an integer >= 0, got str 'some'"),
                          (["max_nonfinite_lidar=2"], "option 'max_nonfinite_lidar' must be a finite number in [0, 1]"),
                          (["parse=maybe"], "option 'parse' must be true or false, got str 'maybe'")):
        assert check_dataset.main([f"data_root={root}", f"report={root / 'r.csv'}", "data_split=test", *args]) == 2
        assert message in capsys.readouterr().err
