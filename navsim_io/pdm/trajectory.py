"""From a planner's poses to the 41 reference poses that NAVSIM's simulator tracks (docs/pdm_score.md).

NAVSIM turns the ego-local poses into global EgoStates, prepends the true t = 0 state and samples the
resulting `InterpolatedTrajectory` at t = 0, 0.1, ..., 4.0 s (clipped to its span): x and y linearly in time, the
heading unwrapped over the sequence, interpolated and wrapped back.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from navsim_io.geometry import relative_to_absolute_se2, wrap_angle
from navsim_io.pdm.unwrap import unwrap_correction

NUM_STEPS = 41  # t = 0 .. 4.0 s
STEP_S = 0.1
SAMPLE_TIMES_S = np.arange(NUM_STEPS) * STEP_S


def pose_times_s(num_poses: int, interval_s: float) -> np.ndarray:
    """Relative times (s) of a planner's poses: interval * (1 .. N), as nuPlan's `_get_fixed_timesteps`."""
    return (np.arange(num_poses) + 1) * interval_s


def interpolate_poses(times_s: np.ndarray, poses: np.ndarray, sample_times_s: np.ndarray) -> np.ndarray:
    """Sample poses (P, M, 3) given at increasing `times_s` (M,) at `sample_times_s` (clipped to the span).

    Times are compared in integer microseconds as nuPlan's TimePoints are.
    """
    times_us = np.rint(np.asarray(times_s) * 1e6).astype(np.int64)  # rint: np.round's bits, without its wrapper
    if (times_us[1:] <= times_us[:-1]).any():
        raise ValueError("pose times must be strictly increasing")
    sample_us = np.clip(np.rint(np.asarray(sample_times_s) * 1e6).astype(np.int64), times_us[0], times_us[-1])
    return interpolate_states_us(times_us, poses, sample_us)


@njit(cache=True)
def _interpolate_unwrapped(times_us, states, sample_us):
    """(B, M, D) states at `sample_us`, the heading (column 2) unwrapped over M and not yet wrapped back."""
    num_times = times_us.shape[0]
    out = np.empty((states.shape[0], sample_us.shape[0], states.shape[2]))
    values = np.empty((num_times, states.shape[2]))
    for b in range(states.shape[0]):
        values[:] = states[b]
        correction = 0.0
        for m in range(1, num_times):
            correction += unwrap_correction(states[b, m, 2] - states[b, m - 1, 2])
            values[m, 2] = states[b, m, 2] + correction
        for s in range(sample_us.shape[0]):
            hi = min(max(np.searchsorted(times_us, sample_us[s], side="right"), 1), num_times - 1)
            lo = hi - 1
            frac = (sample_us[s] - times_us[lo]) / (times_us[hi] - times_us[lo])
            for d in range(states.shape[2]):
                out[b, s, d] = values[lo, d] + (values[hi, d] - values[lo, d]) * frac
    return out


def interpolate_states_us(times_us: np.ndarray, states: np.ndarray, sample_us: np.ndarray) -> np.ndarray:
    """Linear interpolation of states (..., M, D) (heading in column 2) given at sorted integer-microsecond
    `times_us` (M,) at `sample_us` inside their span; the heading is unwrapped over M and wrapped back."""
    batch_shape, (num_times, dim) = states.shape[:-2], states.shape[-2:]
    flat = np.ascontiguousarray(states, dtype=np.float64).reshape(-1, num_times, dim)
    out = _interpolate_unwrapped(np.ascontiguousarray(times_us, dtype=np.int64), flat,
                                 np.ascontiguousarray(sample_us, dtype=np.int64))
    out[..., 2] = wrap_angle(out[..., 2])
    return out.reshape(batch_shape + out.shape[1:])


def local_to_reference_poses(ego_pose: np.ndarray, local_poses: np.ndarray, interval_s: float) -> np.ndarray:
    """(P, N, 3) ego-local poses at interval_s * (1..N) -> (P, 41, 3) global reference poses at 0.1 s."""
    local_poses = np.asarray(local_poses, dtype=np.float64)
    num_proposals, num_poses = local_poses.shape[:2]
    global_poses = relative_to_absolute_se2(ego_pose[:3], local_poses)
    with_start = np.concatenate([np.broadcast_to(ego_pose[:3], (num_proposals, 1, 3)), global_poses], axis=1)
    times = np.concatenate([[0.0], pose_times_s(num_poses, interval_s)])
    return interpolate_poses(times, with_start, SAMPLE_TIMES_S)


def validate_proposals(proposals, name: str = "proposals") -> np.ndarray:
    """(P, N, 3) finite float array, or a ValueError that says what is wrong."""
    arr = np.asarray(proposals, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[1] < 1:
        raise ValueError(f"{name} must have shape (P, N, 3) of (x, y, heading), got {np.shape(proposals)}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} contains a non-finite value at index {tuple(int(i) for i in bad)}")
    return arr
