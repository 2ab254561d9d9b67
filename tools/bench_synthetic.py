"""Benchmark the synthetic world: generation speed (frames/s) and dataset size, per preset.

    python tools/bench_synthetic.py presets=tiny,default,large logs=2 workers=1

Each preset is generated with `logs` test logs (its own resolution, LiDAR and traffic) into a temporary folder; the
full-preset time and size are projected from the measured per-frame figures (maps are written once per dataset
and counted separately).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

from navsim_io.config import parse_tool_args
from navsim_io.synthetic import generate_dataset, get_preset

DEFAULTS = {"presets": "tiny,default,large", "logs": 2, "workers": 1, "seed": 0}


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main(argv=None) -> None:
    cfg = parse_tool_args(argv, DEFAULTS, __doc__)
    names = [n for n in str(cfg["presets"]).split(",") if n]
    print(f"{'preset':8} {'frames':>6} {'s':>7} {'frames/s':>9} {'KB/frame':>9} {'maps MB':>8} "
          f"{'full: frames':>12} {'est. min @2 workers':>20} {'est. MB':>8}")
    for name in names:
        full = get_preset(name)
        preset = get_preset(name, train_logs=0, val_logs=0, test_logs=int(cfg["logs"]))
        out = Path(tempfile.mkdtemp(prefix=f"bench_synthetic_{name}_"))
        try:
            start = time.perf_counter()
            meta = generate_dataset(out, preset, seed=int(cfg["seed"]), workers=int(cfg["workers"]), progress=False)
            elapsed = time.perf_counter() - start
            maps = _size(out / "maps")
            data = _size(out) - maps
        finally:
            shutil.rmtree(out, ignore_errors=True)
        frames = meta["frames"]
        full_frames = (full.train_logs + full.val_logs + full.test_logs) * full.frames_per_log
        per_frame_s = elapsed / frames * int(cfg["workers"])
        print(f"{name:8} {frames:6d} {elapsed:7.1f} {frames / elapsed:9.2f} {data / frames / 1e3:9.1f} "
              f"{maps / 1e6:8.1f} {full_frames:12d} {full_frames * per_frame_s / 2 / 60:20.1f} "
              f"{(full_frames * data / frames + maps) / 1e6:8.0f}")


if __name__ == "__main__":
    main(sys.argv[1:])
