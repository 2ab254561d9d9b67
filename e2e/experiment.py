"""One directory per run, so that every output (checkpoints, logs, scores, renders) sits next to the config and the
provenance that produced it.

Layout of `<exp_root>/<name>/`:

    config.yaml        the resolved config (exactly what ran)
    metadata.json      git commit, package versions, metric version, command line, time
    checkpoints/       last.pt (every epoch), best.pt (best `train.monitor`), epoch_NNN.pt (if asked)
    logs/              steps.jsonl (per logged step), epochs.csv (per epoch losses and epoch metrics such as
                       val_pdms), tensorboard/ (the same values as TensorBoard event files)
    curves.png         one panel per epoch value, redrawn every epoch

`<exp_root>` is `$NAVSIM_EXP_ROOT` when set (as in NAVSIM), else `<repo>/exp`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping

from navsim_io.config import ConfigError, dump_config
from navsim_io.paths import DatasetPaths
from navsim_io.provenance import run_stamp
from navsim_io.fileio import atomic_write_bytes

# The model side of the stack, on top of the evaluator's stamp packages (navsim_io never imports torch, so it does
# not list it); versions are read from package metadata, nothing is imported.
MODEL_PACKAGES = ("torch", "torchvision", "timm", "einops", "opencv-python-headless", "pyyaml", "tensorboard",
                  "matplotlib")


def experiment_root() -> Path:
    """`$NAVSIM_EXP_ROOT` if set, else `<repo>/exp` (navsim_io.paths' rule)."""
    return DatasetPaths.resolve(split="").exp_root


def run_metadata(metric_version: str | None = None, **extra: Any) -> dict[str, Any]:
    """Provenance for any output (`navsim_io.provenance.run_stamp` with the torch stack's versions)."""
    return run_stamp(MODEL_PACKAGES, metric_version, **extra)


def write_text_atomic(path: Path, text: str) -> None:
    """UTF-8 text via navsim_io's temporary file + os.replace, so a crash never leaves a half-written file."""
    atomic_write_bytes(path, text.encode("utf-8"))


def safe_experiment_name(name: Any, root: str | Path, key: str = "name") -> str:
    """`name` as a directory name directly under `root`, or ConfigError naming `key`.

    Refused: non-strings (an int such as 2024 is taken as its digits), empty names, path separators, '.' / '..',
    a leading '~', control characters, and a name whose resolved path (symlinks followed) leaves `root`, so that
    no experiment writes outside exp_root."""
    if isinstance(name, int) and not isinstance(name, bool):
        name = str(name)
    if not isinstance(name, str):
        raise ConfigError(f"{key} must be a plain directory name (a string), got {name!r}")
    separators = {"/", "\\", os.sep, os.altsep or "/"}
    problem = None
    if not name.strip():
        problem = "it is empty"
    elif any(sep in name for sep in separators):
        problem = "it contains a path separator"
    elif name in (".", ".."):
        problem = "it is '.' or '..'"
    elif name.startswith("~"):
        problem = "it starts with '~'"
    elif any(ord(ch) < 32 or ord(ch) == 127 for ch in name):
        problem = "it contains control characters"
    else:
        base = Path(root).expanduser().resolve()
        target = (base / name).resolve()
        if target.parent != base:
            problem = f"it resolves to {target}, outside {base}"
    if problem:
        raise ConfigError(f"{key}={name!r} must be a single plain directory name under exp_root ({problem}); "
                          f"choose e.g. {key}=my_run")
    return name


class Experiment:
    """Paths of one run's directory; `prepare` writes config.yaml and metadata.json."""

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)

    @classmethod
    def named(cls, name: str, root: str | Path | None = None, key: str = "name") -> "Experiment":
        """`<root>/<name>` (root: experiment_root()); `name` must be one plain path component that stays inside
        root (ConfigError naming `key` otherwise)."""
        root = Path(root) if root is not None else experiment_root()
        return cls(root / safe_experiment_name(name, root, key))

    @property
    def config_path(self) -> Path:
        return self.dir / "config.yaml"

    @property
    def metadata_path(self) -> Path:
        return self.dir / "metadata.json"

    @property
    def checkpoints_dir(self) -> Path:
        return self.dir / "checkpoints"

    @property
    def logs_dir(self) -> Path:
        return self.dir / "logs"

    @property
    def last_checkpoint(self) -> Path:
        return self.checkpoints_dir / "last.pt"

    @property
    def best_checkpoint(self) -> Path:
        return self.checkpoints_dir / "best.pt"

    def subdir(self, name: str) -> Path:
        """A named output folder inside the run (e.g. `eval`, `renders`), created on demand."""
        path = self.dir / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def prepare(self, config: Mapping, metric_version: str | None = None, **extra: Any) -> dict[str, Any]:
        """Create the layout and (re)write config.yaml + metadata.json; returns the metadata written."""
        for path in (self.dir, self.checkpoints_dir, self.logs_dir):
            path.mkdir(parents=True, exist_ok=True)
        meta = run_metadata(metric_version=metric_version, experiment_dir=str(self.dir), **extra)
        write_text_atomic(self.config_path, dump_config(config))
        write_text_atomic(self.metadata_path, json.dumps(meta, indent=2, sort_keys=True) + "\n")
        return meta

    def __repr__(self) -> str:
        return f"Experiment({str(self.dir)!r})"
