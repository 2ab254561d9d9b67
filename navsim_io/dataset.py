"""One dataset, seen the same way by every command: where its split lives (`DatasetPaths`, generating the
synthetic default on first use), how a split is opened (`open_split`, `LoaderSpec`), which split tokens it lacks,
and the dataset id that keys every cache built from it.

Caches are keyed by a dataset id, never by split name alone: tokens do not identify a scene across datasets (two
synthetic presets with the same seed reuse token names), so caches of different datasets must not share a folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

from navsim_io.config import ConfigError, check_int
from navsim_io.paths import DatasetPaths
from navsim_io.scene import SceneFilter, SceneLoader, SensorConfig
from navsim_io.splits import read_split

# The config keys these functions read, with the evaluator's defaults; tools embed them in their own configs.
SPLIT_DEFAULTS = {
    "split": "navtest",
    "metric": "v1.1",  # v1.1 | v2
    "workers": 1,
    "data_root": None,
    "maps_root": None,
    "exp_root": None,
    "splits_dir": None,
    "metric_cache": None,  # default <exp_root>/metric_cache/<dataset id>/<split>_<metric>
    "force_cache": False,  # rebuild every metric-cache entry of the split
    "max_scenes": None,
    "progress": True,
}


def ensure_synthetic_dataset(root: Path) -> None:
    """The one hook to the synthetic world: generate the default dataset the first time a command needs it.

    A dataset already at `root` (whatever preset made it) is used as it is, never regenerated. A synthetic
    generation that did not finish there (its synthetic_dataset.partial stamp without the completion stamp
    synthetic_dataset.json, which the generator writes last) is no dataset: it is generated again, with a message.
    """
    unfinished = (root / "synthetic_dataset.partial").exists() and not (root / "synthetic_dataset.json").is_file()
    if (root / "navsim_logs").is_dir() and not unfinished:
        return
    try:
        from navsim_io.synthetic import ensure_dataset
    except ImportError as exc:
        raise ConfigError(f"no dataset at {root} and the synthetic generator is unavailable ({exc}); "
                          f"pass data_root= or set OPENSCENE_DATA_ROOT") from None
    if unfinished:
        print(f"[synthetic] {root} holds an unfinished synthetic generation (interrupted, or still running in "
              f"another process: synthetic_dataset.partial, no synthetic_dataset.json); generating it again "
              f"(or waiting for that process)", flush=True)
    ensure_dataset(root, "default")


def resolve_paths(cfg: dict) -> DatasetPaths:
    """The split's roots (arguments > NAVSIM env vars > synthetic default, generated on first use)."""
    paths = DatasetPaths.resolve(cfg["split"], data_root=cfg["data_root"], maps_root=cfg["maps_root"],
                                 exp_root=cfg["exp_root"], splits_dir=cfg["splits_dir"])
    if paths.uses_default_data:
        ensure_synthetic_dataset(paths.data_root)
    return paths


def dataset_id(data_root: Path) -> str:
    """A name for the dataset behind `data_root`: its folder name + a hash of its resolved path and of the
    synthetic generator's stamp when there is one (so regenerating with another preset changes the id)."""
    from navsim_io.synthetic import dataset_info

    data_root = Path(data_root)
    text = str(data_root.resolve()) + json.dumps(dataset_info(data_root), sort_keys=True)
    return f"{data_root.name}-{hashlib.sha1(text.encode()).hexdigest()[:10]}"


@dataclasses.dataclass(frozen=True)
class LoaderSpec:
    """How to open a split's SceneLoader, picklable so each worker process opens its own (one log at a time)."""

    data_path: Path
    sensor_blobs_path: Path
    scene_filter: SceneFilter
    maps_root: Path | None = None

    @classmethod
    def of(cls, paths: DatasetPaths, scene_filter: SceneFilter) -> "LoaderSpec":
        """The loader of `paths`' split (its navsim_logs/ and sensor_blobs/ folders and maps root)."""
        return cls(paths.navsim_logs, paths.sensor_blobs, scene_filter, paths.maps_root)

    def open(self, sensor_config: SensorConfig | None = None, log_names: list[str] | None = None) -> SceneLoader:
        scene_filter = self.scene_filter
        if log_names is not None:
            scene_filter = dataclasses.replace(scene_filter, log_names=log_names, max_scenes=None)
        return SceneLoader(self.data_path, self.sensor_blobs_path, scene_filter, sensor_config, self.maps_root)


def open_split(cfg: dict, paths: DatasetPaths, sensor_config=None):
    """The split's LoaderSpec (re-openable in worker processes) and its loader."""
    max_scenes = check_int(cfg["max_scenes"], "option 'max_scenes'", minimum=1, optional=True)
    data_split, scene_filter = read_split(paths.splits_dir, cfg["split"])
    if max_scenes is not None:
        scene_filter = dataclasses.replace(scene_filter, max_scenes=max_scenes)
    spec = LoaderSpec.of(paths.for_split(data_split), scene_filter)
    loader = spec.open(sensor_config)
    if not loader.tokens:
        raise ConfigError(f"split '{cfg['split']}' has no scenes in {spec.data_path} (wrong data_root or split?)")
    return spec, loader


def split_tokens_not_found(spec, loader) -> dict[str, str]:
    """token -> why, for every token the split's filter lists that the loader has no scene of.

    Empty when the split lists no tokens or `max_scenes` cuts it short. The logs are read once more only when
    some tokens are missing, to tell a token in no log from one whose window the filter drops.
    """
    scene_filter = spec.scene_filter
    if scene_filter.tokens is None or scene_filter.max_scenes is not None:
        return {}
    present = set(loader.tokens)
    missing = [t for t in dict.fromkeys(scene_filter.tokens) if t not in present]
    if not missing:
        return {}
    from navsim_io.logs import read_log

    remaining, found_in = set(missing), {}
    for path in sorted(Path(spec.data_path).glob("*.pkl")):
        try:
            frames = read_log(path)
        except Exception:  # unreadable logs are reported by the loader / check_dataset, not here
            continue
        for frame in frames:
            if frame["token"] in remaining:
                found_in[frame["token"]] = path.stem
                remaining.discard(frame["token"])
        if not remaining:
            break
    wanted_logs = None if scene_filter.log_names is None else set(scene_filter.log_names)
    reasons = {}
    for token in missing:
        log = found_in.get(token)
        if log is None:
            reasons[token] = f"token not found in any log (of {spec.data_path})"
        elif wanted_logs is not None and log not in wanted_logs:
            reasons[token] = f"token is a frame of log {log}, which the split's log_names leave out"
        else:
            reasons[token] = (f"token is a frame of log {log} but the current frame of no scene under the split's "
                              f"filter (too near the log's start or end, off the frame_interval grid, or no route "
                              f"with has_route)")
    return reasons


def merged_sensor_config(configs):
    """The union of SensorConfigs (sensors and frames): one loader then serves every agent / panel that needs one
    of them."""
    configs = list(configs)
    merged = {}
    for f in dataclasses.fields(configs[0]):
        values = [getattr(c, f.name) for c in configs]
        if any(v is True for v in values):
            merged[f.name] = True
        else:
            merged[f.name] = sorted({i for v in values if not isinstance(v, bool) for i in v}) or False
    return type(configs[0])(**merged)
