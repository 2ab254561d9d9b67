"""The plumbing every command shares: resolve a split's paths, open its loader, identify the dataset, and open
(building what is missing) its metric cache — so the trainer, the evaluator and the renderer see one dataset the
same way.

Caches are keyed by a dataset id, never by split name alone: tokens do not identify a scene across datasets (two
synthetic presets with the same seed reuse token names), so caches of different datasets must not share a folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import sys
import traceback
from pathlib import Path
from typing import Callable

from navsim_io.config import ConfigError, check_int
from navsim_io.fileio import atomic_write_bytes
from navsim_io.paths import DatasetPaths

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


def open_split(cfg: dict, paths: DatasetPaths, sensor_config=None):
    """The split's LoaderSpec (re-openable in worker processes) and its loader."""
    from navsim_io.pdm.cache_builder import LoaderSpec
    from navsim_io.splits import read_split

    max_scenes = check_int(cfg["max_scenes"], "option 'max_scenes'", minimum=1, optional=True)
    data_split, scene_filter = read_split(paths.splits_dir, cfg["split"])
    if max_scenes is not None:
        scene_filter = dataclasses.replace(scene_filter, max_scenes=max_scenes)
    spec = LoaderSpec(paths.data_root / "navsim_logs" / data_split, paths.data_root / "sensor_blobs" / data_split,
                      scene_filter, paths.maps_root)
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


def cache_root(cfg: dict, paths: DatasetPaths) -> Path:
    """`metric_cache=` if given, else one folder per dataset, split and metric (PDM-Closed differs per metric)."""
    if cfg["metric_cache"]:
        return Path(cfg["metric_cache"])
    return paths.exp_root / "metric_cache" / dataset_id(paths.data_root) / f"{cfg['split']}_{cfg['metric']}"


def feature_cache_root(paths: DatasetPaths) -> Path:
    """Default training feature cache of a dataset (the builders' settings key entries inside it)."""
    return paths.exp_root / "training_cache" / dataset_id(paths.data_root)


def rebuild_command(cfg: dict, root: Path) -> str:
    """The command that rebuilds this split's metric cache at `root` from this dataset."""
    parts = ["python tools/eval_navsim.py mode=cache", f"split={cfg['split']}", f"metric={cfg['metric']}",
             f"metric_cache={root}", "force_cache=true"]
    parts += [f"{k}={cfg[k]}" for k in ("data_root", "maps_root", "splits_dir") if cfg[k] is not None]
    return " ".join(parts)


def prepare_cache(cfg: dict, paths: DatasetPaths, spec, loader):
    """Open the split's metric cache (tied to this dataset), building entries that are absent or stale."""
    from navsim_io.pdm.cache_builder import build_metric_cache
    from navsim_io.pdm.metric_cache import MetricCache, MetricCacheMetricError

    workers = check_int(cfg["workers"], "option 'workers'", minimum=1)
    root = cache_root(cfg, paths)
    cache = MetricCache(root, rebuild_hint=rebuild_command(cfg, root), metric=cfg["metric"],
                        dataset=dataset_id(paths.data_root))
    try:
        report = build_metric_cache(spec, cache, loader.tokens, workers=workers, force=bool(cfg["force_cache"]),
                                    progress=bool(cfg["progress"]), loader=loader)
    except MetricCacheMetricError as exc:  # metric= and metric_cache= disagree: a usage error
        raise ConfigError(str(exc)) from None
    print(f"metric cache {root}: {report.summary()}", flush=True)
    return cache, report


RESULTS_KEY_FILE = "results_key.json"


def file_key(path: str | Path) -> dict:
    """What identifies a weights file's content cheaply: resolved path, size and modification time (a rewritten
    last.pt changes it)."""
    stat = Path(path).stat()
    return {"path": str(Path(path).resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def drop_stale_results(out_dir: Path, key: dict) -> None:
    """Remove the scores in `out_dir` if they were made under another `key` (dataset, weights), then record `key`.

    The evaluator resumes from the rows already in `out_dir`; its stamp names the agent, the metric and the token
    names, not the weights or the dataset behind them, so rows of other weights (training went on, another
    checkpoint) or of another dataset (same token names) would otherwise be reused as they are.
    """
    out_dir = Path(out_dir)
    marker = out_dir / RESULTS_KEY_FILE
    if marker.is_file() and json.loads(marker.read_text()) != key:
        from navsim_io.pdm.evaluation import OutputLockedError, locks_held_by_others

        busy = locks_held_by_others(out_dir)
        if busy:
            raise OutputLockedError(
                f"{out_dir} holds results of other weights or another dataset, but another run is writing there "
                f"(lock file {busy[0][0]} is held by {busy[0][1]}): its files are not removed. Wait for it to "
                f"finish or use another out= directory")
        stale = [*out_dir.glob("pdm_score*"), *out_dir.glob("shard_*_of_*")]
        for path in stale:
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        print(f"{out_dir}: removed {len(stale)} result files of other weights or another dataset", flush=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(marker, (json.dumps(key, sort_keys=True) + "\n").encode())


def run_command(body: Callable[[], int], on_interrupt: str = "rerun the same command to resume") -> int:
    """A tool's exit codes, the same for every command: 2 for a usage error (its message alone), 130 when
    interrupted (with what to do next), 1 for any other failure (the traceback for bug reports, then a one-line
    reason). `--help` (SystemExit) passes through."""
    try:
        return body()
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: {on_interrupt}", file=sys.stderr)
        return 130
    except Exception as exc:
        traceback.print_exc()
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
