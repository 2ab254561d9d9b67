"""The parts of the PDM score that the scorer and PDM-Closed's proposal selection share: a world's
proposal-independent scene context per metric version, and how sub-scores combine into the score
(docs/pdm_score.md, 'Aggregation')."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from navsim_io.pdm import metrics_v2
from navsim_io.pdm.drivable_map import DrivableMap
from navsim_io.pdm.observation import Observation, interpolate_observation
from navsim_io.pdm.world import PDMWorld

METRICS = ("v1.1", "v2")
V11_COLUMNS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
               "time_to_collision_within_bound", "ego_progress", "comfort")
V2_COLUMNS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
              "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
              "history_comfort")
HORIZON_S = {"v1.1": 5.0, "v2": 4.0}


@dataclass
class SceneContext:
    """Proposal-independent data of one world and metric version, built once and cached in `world.cache`."""

    metric: str
    drivable_map: DrivableMap
    centerline: shapely.LineString
    observation: Observation
    red_lights: list  # v2: [(polygon, (T,) bool active per 10 Hz step)]


def scene_context(world: PDMWorld, metric: str) -> SceneContext:
    """The world's drivable map, centerline and the metric version's 10 Hz observation (+ red lights), cached."""
    key = ("context", metric)
    if key not in world.cache:
        if "map" not in world.cache:
            world.cache["map"] = (DrivableMap(world.map_polygons), shapely.linestrings(world.centerline[:, :2]))
        drivable_map, centerline = world.cache["map"]
        obs = interpolate_observation(world.agents, HORIZON_S[metric])
        red_lights = []
        if metric == "v2":
            obs = metrics_v2.remove_initial_overlaps(obs, world.ego_state)
            red_lights = metrics_v2.red_light_schedule(world, drivable_map, obs.num_steps)
        world.cache[key] = SceneContext(metric, drivable_map, centerline, obs, red_lights)
    return world.cache[key]


def multiplier(sub: dict, metric: str) -> np.ndarray:
    """Product of the multiplicative metrics (v1.1: NC, DAC; v2: NC, DAC, DDC, TLC)."""
    prod = sub["no_at_fault_collisions"] * sub["drivable_area_compliance"]
    if metric == "v2":
        prod = prod * sub["driving_direction_compliance"] * sub["traffic_light_compliance"]
    return prod


EC_WEIGHT = 2.0  # two_frame_extended_comfort


def weighted_score(sub: dict, metric: str) -> np.ndarray:
    """Final score from sub-scores: v1.1 NC*DAC*(5EP+5TTC+2C)/12; v2 `extended_score` (EC from `sub` if present)."""
    if metric == "v1.1":
        weighted = (5 * sub["ego_progress"] + 5 * sub["time_to_collision_within_bound"] + 2 * sub["comfort"]) / 12
        return multiplier(sub, metric) * weighted
    return extended_score(sub, sub.get("two_frame_extended_comfort"))


def extended_score(sub: dict, two_frame_comfort=None) -> np.ndarray:
    """v2 EPDMS: NC*DAC*DDC*TLC * (5EP + 5TTC + 2LK + 2HC + 2EC) / 16 (docs/pdm_score.md, 'Aggregation: EPDMS v2').

    Where EC is NaN or not given (a single frame, the first frame of a log) its weight is 0: denominator 14.
    """
    weighted = (5 * sub["ego_progress"] + 5 * sub["time_to_collision_within_bound"]
                + 2 * sub["lane_keeping"] + 2 * sub["history_comfort"])
    if two_frame_comfort is None:
        return multiplier(sub, "v2") * (weighted / 14)
    ec = np.asarray(two_frame_comfort, dtype=np.float64)
    known = ~np.isnan(ec)
    ec_weight = np.where(known, EC_WEIGHT, 0.0)
    return multiplier(sub, "v2") * ((weighted + ec_weight * np.where(known, ec, 0.0)) / (14 + ec_weight))
