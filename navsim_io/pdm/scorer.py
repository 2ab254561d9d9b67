"""Batched PDM scoring of many proposals of one scene (NAVSIM v1.1 PDMS and v2 one-stage EPDMS).

NAVSIM scores one agent trajectory per call, jointly with the PDM-Closed reference (a 2-proposal batch). Here P
proposals are simulated and scored in one vectorized pass; every metric except ego progress is per proposal, and
ego progress is normalised against max(own, reference) masked progress, exactly as in each 2-proposal batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navsim_io.pdm import ego, metrics, metrics_v2
from navsim_io.pdm.closed_planner import plan
from navsim_io.pdm.comfort import is_comfortable
from navsim_io.pdm.score_parts import (METRICS, V11_COLUMNS, V2_COLUMNS, SceneContext, multiplier, scene_context,
                                       weighted_score)
from navsim_io.pdm.simulation import simulate
from navsim_io.pdm.trajectory import (SAMPLE_TIMES_S, interpolate_poses, local_to_reference_poses,
                                      validate_proposals)
from navsim_io.pdm.world import PDMWorld


@dataclass
class Rollout:
    """Simulated proposals and their footprint-derived quantities."""

    states: np.ndarray  # (P, 41, 11)
    coords: np.ndarray  # (P, 41, 5, 2)
    areas: metrics.EgoAreas


def rollout(world: PDMWorld, reference_poses: np.ndarray, ctx: SceneContext) -> Rollout:
    """Simulate (P, 41, 3) global reference poses from the true initial state and compute the ego areas."""
    states = simulate(reference_poses, world.ego_state)
    coords = ego.footprint_coords(states)
    areas = metrics.ego_areas(states, coords, ctx.drivable_map, world.route_lane_ids)
    return Rollout(states, coords, areas)


def _sub_scores(world: PDMWorld, ctx: SceneContext, run: Rollout, history_comfort: bool = True) -> dict:
    """Every per-proposal metric (EP excluded, it needs the reference) and the raw progress."""
    v2 = ctx.metric == "v2"
    nc, collision_t = metrics.no_at_fault_collisions(run.states, run.coords, ctx.observation, run.areas)
    ttc, ttc_t = metrics.time_to_collision(run.states, run.coords, ctx.observation, run.areas,
                                           metrics.ttc_start_steps(ctx.metric, run.states.shape[1]))
    out = {
        "no_at_fault_collisions": nc,
        "drivable_area_compliance": metrics.drivable_area_compliance(run.areas),
        "driving_direction_compliance": metrics.driving_direction_compliance(run.coords, run.areas, v2),
        "time_to_collision_within_bound": ttc,
        "progress_raw_m": metrics.raw_progress(run.coords, ctx.centerline),
        "collision_time_s": collision_t * 0.1,
        "ttc_infraction_time_s": ttc_t * 0.1,
    }
    if v2:
        out["traffic_light_compliance"] = metrics_v2.traffic_light_compliance(run.coords, ctx.red_lights)
        out["lane_keeping"] = metrics_v2.lane_keeping(run.coords, run.areas, ctx.centerline)
        out["history_comfort"] = (metrics_v2.history_comfort(world, run.states) if history_comfort
                                  else np.ones(len(run.states)))
    else:
        out["comfort"] = is_comfortable(run.states, "v1.1")
    return out


def _ego_progress(sub: dict, reference_masked, metric: str) -> np.ndarray:
    fn = metrics.ego_progress_v11 if metric == "v1.1" else metrics.ego_progress_v2
    return fn(sub["progress_raw_m"], multiplier(sub, metric), reference_masked)


def reference_global_poses(world: PDMWorld, metric: str) -> np.ndarray:
    """(41, 3) reference poses at 0.1 s: the world's cached PDM-Closed trajectory, or PDM-Closed run now."""
    if world.reference_poses is not None:
        poses, times = world.reference_poses, world.reference_times_s
    else:
        key = ("pdm_closed", metric)
        if key not in world.cache:
            world.cache[key] = plan(world, metric)
        poses, times = world.cache[key]
    return interpolate_poses(np.asarray(times), np.asarray(poses)[None], SAMPLE_TIMES_S)[0]


def _validate_reference(world: PDMWorld, reference) -> np.ndarray:
    ref = np.asarray(reference, dtype=np.float64)
    if ref.shape != (len(SAMPLE_TIMES_S), 3) or not np.all(np.isfinite(ref)):
        raise ValueError(f"token {world.token}: reference must be finite (41, 3) global poses at 0.1 s, "
                         f"got shape {ref.shape}")
    return ref


def _reference_masked_progress(sub: dict, metric: str) -> np.ndarray:
    return sub["progress_raw_m"] * multiplier(sub, metric)


def _human_sub_scores(world: PDMWorld, ctx: SceneContext) -> dict:
    """The logged human trajectory simulated and scored alone (v2 human filter): no past, so HC = 1; EP = 1."""
    key = ("human_scores", ctx.metric)
    if key not in world.cache:
        poses = local_to_reference_poses(world.ego_state, validate_proposals(world.human_poses, "human"),
                                         world.human_interval_s)
        sub = _sub_scores(world, ctx, rollout(world, poses, ctx), history_comfort=False)
        sub["ego_progress"] = _ego_progress(sub, _reference_masked_progress(sub, ctx.metric), ctx.metric)
        world.cache[key] = sub
    return world.cache[key]


def score_proposals(world: PDMWorld, proposals: np.ndarray, metric: str = "v1.1", interval_s: float = 0.5,
                    reference: np.ndarray | None = None) -> list[dict]:
    """Score P proposals of one scene exactly as NAVSIM's `pdm_score` scores each of them (see
    `score_and_simulate`, which also returns the simulated states)."""
    return score_and_simulate(world, proposals, metric, interval_s, reference)[0]


def score_and_simulate(world: PDMWorld, proposals: np.ndarray, metric: str = "v1.1", interval_s: float = 0.5,
                       reference: np.ndarray | None = None) -> tuple[list[dict], np.ndarray]:
    """Score P proposals of one scene exactly as NAVSIM's `pdm_score` scores each of them.

    proposals: (P, N, 3) ego-local (x, y, heading) poses at t = interval_s * (1..N) (NAVSIM: N = 8, 0.5 s).
    metric: "v1.1" (PDMS) or "v2" (one-stage EPDMS, non-reactive log replay, human filter when the world has a
        human trajectory).
    reference: optional (41, 3) GLOBAL reference poses at t = 0, 0.1, ..., 4.0 s overriding the world's
        PDM-Closed reference; when neither exists PDM-Closed is run on the world (and cached in it).
    Every proposal is simulated (LQR + bicycle) and scored jointly with the reference as NAVSIM's 2-proposal batch
    does (EP normalised against max(own, reference) masked progress), vectorized over proposals x time.
    Returns one dict per proposal with NAVSIM's column names (v1.1: no_at_fault_collisions,
    drivable_area_compliance, driving_direction_compliance, time_to_collision_within_bound, ego_progress, comfort,
    score; v2 adds traffic_light_compliance, lane_keeping, history_comfort and sets comfort = history_comfort) plus
    diagnostics (progress_raw_m, collision_time_s, ttc_infraction_time_s; v2 ORIGINAL scenes also
    score_before_human_filter). v2 rows are single-frame: two_frame_extended_comfort is None (not computed) and
    the score divides by 14 (`navsim_io.pdm.two_frame` pairs consecutive frames and injects EC).
    Also returns the (P, 41, 11) simulated states of the proposals (NAVSIM's `ego_simulated_states`, the input of
    the two-frame extended comfort). Raises ValueError on an unknown metric, wrong shapes or non-finite poses.
    """
    if metric not in METRICS:
        raise ValueError(f"token {world.token}: metric must be one of {METRICS}, got {metric!r}")
    proposals = validate_proposals(proposals)
    if not (np.isfinite(interval_s) and interval_s > 0):
        raise ValueError(f"token {world.token}: interval_s must be positive, got {interval_s}")
    ctx = scene_context(world, metric)
    poses = local_to_reference_poses(world.ego_state, proposals, interval_s)
    ref_key = ("reference_scores", metric)
    if reference is not None or ref_key not in world.cache:
        # Simulate and score the reference in the same batch (its own scores do not depend on the batch).
        ref_poses = _validate_reference(world, reference) if reference is not None else \
            reference_global_poses(world, metric)
        run = rollout(world, np.concatenate([ref_poses[None], poses]), ctx)
        both = _sub_scores(world, ctx, run)
        ref = {k: v[:1] for k, v in both.items()}
        sub = {k: v[1:] for k, v in both.items()}
        states = run.states[1:]
        if reference is None:
            world.cache[ref_key] = ref
    else:
        ref = world.cache[ref_key]
        run = rollout(world, poses, ctx)
        sub = _sub_scores(world, ctx, run)
        states = run.states
    sub["ego_progress"] = _ego_progress(sub, _reference_masked_progress(ref, metric), metric)
    sub["score"] = weighted_score(sub, metric)
    columns = V11_COLUMNS if metric == "v1.1" else V2_COLUMNS
    if metric == "v2":
        sub["multiplicative_metrics_prod"] = multiplier(sub, metric)
        if world.is_original:
            sub["score_before_human_filter"] = sub["score"]
            human = _human_sub_scores(world, ctx)
            metrics_v2.apply_human_filter(sub, human, V2_COLUMNS)
            sub["multiplicative_metrics_prod"] = multiplier(sub, metric)
            sub["score"] = weighted_score(sub, metric)
        sub["comfort"] = sub["history_comfort"]
        sub["two_frame_extended_comfort"] = np.full(len(proposals), np.nan)
        columns = columns + ("comfort", "two_frame_extended_comfort")
    keys = columns + ("score", "progress_raw_m", "collision_time_s", "ttc_infraction_time_s") + tuple(
        k for k in ("multiplicative_metrics_prod", "score_before_human_filter") if k in sub)
    rows = []
    for i in range(len(proposals)):
        row = {k: float(sub[k][i]) for k in keys}
        row["reference_progress_raw_m"] = float(ref["progress_raw_m"][0])
        for k in ("collision_time_s", "ttc_infraction_time_s", "two_frame_extended_comfort"):
            if k in row and not np.isfinite(row[k]):
                row[k] = None
        rows.append(row)
    return rows, states
