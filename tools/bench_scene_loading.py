"""Benchmark SceneLoader: scenes/s without sensors and with the 3 front cameras + LiDAR.

    python tools/bench_scene_loading.py                          # 4 logs x 60 frames, 480x270 cameras, 30k points
    python tools/bench_scene_loading.py logs=8 frames=100 width=1920 height=1080 runs=3

Writes a synthetic dataset with the project's own writers (the same builders the navsim_io tests use) into a
temporary folder (or `out=`), then times `get_scene_from_token` and `get_agent_input_from_token` over every
token, several runs, and prints the median rates. Targets: >= 200 scenes/s without sensors, >= 20 scenes/s with
CAM_F0/L0/R0 + LiDAR of the current frame (what TransFuser-style agents request).
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

from demo_cli import run_command
from navsim_io.config import parse_tool_args
from navsim_io.paths import DatasetPaths
from navsim_io.scene import SceneFilter, SceneLoader, SensorConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from io_fixtures import write_dataset  # noqa: E402  (the tests' dataset builders, reused so both measure the same data)

DEFAULTS = {"logs": 4, "frames": 60, "width": 480, "height": 270, "points": 30000, "runs": 5, "out": None,
            "frame_interval": 1}


def front_cameras_and_lidar(current: int) -> SensorConfig:
    config = SensorConfig.build_no_sensors()
    config.cam_f0 = config.cam_l0 = config.cam_r0 = config.lidar_pc = [current]
    return config


def _rate(loader: SceneLoader, method: str, runs: int) -> float:
    """Median scenes/s of calling `method` on every token, over `runs` passes."""
    rates = []
    for _ in range(runs):
        start = time.perf_counter()
        for token in loader.tokens:
            getattr(loader, method)(token)
        rates.append(len(loader.tokens) / (time.perf_counter() - start))
    return statistics.median(rates)


def run(options: dict, root: Path) -> dict:
    start = time.perf_counter()
    write_dataset(root, split="bench", num_logs=options["logs"], num_frames=options["frames"], sensors=True,
                  image_hw=(options["height"], options["width"]), num_points=options["points"],
                  channels=("CAM_F0", "CAM_L0", "CAM_R0"))
    written = time.perf_counter() - start
    scene_filter = SceneFilter(frame_interval=options["frame_interval"])
    bench = DatasetPaths.resolve("bench", data_root=root, env={})
    logs, blobs = bench.navsim_logs, bench.sensor_blobs
    start = time.perf_counter()
    plain = SceneLoader(logs, blobs, scene_filter)
    index_time = time.perf_counter() - start
    sensors = SceneLoader(logs, blobs, scene_filter, front_cameras_and_lidar(scene_filter.num_history_frames - 1))
    runs = options["runs"]
    return {
        "scenes": len(plain.tokens), "write_s": written, "index_s": index_time,
        "scene_no_sensors": _rate(plain, "get_scene_from_token", runs),
        "agent_input_no_sensors": _rate(plain, "get_agent_input_from_token", runs),
        "scene_3cams_lidar": _rate(sensors, "get_scene_from_token", max(1, runs // 2)),
        "agent_input_3cams_lidar": _rate(sensors, "get_agent_input_from_token", max(1, runs // 2)),
    }


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: print_results(argv), on_interrupt="rerun the same command")


def print_results(argv: list[str] | None) -> int:
    options = parse_tool_args(argv, DEFAULTS, __doc__)
    if options["out"]:
        result = run(options, Path(options["out"]))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            result = run(options, Path(tmp))
    print(f"dataset: {options['logs']} logs x {options['frames']} frames, 3 cameras {options['width']}x"
          f"{options['height']} + LiDAR {options['points']} points; {result['scenes']} scenes "
          f"(written in {result['write_s']:.1f} s, indexed in {result['index_s'] * 1000:.0f} ms)")
    print(f"get_scene_from_token       no sensors      : {result['scene_no_sensors']:8.0f} scenes/s (target >= 200)")
    print(f"get_agent_input_from_token no sensors      : {result['agent_input_no_sensors']:8.0f} scenes/s")
    print(f"get_scene_from_token       3 cams + LiDAR  : {result['scene_3cams_lidar']:8.1f} scenes/s (target >= 20)")
    print(f"get_agent_input_from_token 3 cams + LiDAR  : {result['agent_input_3cams_lidar']:8.1f} scenes/s")
    print(f"(median of {options['runs']} runs without sensors, {max(1, options['runs'] // 2)} with; one process)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
