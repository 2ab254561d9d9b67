"""Scene + map -> PDMWorld, and the parallel, resumable build of a split's metric cache.

This is NAVSIM's `MetricCacheProcessor` (docs/pdm_score.md): the ego state and the ground-truth boxes of frames
current .. current+10 at their nominal 2 Hz times (the scorer derives the 10 Hz occupancy of each metric version
from them), PDM-Closed's drivable-area map (roadblocks, their lanes, roadblock connectors' lane connectors,
intersections, carparks within the 200 m square around the ego centre), the route as PDM-Closed corrects it, the
centerline found by Dijkstra over the corrected route's lanes, the starting lane's speed limit, the red on-route
lane connectors per frame, the logged ego history and future (v2), and PDM-Closed's 5 s reference trajectory.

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

import numpy as np

from navsim_io.geometry import relative_to_absolute_points, rotate_vectors, wrap_angle
from navsim_io.maps.layers import SemanticMapLayer
from navsim_io.pdm.ego import REAR_AXLE_TO_CENTER
from navsim_io.pdm.evaluation import process_pool_context
from navsim_io.pdm.metric_cache import MetricCache, save_world
from navsim_io.pdm.route import correct_route, dijkstra_centerline, load_route_blocks, starting_lane
from navsim_io.pdm.world import AGENT_TYPES, OBJECT_TYPES, STATE_SIZE, AgentTracks, MapPolygon, PDMWorld
from navsim_io.scene import Scene, SceneFilter, SceneLoader, SensorConfig

MAP_RADIUS_M = 100.0  # PDMDrivableMap.from_simulation: a 200 m square around the ego centre
OBSERVATION_FRAMES = 11  # 2 Hz frames current .. current + 10 (5 s, the v1.1 horizon; v2 uses the first 9)
HUMAN_POSES = 8  # v2 human filter: the logged 4 s future at 0.5 s
L = SemanticMapLayer


# ------------------------------------------------------------------------------------------------ scene -> world


def ego_state_vector(ego_status) -> np.ndarray:
    """NAVSIM's 11-entry state at a frame: global rear-axle pose, body-frame velocity and acceleration, rest 0."""
    state = np.zeros(STATE_SIZE)
    state[0:3] = np.asarray(ego_status.ego_pose, dtype=np.float64)
    state[3:5] = np.asarray(ego_status.ego_velocity, dtype=np.float64)
    state[5:7] = np.asarray(ego_status.ego_acceleration, dtype=np.float64)
    return state


def agent_tracks(scene: Scene, num_frames: int = OBSERVATION_FRAMES) -> AgentTracks:
    """GT boxes of frames current .. current + num_frames - 1 (as many as the scene has) in the global frame."""
    start = scene.scene_metadata.num_history_frames - 1
    frames = scene.frames[start: start + num_frames]
    token_index: dict[str, int] = {}
    types: list[str] = []
    per_frame = []
    for frame in frames:
        anns = frame.annotations
        if anns is None:
            raise ValueError(f"token {frame.token}: frame has no annotations ('anns'); it cannot be scored")
        for name, track in zip(anns.names, anns.track_tokens):
            if str(name) not in OBJECT_TYPES:
                raise ValueError(f"token {frame.token}: annotation of track {track} has unknown category "
                                 f"{name!r} (field anns.gt_names; expected one of {OBJECT_TYPES})")
            if track not in token_index:
                token_index[track] = len(token_index)
                types.append(str(name))
        per_frame.append(anns)
    k, n = len(frames), len(token_index)
    boxes, velocities, present = np.zeros((k, n, 6)), np.zeros((k, n, 2)), np.zeros((k, n), dtype=bool)
    for i, (frame, anns) in enumerate(zip(frames, per_frame)):
        if not len(anns.track_tokens):
            continue
        pose = np.asarray(frame.ego_status.ego_pose, dtype=np.float64)
        cols = np.array([token_index[t] for t in anns.track_tokens])
        local = np.asarray(anns.boxes, dtype=np.float64)
        boxes[i, cols, 0:2] = relative_to_absolute_points(pose, local[:, 0:2])
        boxes[i, cols, 2] = wrap_angle(local[:, 6] + pose[2])
        boxes[i, cols, 3:6] = local[:, 3:6]
        moving = np.array([types[c] in AGENT_TYPES for c in cols])  # static objects carry no velocity
        vel = rotate_vectors(np.asarray(anns.velocity_3d, dtype=np.float64)[:, 0:2], pose[2])
        velocities[i, cols] = np.where(moving[:, None], vel, 0.0)
        present[i, cols] = True
    return AgentTracks(list(token_index), types, boxes, velocities, present)


def map_polygons(map_api, ego_state: np.ndarray, radius: float = MAP_RADIUS_M) -> list[MapPolygon]:
    """PDM-Closed's drivable-area map around the ego box centre, as MapPolygons."""
    centre = ego_state[:2] + REAR_AXLE_TO_CENTER * np.array([np.cos(ego_state[2]), np.sin(ego_state[2])])
    return [MapPolygon(entry.id, entry.layer.name.lower(), entry.polygon)
            for entry in map_api.get_drivable_area_map(centre, radius)]


def red_light_ids(scene: Scene, route_lane_ids: set[str], num_frames: int = OBSERVATION_FRAMES) -> list[list[str]]:
    """Per 2 Hz frame from the current one, the RED lane connectors of the (uncorrected) route's lanes."""
    start = scene.scene_metadata.num_history_frames - 1
    return [[str(int(cid)) for cid, is_red in frame.traffic_lights if is_red and str(int(cid)) in route_lane_ids]
            for frame in scene.frames[start: start + num_frames]]


def build_world(scene: Scene, with_reference: bool = True, map_api=None, metric: str = "v1.1") -> PDMWorld:
    """The metric-cache entry of one scene (see the module docstring); the reference is `metric`'s PDM-Closed."""
    meta = scene.scene_metadata
    current = scene.frames[meta.num_history_frames - 1]
    token = meta.initial_token
    map_api = scene.map_api if map_api is None else map_api
    state = ego_state_vector(current.ego_status)
    given_blocks = load_route_blocks(map_api, current.roadblock_ids, token)
    if not given_blocks:
        raise ValueError(f"token {token}: current frame has no route (field roadblock_ids is empty)")
    uncorrected_lanes = {lane.id for b in given_blocks for lane in b.interior_edges}
    blocks = correct_route(map_api, state, given_blocks)
    route_lanes = [lane for b in blocks for lane in b.interior_edges]
    lane_ids = {lane.id for lane in route_lanes}
    start = starting_lane(route_lanes, state)
    if start is None:
        raise ValueError(f"token {token}: the corrected route has no lanes")
    centerline = np.concatenate([lane.baseline_path for lane in dijkstra_centerline(start, blocks, lane_ids)])
    history = scene.frames[: meta.num_history_frames - 1]
    future_available = len(scene.frames) - meta.num_history_frames
    red = red_light_ids(scene, uncorrected_lanes)
    polygons = map_polygons(map_api, state)
    # NAVSIM takes a red light's polygon from the route's lane connector wherever it is; a connector beyond the
    # 200 m square is out of reach in 5 s, but the world must still hold its polygon.
    known = {p.id for p in polygons}
    for connector_id in sorted({i for ids in red for i in ids} - known):
        polygons.append(MapPolygon(connector_id, "lane_connector",
                                   map_api.get_map_object(connector_id, L.LANE_CONNECTOR).polygon))
    world = PDMWorld(
        token=token,
        ego_state=state,
        timestamp_us=int(current.timestamp),
        agents=agent_tracks(scene),
        map_polygons=polygons,
        centerline=centerline,
        route_lane_ids=[lane.id for lane in route_lanes],
        speed_limit_mps=start.speed_limit_mps,
        red_light_ids=red,
        human_poses=scene.get_future_trajectory(HUMAN_POSES).poses if future_available >= HUMAN_POSES else None,
        human_interval_s=0.5,
        history_times_s=-0.5 * np.arange(len(history), 0, -1) if history else None,
        history_states=np.stack([ego_state_vector(f.ego_status) for f in history]) if history else None,
    )
    if with_reference:
        from navsim_io.pdm.closed_planner import plan

        poses, times = plan(world, metric)
        world.reference_poses, world.reference_times_s = np.asarray(poses), np.asarray(times)
    return world


# ------------------------------------------------------------------------------------------------ the build


@dataclass(frozen=True)
class LoaderSpec:
    """How to open a split's SceneLoader, picklable so each worker process opens its own (one log at a time)."""

    data_path: Path
    sensor_blobs_path: Path
    scene_filter: SceneFilter
    maps_root: Path | None = None

    def open(self, sensor_config: SensorConfig | None = None, log_names: list[str] | None = None) -> SceneLoader:
        scene_filter = self.scene_filter
        if log_names is not None:
            from dataclasses import replace

            scene_filter = replace(scene_filter, log_names=log_names, max_scenes=None)
        return SceneLoader(self.data_path, self.sensor_blobs_path, scene_filter, sensor_config, self.maps_root)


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
    from navsim_io.pdm.metric_cache import MetricCacheMetricError, read_meta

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
            with ProcessPoolExecutor(workers, mp_context=process_pool_context()) as pool:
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
