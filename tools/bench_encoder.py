"""Benchmark the TransFuser encoder and its data path on CPU.

    python tools/bench_encoder.py                                  # paper + CPU configs, 480x270 test cameras
    python tools/bench_encoder.py width=1920 height=1080 threads=2 paper_batch=4 cpu_batch=16 workers=2

Prints, for configs/transfuser.yaml (paper) and configs/transfuser_cpu.yaml:
  - inference latency at batch 1 (median of `runs`),
  - one training step (forward + TransFuser loss + backward + Adam) at `paper_batch` / `cpu_batch`;
and for the CPU config's builders on a synthetic dataset written with the tests' writers (`frames` frames of one log,
front cameras at width x height, `points` LiDAR points):
  - feature-cache build rate (tokens/s, `workers` processes) and Dataset read rate (samples/s),
  - how many training steps per second the read rate could feed (it must not be the bottleneck).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import torch

from demo_cli import run_command
from e2e.agents import build_agent
from e2e.data import CacheOnlyDataset, build_feature_cache, collate
from e2e.summary import (
    dummy_features,
    dummy_targets,
    feature_config,
    median_seconds,
    training_step,
)
from navsim_io.config import load_config, parse_tool_args

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from test_features import scene_loader, write_e2e_dataset

DEFAULTS = {"threads": 1, "runs": 3, "paper_batch": 2, "cpu_batch": 8, "steps": 3, "width": 480, "height": 270,
            "points": 30000, "frames": 40, "workers": 2, "out": None}


def bench_model(name: str, config: dict, batch: int, runs: int, steps: int) -> dict[str, float]:
    torch.manual_seed(0)
    agent = build_agent(config["agent"], config)
    agent.eval()
    single = dummy_features(agent, 1)
    with torch.no_grad():
        latency = median_seconds(lambda: agent(single), runs)
    agent.train()
    optimizer = agent.get_optimizers()
    features, targets = dummy_features(agent, batch), dummy_targets(feature_config(agent), batch)
    step_time = median_seconds(lambda: training_step(agent, optimizer, features, targets), steps)
    print(f"{name:<8s} params {sum(p.numel() for p in agent.parameters()):>11,d}  camera "
          f"{config['camera_width']}x{config['camera_height']}  latency(b=1) {1000 * latency:8.1f} ms  "
          f"train step(b={batch}) {step_time:7.2f} s  ({batch / step_time:6.2f} samples/s)")
    return {"latency": latency, "step": step_time, "samples_per_s": batch / step_time}


def bench_data(config: dict, options: dict, root: Path, train_samples_per_s: float) -> None:
    paths = write_e2e_dataset(root, num_frames=options["frames"], image_hw=(options["height"], options["width"]),
                              num_points=options["points"])
    agent = build_agent(config["agent"], config)
    loader = scene_loader(paths, agent.get_sensor_config())
    features, targets = agent.get_feature_builders(), agent.get_target_builders()
    cache = root / "cache"
    start = time.perf_counter()
    stats = build_feature_cache(loader, features, targets, cache, workers=options["workers"], progress=False)
    build = time.perf_counter() - start
    start = time.perf_counter()
    reused = build_feature_cache(loader, features, targets, cache, workers=1, progress=False)
    check = time.perf_counter() - start
    dataset = CacheOnlyDataset(cache, features, targets)
    start = time.perf_counter()
    batch = collate([dataset[i] for i in range(len(dataset))])
    read = time.perf_counter() - start
    size = sum(p.stat().st_size for p in cache.rglob("*.safetensors")) / len(dataset)
    print(f"feature cache: {stats['tokens']} tokens at {options['width']}x{options['height']} cameras, "
          f"{options['points']} points: build {stats['tokens'] / build:.1f} tokens/s ({options['workers']} workers), "
          f"reuse check {reused['tokens'] / check:.0f} tokens/s, {size / 1024:.0f} KiB/token")
    print(f"dataset read: {len(dataset) / read:.0f} samples/s (one process; batch keys "
          f"{sorted(batch[0]) + sorted(batch[1])}) = {len(dataset) / read / train_samples_per_s:.0f}x the CPU "
          f"config's training throughput")


def main(argv=None) -> int:
    return run_command(lambda: run(argv), on_interrupt="rerun the same command")


def run(argv) -> int:
    options = parse_tool_args(argv, DEFAULTS, __doc__)
    torch.set_num_threads(int(options["threads"]))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    paper = load_config(REPO / "configs" / "transfuser.yaml")
    cpu = load_config(REPO / "configs" / "transfuser_cpu.yaml")
    bench_model("paper", paper, int(options["paper_batch"]), int(options["runs"]), int(options["steps"]))
    small = bench_model("cpu", cpu, int(options["cpu_batch"]), int(options["runs"]), int(options["steps"]))
    if options["out"]:
        bench_data(cpu, options, Path(options["out"]), small["samples_per_s"])
    else:
        with tempfile.TemporaryDirectory() as tmp:
            bench_data(cpu, options, Path(tmp), small["samples_per_s"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
