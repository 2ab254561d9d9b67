"""Scenario JSON (hand-made or exported PDM-score situations) -> PDMWorld + candidate trajectory.

The format is documented in docs/scenario_format.md: ego state (global, rear
axle), candidate and optional reference in the ego-local frame, GT agents as box-centre states, a map reduced to
polygons + centerline + route lane ids, and the v2 extras (ego history, human trajectory, traffic lights).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from navsim_io.geometry import relative_to_absolute_se2, rotate_vectors
from navsim_io.pdm.trajectory import pose_times_s
from navsim_io.pdm.world import MAP_LAYERS, OBJECT_TYPES, AgentTracks, MapPolygon, PDMWorld, STATE_SIZE

SIGHTING_INTERVAL_S = 0.5
NUM_SIGHTINGS = 11  # t = 0 .. 5.0 s
IGNORED_LAYERS = ("walkway", "crosswalk", "stop_line", "roadblock_connector", "generic_drivable_area")


class ScenarioError(ValueError):
    """A scenario file that cannot be scored; the message names the file and the field."""


@dataclass
class Scenario:
    path: Path
    world: PDMWorld
    candidate: np.ndarray  # (N, 3) ego-local
    candidate_interval_s: float
    description: str = ""


def _err(path, field, msg) -> ScenarioError:
    return ScenarioError(f"{path}: field '{field}': {msg}")


def _number(path, field, value, allow_none=False) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise _err(path, field, f"expected a finite number, got {value!r}")
    return float(value)


def _array(path, field, value, width: int, min_rows: int = 1) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _err(path, field, f"expected rows of {width} numbers ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != width or len(arr) < min_rows:
        raise _err(path, field, f"expected shape (N>={min_rows}, {width}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise _err(path, field, "contains NaN or inf")
    return arr


def _state(path, field, d: dict, frame: str) -> np.ndarray:
    if not isinstance(d, dict):
        raise _err(path, field, f"expected an object, got {type(d).__name__}")
    state = np.zeros(STATE_SIZE)
    for i, key in enumerate(("x", "y", "heading", "vx", "vy", "ax", "ay")):
        state[i] = _number(path, f"{field}.{key}", d.get(key, 0.0 if i >= 3 else None))
    if frame == "global":
        state[3:5] = rotate_vectors(state[3:5], -state[2])
        state[5:7] = rotate_vectors(state[5:7], -state[2])
    return state


def _local_trajectory(path, data, field) -> tuple[np.ndarray, float]:
    poses = _array(path, field, data[field], 3)
    interval = _number(path, f"{field}_interval_s", data.get(f"{field}_interval_s", 0.5))
    if interval <= 0:
        raise _err(path, f"{field}_interval_s", f"must be positive, got {interval}")
    return poses, interval


def _agents(path, raw) -> AgentTracks:
    if not isinstance(raw, list):
        raise _err(path, "agents", "expected a list")
    tokens, types = [], []
    boxes = np.zeros((NUM_SIGHTINGS, len(raw), 6))
    velocities = np.zeros((NUM_SIGHTINGS, len(raw), 2))
    present = np.zeros((NUM_SIGHTINGS, len(raw)), dtype=bool)
    for n, agent in enumerate(raw):
        field = f"agents[{n}]"
        if not isinstance(agent, dict):
            raise _err(path, field, "expected an object")
        token = agent.get("token")
        if not isinstance(token, str) or not token:
            raise _err(path, f"{field}.token", f"expected a non-empty string, got {token!r}")
        if token in tokens:
            raise _err(path, f"{field}.token", f"duplicate token {token!r}")
        kind = agent.get("type")
        if kind not in OBJECT_TYPES:
            raise _err(path, f"{field}.type", f"must be one of {OBJECT_TYPES}, got {kind!r}")
        states = _array(path, f"{field}.states", agent.get("states"), 9)
        for row in states:
            k = int(round(row[0] / SIGHTING_INTERVAL_S))
            if abs(row[0] - k * SIGHTING_INTERVAL_S) > 1e-6 or not 0 <= k < NUM_SIGHTINGS:
                continue  # only the 2 Hz samples 0 .. 5 s enter NAVSIM's metric cache
            if row[4] <= 0 or row[5] <= 0:
                raise _err(path, f"{field}.states", f"non-positive box size at t={row[0]}")
            boxes[k, n] = row[[1, 2, 3, 4, 5, 6]]
            velocities[k, n] = row[7:9]
            present[k, n] = True
        tokens.append(token)
        types.append(kind)
    return AgentTracks(tokens, types, boxes, velocities, present)


def _map(path, raw) -> tuple[list[MapPolygon], np.ndarray, list[str], float | None]:
    if not isinstance(raw, dict):
        raise _err(path, "map", "expected an object")
    polygons = []
    for i, poly in enumerate(raw.get("polygons", [])):
        field = f"map.polygons[{i}]"
        layer = poly.get("layer") if isinstance(poly, dict) else None
        if layer in IGNORED_LAYERS:
            continue
        if layer not in MAP_LAYERS:
            raise _err(path, f"{field}.layer", f"must be one of {MAP_LAYERS + IGNORED_LAYERS}, got {layer!r}")
        coords = _array(path, f"{field}.coords", poly.get("coords"), 2, min_rows=3)
        geom = shapely.Polygon(coords)
        if not geom.is_valid:
            raise _err(path, f"{field}.coords", f"polygon {poly.get('id')!r} is not valid ({shapely.is_valid_reason(geom)})")
        polygons.append(MapPolygon(str(poly.get("id", f"polygon_{i}")), layer, geom))
    centerline = _array(path, "map.centerline", raw.get("centerline"), 3, min_rows=2)
    route = raw.get("route_lane_ids", [])
    if not isinstance(route, list):
        raise _err(path, "map.route_lane_ids", "expected a list of ids")
    speed = _number(path, "map.speed_limit_mps", raw.get("speed_limit_mps"), allow_none=True)
    return polygons, centerline, [str(r) for r in route], speed


def parse_scenario(data: dict, path: str | Path = "<scenario>", metric: str = "v1.1") -> Scenario:
    """Validate and convert one scenario dict (see the module docstring) into the world scored by `metric`.

    `traffic_lights` is a v2 field of the format: the official v1.1 runs behind the expected files saw no traffic
    lights, so a v1.1 world gets none (its PDM-Closed then drives through a red junction, as theirs did). The
    lights are still validated for both versions. `ego_history` states are always in the body frame
    (`velocity_frame` belongs to `ego` alone).
    """
    if metric not in ("v1.1", "v2"):
        raise ValueError(f"metric must be 'v1.1' or 'v2', got {metric!r}")
    path = Path(path)
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: expected a JSON object at top level")
    for key in ("ego", "candidate", "map"):
        if key not in data:
            raise _err(path, key, "missing")
    frame = data["ego"].get("velocity_frame", "body") if isinstance(data["ego"], dict) else "body"
    if frame not in ("body", "global"):
        raise _err(path, "ego.velocity_frame", f"must be 'body' or 'global', got {frame!r}")
    ego_state = _state(path, "ego", data["ego"], frame)
    timestamp = int(_number(path, "ego.timestamp_us", data["ego"].get("timestamp_us", 0)))
    candidate, candidate_interval = _local_trajectory(path, data, "candidate")
    polygons, centerline, route, speed = _map(path, data["map"])

    reference_poses = reference_times = None
    if "reference" in data:
        local, interval = _local_trajectory(path, data, "reference")
        reference_poses = np.concatenate([ego_state[None, :3], relative_to_absolute_se2(ego_state[:3], local)])
        reference_times = np.concatenate([[0.0], pose_times_s(len(local), interval)])

    human = human_interval = None
    if "human" in data:
        human, human_interval = _local_trajectory(path, data, "human")

    history_times = history = None
    if data.get("ego_history"):
        entries = data["ego_history"]
        if not isinstance(entries, list):
            raise _err(path, "ego_history", "expected a list")
        history_times = np.array([_number(path, f"ego_history[{i}].t", e.get("t") if isinstance(e, dict) else None)
                                  for i, e in enumerate(entries)])
        if np.any(history_times >= 0):
            raise _err(path, "ego_history", "times must be negative (before t = 0)")
        history = np.stack([_state(path, f"ego_history[{i}]", e, "body") for i, e in enumerate(entries)])

    red = []
    for i, light in enumerate(data.get("traffic_lights", [])):
        if not isinstance(light, dict) or "lane_connector_id" not in light:
            raise _err(path, f"traffic_lights[{i}]", "expected {lane_connector_id, status}")
        status = str(light.get("status", "")).upper()
        if status not in ("RED", "GREEN", "YELLOW", "UNKNOWN"):
            raise _err(path, f"traffic_lights[{i}].status", f"unknown status {light.get('status')!r}")
        lid = str(light["lane_connector_id"])
        if status == "RED" and lid in route and metric == "v2":
            red.append(lid)

    world = PDMWorld(
        token=path.stem, ego_state=ego_state, timestamp_us=timestamp, agents=_agents(path, data.get("agents", [])),
        map_polygons=polygons, centerline=centerline, route_lane_ids=route, speed_limit_mps=speed,
        red_light_ids=[red] if red else [], reference_poses=reference_poses, reference_times_s=reference_times,
        human_poses=human, human_interval_s=human_interval or 0.5, history_times_s=history_times,
        history_states=history)
    return Scenario(path, world, candidate, candidate_interval, str(data.get("description", "")))


def load_scenario(path: str | Path, metric: str = "v1.1") -> Scenario:
    """Read and validate one scenario JSON file for `metric`; errors name the file and the offending field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{path}: not valid JSON ({exc})") from None
    return parse_scenario(data, path, metric)
