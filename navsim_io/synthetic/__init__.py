"""The synthetic NAVSIM world: a procedural town, traffic, an expert ego and sensors, written as a NAVSIM dataset.

`generate_dataset(out, preset, seed, workers)` writes one; `ensure_dataset(root=None, preset="default")` returns
the dataset root, generating it on first use (every command that finds no data calls it).
"""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path

from navsim_io.paths import default_synthetic_root
from navsim_io.synthetic.presets import PRESETS, Preset, get_preset
from navsim_io.synthetic.writer import MARKER
from navsim_io.synthetic.writer import generate_dataset as _generate

__all__ = ["PRESETS", "Preset", "get_preset", "generate_dataset", "ensure_dataset", "dataset_info"]


def generate_dataset(out, preset: str | Preset = "default", seed: int = 0, workers: int = 1,
                     progress: bool = True) -> dict:
    """Write a synthetic dataset to `out` (maps, logs, sensors, splits); returns its statistics."""
    preset = get_preset(preset) if isinstance(preset, str) else preset
    return _generate(out, preset, seed=seed, workers=workers, progress=progress)


def dataset_info(root) -> dict | None:
    """The synthetic_dataset.json of a generated dataset, None if `root` holds none."""
    path = Path(root) / MARKER
    return json.loads(path.read_text()) if path.exists() else None


def ensure_dataset(root=None, preset: str = "default", seed: int = 0, workers: int | None = None) -> Path:
    """The dataset root, generating the `preset` dataset there first if none is there (or one was interrupted).

    An existing complete dataset is never replaced implicitly, even if it was made with another preset or seed
    (a note says so); regenerate explicitly with tools/make_synthetic.py. A lock file next to the root makes
    concurrent callers wait for one generation instead of racing.
    """
    root = Path(root) if root is not None else default_synthetic_root()
    if dataset_info(root) is None:
        root.parent.mkdir(parents=True, exist_ok=True)
        with open(root.parent / f".{root.name}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if dataset_info(root) is None:
                workers = workers or min(2, os.cpu_count() or 1)
                print(f"[synthetic] generating the '{preset}' synthetic dataset into {root} (workers={workers}) ...")
                generate_dataset(root, preset, seed=seed, workers=workers)
    info = dataset_info(root)
    if info["preset"]["name"] != preset or info["seed"] != seed:
        print(f"[synthetic] note: {root} holds the '{info['preset']['name']}' dataset (seed {info['seed']}), "
              f"not '{preset}' (seed {seed}); using it as it is")
    return root
