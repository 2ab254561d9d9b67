"""Closed-loop simulation of reference poses: LQR tracker driving the kinematic bicycle (NAVSIM's PDMSimulator)."""

from __future__ import annotations

import numpy as np
from numba import njit

from navsim_io.pdm import bicycle
from navsim_io.pdm.tracker import DISCRETIZATION_TIME, fit_velocity_curvature_profiles, lqr_command, tracking_targets


@njit(cache=True)
def _rollout(reference, v_ref, windows, states, dt):
    for b in range(states.shape[0]):
        for i in range(1, states.shape[1]):
            accel, steering_rate = lqr_command(states[b, i - 1], reference[b, i - 1], v_ref[b, i - 1],
                                               windows[b, i - 1], dt)
            bicycle.step(states[b, i - 1], accel, steering_rate, dt, states[b, i])


def simulate(reference_poses: np.ndarray, initial_state: np.ndarray, dt: float = DISCRETIZATION_TIME) -> np.ndarray:
    """(B, T, 3) reference poses + (11,) true initial state -> (B, T, 11) simulated states (state 0 = initial)."""
    reference_poses = np.ascontiguousarray(reference_poses, dtype=np.float64)
    velocity, curvature = fit_velocity_curvature_profiles(reference_poses, dt)
    v_ref, windows = tracking_targets(velocity, curvature)
    states = np.empty(reference_poses.shape[:2] + (initial_state.shape[-1],))
    states[:, 0] = initial_state
    _rollout(reference_poses, np.ascontiguousarray(v_ref), np.ascontiguousarray(windows), states, float(dt))
    return states
