"""One token, one row: the agent's trajectory checked and scored against its world, or a failed row saying why.

What users trust a benchmark run for: every token either gets a score or a recorded reason why not (a bad
trajectory, a token missing from the cache, a corrupt cache file, an agent exception), and a failed token is NaN
and left out of the average exactly as NAVSIM's `run_pdm_score.py` does, never a silent 0. v2 rows also carry
what NAVSIM's one-stage run pairs frames by (log name, start time, frame type) and, until they are stored, the
agent's simulated states (`navsim_io.pdm.two_frame`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from navsim_io.pdm.metric_cache import MetricCache
from navsim_io.pdm.scorer import score_and_simulate

METRIC_COLUMNS = {
    "v1.1": ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
             "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score"),
    "v2": ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
           "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
           "history_comfort", "two_frame_extended_comfort", "score"),
}
AVERAGE_TOKEN = {"v1.1": "average", "v2": "average_all_frames"}  # NAVSIM's summary row names
# v2 rows also carry what NAVSIM's one-stage run pairs frames by (`infer_start_adjacent_mapping`).
FRAME_COLUMNS = ("log_name", "start_time", "frame_type")
EC_COLUMN = "two_frame_extended_comfort"
STATES_KEY = "ego_simulated_states"  # the agent's simulated (41, 11) states, carried from scoring to the store


class EvaluationError(RuntimeError):
    """A run that cannot proceed as asked (e.g. resuming into an output dir of a different run)."""


class TrajectoryError(ValueError):
    """An agent output that cannot be scored; the message says what is wrong with it."""


def metric_columns(metric: str) -> tuple[str, ...]:
    if metric not in METRIC_COLUMNS:
        raise ValueError(f"unknown metric '{metric}' (choose from {', '.join(METRIC_COLUMNS)})")
    return METRIC_COLUMNS[metric]


def check_trajectory(trajectory: Any) -> np.ndarray:
    """The agent's poses as float64 (N, 3) if they are scoreable, else `TrajectoryError` saying why."""
    poses = getattr(trajectory, "poses", None)
    if poses is None:
        raise TrajectoryError(f"agent returned a {type(trajectory).__name__}, not a Trajectory")
    poses = np.asarray(poses, dtype=np.float64)
    sampling = trajectory.trajectory_sampling
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise TrajectoryError(f"poses have shape {poses.shape}, expected (N, 3)")
    if poses.shape[0] != sampling.num_poses:
        raise TrajectoryError(f"{poses.shape[0]} poses but the trajectory sampling says {sampling.num_poses}")
    bad = ~np.isfinite(poses)
    if bad.any():
        rows = sorted(set(np.nonzero(bad)[0].tolist()))
        raise TrajectoryError(f"poses contain NaN/inf at pose indices {rows}")
    return poses


def failed_row(token: str, metric: str, reason: str) -> dict:
    row = {"token": token, "valid": False, **{c: math.nan for c in metric_columns(metric)}, "error": reason}
    if metric == "v2":
        row.update(log_name="", start_time=math.nan, frame_type="")
    return row


def score_trajectory(world, trajectory, metric: str, log_name: str = "") -> dict:
    """One valid row: the agent's trajectory scored against its world (PDM-Closed scored jointly by the scorer).

    v2 rows also get the frame's log name, start time (s) and frame type, and the agent's simulated states under
    STATES_KEY, which the two-frame extended comfort needs later.
    """
    poses = check_trajectory(trajectory)
    results, states = score_and_simulate(world, poses[None], metric=metric,
                                         interval_s=float(trajectory.trajectory_sampling.interval_length))
    row = {"token": world.token, "valid": True, "error": ""}
    for column in metric_columns(metric):
        value = results[0].get(column, math.nan)
        row[column] = math.nan if value is None else float(value)
    if metric == "v2":
        row.update(log_name=log_name, start_time=world.timestamp_us * 1e-6,
                   frame_type="ORIGINAL" if world.is_original else "SYNTHETIC")
        row[STATES_KEY] = states[0]
    return row


def describe(exc: BaseException) -> str:
    """An exception as one line: its type and message."""
    return f"{type(exc).__name__}: {exc}".replace("\n", " ")



def score_token(cache: MetricCache, token: str, trajectory, metric: str) -> dict:
    """Load the token's world and score the trajectory; any failure becomes an invalid row with its reason."""
    try:
        world = cache.load(token)
    except KeyError as exc:
        return failed_row(token, metric, f"missing from metric cache: {exc.args[0]}")
    except Exception as exc:  # version mismatch, corrupt file: reported per token, the run goes on
        return failed_row(token, metric, describe(exc))
    try:
        return score_trajectory(world, trajectory, metric, cache.log_name(token))
    except TrajectoryError as exc:
        return failed_row(token, metric, f"invalid trajectory: {exc}")
    except Exception as exc:
        return failed_row(token, metric, f"scoring failed: {describe(exc)}")


def run_agent(agent, scene_source, token: str, metric: str):
    """NAVSIM's call `compute_trajectory(agent_input[, scene])` (privileged agents also get the scene).

    Returns (trajectory, None) or (None, failed row) naming whether the inputs or the agent failed.
    """
    privileged = getattr(agent, "requires_scene", False)
    try:
        agent_input = scene_source.get_agent_input_from_token(token)
        scene = scene_source.get_scene_from_token(token) if privileged else None
    except Exception as exc:
        return None, failed_row(token, metric, f"could not load the agent input: {describe(exc)}")
    try:
        trajectory = agent.compute_trajectory(agent_input, scene) if privileged else \
            agent.compute_trajectory(agent_input)
    except Exception as exc:
        return None, failed_row(token, metric, f"agent failed: {describe(exc)}")
    return trajectory, None
