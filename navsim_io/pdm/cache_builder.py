"""The parallel, resumable build of a split's metric cache (one `navsim_io.pdm.world_builder` world per scene),
and where a split's cache lives (`cache_root`, `prepare_cache`).

The build runs one task per (log, chunk of tokens) in a process pool (each worker opens only that log), shows a
progress bar, skips entries already cached with the current version, writes each file atomically (so an
interrupted build resumes) and records every token that could not be built, with the reason, in the cache
(`MetricCache.build_failures`), which the evaluator reports instead of a bare "missing".
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from navsim_io.config import ConfigError, check_int
from navsim_io.dataset import LoaderSpec, dataset_id
from navsim_io.parallel import pool_context
from navsim_io.paths import DatasetPaths
from navsim_io.pdm.metric_cache import MetricCache, MetricCacheMetricError, save_world
from navsim_io.pdm.world_builder import build_world
from navsim_io.scene import SceneLoader


@dataclass
class BuildReport:
    built: int = 0
    reused: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    stale: int = 0  # entries redone because their log or map file (or the scene window) changed since their build

    def summary(self) -> str:
        rate = f", {self.built / self.seconds:.1f} scenes/s" if self.built and self.seconds > 0 else ""
        text = f"{self.built} built, {self.reused} reused, {len(self.failed)} failed ({self.seconds:.1f} s{rate})"
        if self.stale:
            text += (f"\n  {self.stale} entries were stale (their log or map file changed since they were built) "
                     f"and were rebuilt")
        for token, error in list(self.failed.items())[:5]:
            text += f"\n  build failed {token}: {error}"
        return text


def log_sources(spec: LoaderSpec, loader: SceneLoader, per_log: dict[str, list[str]]) -> dict[str, dict]:
    """log name -> the source stamp its entries carry: the log pickle's and its map file's identity (size,
    mtime_ns, SHA-256; each file is read once here, however many tokens it has) and the scene window."""
    from navsim_io.maps import resolve_gpkg_path
    from navsim_io.paths import resolve_maps_root
    from navsim_io.pdm.metric_cache import file_identity

    scene_filter = loader.scene_filter
    history = scene_filter.num_history_frames
    scene = {"num_history_frames": history, "num_future_frames": scene_filter.num_future_frames}
    maps: dict[str, dict] = {}
    sources = {}
    for log_name, log_tokens in per_log.items():
        log_path = Path(spec.data_path) / f"{log_name}.pkl"
        try:
            log = file_identity(log_path)
        except OSError as exc:
            log = {"file": str(log_path), "error": f"{type(exc).__name__}: {exc}"}
        map_name = str(loader.get_scene_dict_list(log_tokens[0])[history - 1]["map_location"])
        if map_name not in maps:
            try:
                gpkg = resolve_gpkg_path(resolve_maps_root(spec.maps_root), map_name)
                maps[map_name] = {"name": map_name, **file_identity(gpkg)}
            except Exception as exc:  # a missing map fails the build of these tokens, with its own message
                maps[map_name] = {"name": map_name, "error": f"{type(exc).__name__}: {exc}"}
        sources[log_name] = {"log": log, "map": maps[map_name], "scene": scene}
    return sources


_WORKER_LOADER: dict = {}


def _build_chunk(spec: LoaderSpec, cache_root: str, metric: str, dataset: str | None, log_name: str,
                 tokens: list[str], source: dict | None = None) -> list[tuple[str, str]]:
    """Build the entries of some tokens of one log; returns (token, error or '') per token.

    An entry whose rebuild fails is removed: it is stale (or was to be replaced), and the evaluator then reports
    the token with this build's failure instead of scoring it against the old world.
    """
    if _WORKER_LOADER.get("log") != log_name:
        _WORKER_LOADER.clear()
        _WORKER_LOADER.update(log=log_name, loader=spec.open(log_names=[log_name]))
    loader = _WORKER_LOADER["loader"]
    cache = MetricCache(cache_root)
    results = []
    for token in tokens:
        path = cache.path_for(log_name, token)
        try:
            world = build_world(loader.get_scene_from_token(token), metric=metric)
            save_world(path, world, log_name, metric, dataset, source)
            results.append((token, ""))
        except Exception as exc:  # one bad scene must not stop the build; the reason is kept for the evaluator
            error = f"{type(exc).__name__}: {exc}".replace("\n", " ")
            if path.is_file():
                path.unlink(missing_ok=True)
                error += " (its previous entry was removed)"
            results.append((token, error))
    return results


def _refuse_other_metric(cache: MetricCache, metric: str, other: list[str]) -> None:
    """A build for `metric` into a cache of the other metric version: refused, never a silent overwrite."""
    from navsim_io.pdm.metric_cache import read_meta

    info_metric = cache.info().get("metric")
    if not other and info_metric in (None, metric):
        return
    if other:
        example = cache.paths[other[0]]
        found = read_meta(example).get("metric")
        what = f"{len(other)} of this split's entries (e.g. {example}) were built for metric={found}"
    else:
        found = info_metric
        what = f"its {cache.root / 'cache_info.json'} says metric={found}"
    raise MetricCacheMetricError(
        f"metric cache {cache.root} belongs to metric={found} ({what}), but this build is for metric={metric}; "
        f"PDM-Closed's reference differs between metric versions, so the cache is not overwritten. Leave "
        f"metric_cache= unset (each metric gets its own folder <exp_root>/metric_cache/<dataset id>/"
        f"<split>_<metric>), pass another metric_cache= folder, or use metric={found}; force_cache=true replaces "
        f"the entries with metric={metric} ones")


def build_metric_cache(spec: LoaderSpec, cache: MetricCache, tokens: list[str] | None = None, workers: int = 1,
                       force: bool = False, progress: bool = True, chunk_size: int = 8,
                       loader: SceneLoader | None = None) -> BuildReport:
    """Build the entries of `tokens` (default: the split's) that are absent or stale; `force` rebuilds all.

    The entries are for `cache.metric` (v1.1 when unset), stamped with `cache.dataset` and with their source
    (`log_sources`: each log and map file is hashed once per build); an entry whose log or map changed since its
    build is rebuilt, and `cache.sources` is set so the evaluation checks every entry it loads. Without `force`,
    an entry of another dataset raises `MetricCacheDatasetError` and a cache of the other metric version
    `MetricCacheMetricError`. `loader`: the split's loader if already open.
    """
    from tqdm import tqdm

    start_time = time.perf_counter()
    loader = spec.open() if loader is None else loader
    wanted = set(loader.tokens if tokens is None else tokens)
    per_log = {log: todo for log, log_tokens in loader.get_tokens_list_per_log().items()
               if (todo := [t for t in log_tokens if t in wanted])}
    cache.sources = {**(cache.sources or {}), **log_sources(spec, loader, per_log)}
    cache.refresh()
    metric = cache.metric or "v1.1"
    problems = {} if force else {t: cache.problem(t) for log_tokens in per_log.values() for t in log_tokens}
    if not force:
        _refuse_other_metric(cache, metric, [t for t, p in problems.items() if p == "metric"])
    report = BuildReport(stale=sum(p == "source" for p in problems.values()))
    chunks = []
    for log_name, log_tokens in per_log.items():
        todo = [t for t in log_tokens if force or problems[t] is not None]
        report.reused += len(log_tokens) - len(todo)
        chunks.extend((log_name, todo[i: i + chunk_size]) for i in range(0, len(todo), chunk_size))
    total = sum(len(c) for _, c in chunks)
    bar = tqdm(total=total, desc="metric cache", unit="scene", disable=not progress or total == 0)
    args = [(spec, str(cache.root), metric, cache.dataset, log, chunk, cache.sources[log]) for log, chunk in chunks]
    try:
        if workers > 1 and len(args) > 1:
            with ProcessPoolExecutor(workers, mp_context=pool_context()) as pool:
                futures = [pool.submit(_build_chunk, *a) for a in args]
                for future in as_completed(futures):
                    _record(report, future.result(), bar)
        else:
            for a in args:
                _record(report, _build_chunk(*a), bar)
    finally:
        bar.close()
        _WORKER_LOADER.clear()
    cache.record_build_failures(report.failed, wanted)
    report.seconds = time.perf_counter() - start_time
    cache.refresh()
    cache.write_info({"metric": metric, "dataset": cache.dataset, "data_path": str(spec.data_path),
                      "maps_root": str(spec.maps_root), "entries": len(cache.tokens),
                      "sources_digest": cache.sources_digest(),
                      "last_build": {"built": report.built, "reused": report.reused, "stale": report.stale,
                                     "failed": len(report.failed), "seconds": round(report.seconds, 2)}})
    return report


def _record(report: BuildReport, results: list[tuple[str, str]], bar) -> None:
    for token, error in results:
        if error:
            report.failed[token] = error
        else:
            report.built += 1
    bar.update(len(results))


def cache_root(cfg: dict, paths: DatasetPaths) -> Path:
    """`metric_cache=` if given, else one folder per dataset, split and metric (PDM-Closed differs per metric)."""
    if cfg["metric_cache"]:
        return Path(cfg["metric_cache"])
    return paths.exp_root / "metric_cache" / dataset_id(paths.data_root) / f"{cfg['split']}_{cfg['metric']}"


def rebuild_command(cfg: dict, root: Path) -> str:
    """The command that rebuilds this split's metric cache at `root` from this dataset."""
    parts = ["python tools/eval_navsim.py mode=cache", f"split={cfg['split']}", f"metric={cfg['metric']}",
             f"metric_cache={root}", "force_cache=true"]
    parts += [f"{k}={cfg[k]}" for k in ("data_root", "maps_root", "splits_dir") if cfg[k] is not None]
    return " ".join(parts)


def prepare_cache(cfg: dict, paths: DatasetPaths, spec, loader):
    """Open the split's metric cache (tied to this dataset), building entries that are absent or stale."""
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
