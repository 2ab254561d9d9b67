"""NAVSIM's batched LQR trajectory tracker (docs/pdm_score.md, 'LQR tracker').

The reference poses are first fitted (batched numpy) with regularised least squares to a velocity and a curvature
profile; at every step a one-step longitudinal LQR picks the acceleration and a 10-step lateral LQR the steering
rate (`lqr_command`, compiled with numba because the closed loop is sequential in time).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit

from navsim_io.geometry import wrap_angle
from navsim_io.pdm.ego import WHEEL_BASE

Q_LONGITUDINAL = 10.0
R_LONGITUDINAL = 1.0
Q_LATERAL_DIAG = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
R_LATERAL = 1.0
DISCRETIZATION_TIME = 0.1
TRACKING_HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_PROPORTIONAL_GAIN = 0.5
STOPPING_VELOCITY = 0.2


def _integrate_profile(initial: np.ndarray, derivatives: np.ndarray, dt: float) -> np.ndarray:
    """[initial, initial + dt*d0, ...]: (B,) and (B, K) -> (B, K + 1)."""
    profile = np.empty((derivatives.shape[0], derivatives.shape[1] + 1))
    profile[:, 0] = 0.0
    np.cumsum(derivatives * dt, axis=-1, out=profile[:, 1:])
    return initial[:, None] + profile


@lru_cache(maxsize=8)
def _velocity_fit_operator(m: int, dt: float) -> np.ndarray:
    """pinv(A^T A + jerk_penalty R^T R) of the velocity fit for m displacements.

    Each displacement contributes cos^2 + sin^2 = 1 to A^T A, so the normal matrix does not depend on the
    headings and is inverted once; only A^T y is per proposal.
    """
    # Row j of the along-heading design matrix: [dt, dt^2 for a_i with i < j].
    a_x = np.concatenate([np.full((m, 1), dt), dt**2 * np.tril(np.ones((m, m - 1)), k=-1)], axis=1)
    # nuPlan's "banded difference matrix" as coded: the second assignment overwrites the first, so all but the
    # last row penalise the acceleration itself, not its difference. Kept: it changes the tracked speed.
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] = np.eye(m - 2)
    band[:, :-1] = -np.eye(m - 2)
    r_mat = np.concatenate([np.zeros((m - 2, 1)), band], axis=1)
    return np.linalg.pinv(a_x.T @ a_x + JERK_PENALTY * (r_mat.T @ r_mat))


def fit_velocity_curvature_profiles(poses: np.ndarray, dt: float = DISCRETIZATION_TIME):
    """Velocity and curvature profiles (B, M) of reference poses (B, M + 1, 3) (nuPlan's least-squares fits)."""
    batch, num_poses = poses.shape[:2]
    m = num_poses - 1
    diffs = np.diff(poses, axis=1)
    dheading = wrap_angle(diffs[..., 2])
    headings = poses[:, :-1, 2]

    # Velocity fit: d_j = dt * (v0 + dt * sum_{i<j} a_i) * (cos, sin)(heading_j); A^T y via suffix sums.
    along = np.cos(headings) * diffs[..., 0] + np.sin(headings) * diffs[..., 1]  # (B, m)
    suffix = np.cumsum(along[:, ::-1], axis=1)[:, ::-1]
    a_t_y = np.concatenate([dt * suffix[:, :1], dt**2 * suffix[:, 1:]], axis=1)
    # einsum, not a BLAS matmul: each proposal's fit is then bit-identical whatever the batch it is scored in.
    solution = np.einsum("bj,ij->bi", a_t_y, _velocity_fit_operator(m, float(dt)))
    velocity = _integrate_profile(solution[:, 0], solution[:, 1:], dt)

    # Curvature fit: dheading_j = dt * v_j * (k0 + dt * sum_{i<j} kdot_i).
    c_mat = np.repeat(np.tri(m)[None], batch, axis=0)
    c_mat[:, :, 0] = velocity * dt
    c_mat[:, 1:, 1:] *= (velocity * dt**2)[:, 1:, None]
    q_mat = CURVATURE_RATE_PENALTY * np.eye(m)
    q_mat[0, 0] = INITIAL_CURVATURE_PENALTY
    c_t = c_mat.transpose(0, 2, 1)
    c_t_y = np.einsum("bij,bj->bi", c_t, dheading)
    # NAVSIM multiplies by pinv(); an LU solve of this positive-definite system agrees to ~1e-12 and is 15x faster.
    solution = np.linalg.solve(c_t @ c_mat + q_mat, c_t_y[..., None])[..., 0]
    curvature = _integrate_profile(solution[:, 0], solution[:, 1:], dt)
    return velocity, curvature


def tracking_targets(velocity: np.ndarray, curvature: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step i: v_ref = v[min(i + 10, last)] and the 10-step curvature window kappa[min(i + k, last)]."""
    last = velocity.shape[1] - 1
    steps = np.arange(velocity.shape[1])
    ref_idx = np.minimum(steps + TRACKING_HORIZON, last)
    window_idx = np.minimum(steps[:, None] + np.arange(TRACKING_HORIZON)[None], last)
    return velocity[:, ref_idx], curvature[:, window_idx]


@njit(cache=True)
def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


@njit(cache=True)
def lqr_command(state, ref_pose, v_ref: float, curvature, dt: float):
    """(acceleration, steering rate) for one state (11,) tracking ref_pose (3,) (NAVSIM's BatchLQRTracker step).

    Longitudinal: one-step LQR on the speed 1 s ahead (a = -B q (v - v_ref) / (B^2 q + r), B = N dt), or the
    proportional stopping controller near standstill. Lateral: the 10 Euler steps of (e, psi, delta) with the
    steering rate held constant, composed in closed form, then the one-step LQR with heading and steering
    errors wrapped.
    """
    velocity = state[3]
    if v_ref <= STOPPING_VELOCITY and velocity <= STOPPING_VELOCITY:
        return -STOPPING_PROPORTIONAL_GAIN * (velocity - v_ref), 0.0
    b_lon = TRACKING_HORIZON * dt
    accel = -(b_lon * Q_LONGITUDINAL * (velocity - v_ref)) / (b_lon * Q_LONGITUDINAL * b_lon + R_LONGITUDINAL)

    dx, dy = state[0] - ref_pose[0], state[1] - ref_pose[1]
    e = -dx * math.sin(ref_pose[2]) + dy * math.cos(ref_pose[2])
    psi0 = _wrap(state[2] - ref_pose[2])
    delta0 = state[7]
    # Zero-input response (e_n, psi_n) and unit-steering-rate response (be, bpsi) of the composed dynamics.
    psi, e_n, b_cum, kb_cum, c_cum, be = psi0, e, 0.0, 0.0, 0.0, 0.0
    for k in range(TRACKING_HORIZON):
        speed = velocity + k * dt * accel
        a_k = speed * dt
        e_n += a_k * psi
        be += a_k * dt * kb_cum
        b_k = speed * dt / WHEEL_BASE
        b_cum += b_k
        kb_cum += k * b_k
        c_cum += speed * curvature[k] * dt
        psi = psi0 + delta0 * b_cum - c_cum
    psi_n = _wrap(psi)
    delta_n = _wrap(delta0)
    bpsi = dt * kb_cum
    bdelta = TRACKING_HORIZON * dt
    q0, q1, q2 = Q_LATERAL_DIAG
    num = q0 * be * e_n + q1 * bpsi * psi_n + q2 * bdelta * delta_n
    den = q0 * be * be + q1 * bpsi * bpsi + q2 * bdelta * bdelta + R_LATERAL
    return accel, -num / den
