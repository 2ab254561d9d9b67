"""Where a dataset lives: explicit paths, then NAVSIM's environment variables, then the synthetic default.

NAVSIM users already have OPENSCENE_DATA_ROOT / NUPLAN_MAPS_ROOT / NAVSIM_EXP_ROOT set (docs/data_format.md);
honouring them means a real download works with no flags, while a fresh clone with nothing set falls back to the
synthetic dataset, which has the same tree:

    <data_root>/navsim_logs/<split>/<log>.pkl   <data_root>/sensor_blobs/<split>/<log>/<CHANNEL>/...
    <data_root>/maps/ (nuplan-maps-v1.0 layout)  <data_root>/splits/ (train_test_split YAMLs, see navsim_io.splits)
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def default_synthetic_root(env: Mapping[str, str] | None = None) -> Path:
    """`$DEMO_E2E_DATA` if set, else `<repo root>/data/synthetic`."""
    env = os.environ if env is None else env
    return Path(env["DEMO_E2E_DATA"]) if env.get("DEMO_E2E_DATA") else REPO_ROOT / "data" / "synthetic"


def logs_dir(data_root, split: str) -> Path:
    """<data_root>/navsim_logs/<split>: the log pickles of one data split (the layout, in one place)."""
    return Path(data_root) / "navsim_logs" / split


def sensor_blobs_dir(data_root, split: str) -> Path:
    """<data_root>/sensor_blobs/<split>: the camera JPEGs and LiDAR PCDs of one data split."""
    return Path(data_root) / "sensor_blobs" / split


@dataclass(frozen=True)
class DatasetPaths:
    """Resolved roots of one split; build with `DatasetPaths.resolve`."""

    split: str
    data_root: Path
    maps_root: Path
    exp_root: Path
    splits_dir: Path
    uses_default_data: bool  # True when neither an argument nor OPENSCENE_DATA_ROOT chose the data root

    @property
    def navsim_logs(self) -> Path:
        return logs_dir(self.data_root, self.split)

    @property
    def sensor_blobs(self) -> Path:
        return sensor_blobs_dir(self.data_root, self.split)

    def for_split(self, data_split: str) -> "DatasetPaths":
        """The same roots for another folder under navsim_logs/ and sensor_blobs/ (a split YAML's data_split)."""
        return replace(self, split=data_split)

    @classmethod
    def resolve(cls, split: str, data_root=None, maps_root=None, exp_root=None, splits_dir=None,
                env: Mapping[str, str] | None = None) -> "DatasetPaths":
        """Each root: explicit argument > environment variable > default.

        data_root: OPENSCENE_DATA_ROOT, else the synthetic root. maps_root: NUPLAN_MAPS_ROOT, else
        <data_root>/maps. exp_root: NAVSIM_EXP_ROOT, else <repo root>/exp. splits_dir (the train_test_split
        folder): <data_root>/splits; for a real download pass NAVSIM's config/common/train_test_split folder.
        """
        env = os.environ if env is None else env
        uses_default = data_root is None and not env.get("OPENSCENE_DATA_ROOT")
        data = Path(data_root or env.get("OPENSCENE_DATA_ROOT") or default_synthetic_root(env))
        maps = Path(maps_root or env.get("NUPLAN_MAPS_ROOT") or data / "maps")
        exp = Path(exp_root or env.get("NAVSIM_EXP_ROOT") or REPO_ROOT / "exp")
        splits = Path(splits_dir) if splits_dir else data / "splits"
        return cls(split=split, data_root=data.expanduser(), maps_root=maps.expanduser(), exp_root=exp.expanduser(),
                   splits_dir=splits.expanduser(), uses_default_data=uses_default)


def resolve_maps_root(maps_root=None, env: Mapping[str, str] | None = None) -> Path:
    """The maps root a Scene uses when it needs its map: explicit > NUPLAN_MAPS_ROOT > <data root>/maps."""
    return DatasetPaths.resolve(split="", maps_root=maps_root, env=env).maps_root
