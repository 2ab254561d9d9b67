"""NAVSIM's batched LQR trajectory tracker (docs/pdm_score.md, 'LQR tracker').

The reference poses are first fitted (batched) with regularised least squares to a velocity and a curvature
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


@njit(cache=True)
def _integrate_profile(solution, dt: float):
    """[x0, x0 + dt*d0, x0 + (dt*d0 + dt*d1), ...] of each row (x0, d0, d1, ...): (B, K + 1) -> (B, K + 1).

    NumPy's x0 + [0, cumsum(d * dt)] step by step, signed zeros included.
    """
    profile = np.empty_like(solution)
    for b in range(solution.shape[0]):
        profile[b, 0] = solution[b, 0] + 0.0
        total = 0.0
        for k in range(1, solution.shape[1]):
            step = solution[b, k] * dt
            total = step if k == 1 else total + step
            profile[b, k] = solution[b, 0] + total
    return profile


@njit(cache=True)
def _velocity_fit_rhs(diffs, cos_heading, sin_heading, dt: float, dt2: float):
    """A^T y of the velocity fit (B, m): the along-heading displacements summed from the end (suffix sums)."""
    out = np.empty(cos_heading.shape)
    for b in range(out.shape[0]):
        suffix = 0.0
        for j in range(out.shape[1] - 1, -1, -1):
            along = cos_heading[b, j] * diffs[b, j, 0] + sin_heading[b, j] * diffs[b, j, 1]
            suffix = along if j == out.shape[1] - 1 else suffix + along
            out[b, j] = (dt if j == 0 else dt2) * suffix
    return out


@njit(cache=True)
def _curvature_design(velocity, dt: float, dt2: float):
    """C (B, m, m) of the curvature fit: column 0 = v_j dt, C[j, i] = v_j dt^2 for 1 <= i <= j, else 0."""
    batch, m = velocity.shape
    c_mat = np.zeros((batch, m, m))
    for b in range(batch):
        for j in range(m):
            c_mat[b, j, 0] = velocity[b, j] * dt
            if j > 0:
                scaled = velocity[b, j] * dt2
                for i in range(1, m):
                    c_mat[b, j, i] = (1.0 if i <= j else 0.0) * scaled  # the lower-triangle mask times v dt^2
    return c_mat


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


@lru_cache(maxsize=8)
def _curvature_penalty(m: int) -> np.ndarray:
    """Q of the curvature fit: the curvature-rate penalty, and a tiny one on the initial curvature."""
    q_mat = CURVATURE_RATE_PENALTY * np.eye(m)
    q_mat[0, 0] = INITIAL_CURVATURE_PENALTY
    return q_mat


def fit_velocity_curvature_profiles(poses: np.ndarray, dt: float = DISCRETIZATION_TIME):
    """Velocity and curvature profiles (B, M) of reference poses (B, M + 1, 3) (nuPlan's least-squares fits).

    The element-wise parts are compiled; the trigonometry, the einsum reductions, the matmul and the solve stay
    NumPy's calls on the same operands, so every bit is what the all-NumPy fit gave.
    """
    m = poses.shape[1] - 1
    dt, dt2 = float(dt), float(dt) ** 2
    diffs = np.diff(poses, axis=1)
    dheading = wrap_angle(diffs[..., 2])
    headings = poses[:, :-1, 2]

    # Velocity fit: d_j = dt * (v0 + dt * sum_{i<j} a_i) * (cos, sin)(heading_j).
    a_t_y = _velocity_fit_rhs(diffs, np.cos(headings), np.sin(headings), dt, dt2)
    # einsum, not a BLAS matmul: each proposal's fit is then bit-identical whatever the batch it is scored in.
    velocity = _integrate_profile(np.einsum("bj,ij->bi", a_t_y, _velocity_fit_operator(m, dt)), dt)

    # Curvature fit: dheading_j = dt * v_j * (k0 + dt * sum_{i<j} kdot_i).
    c_mat = _curvature_design(velocity, dt, dt2)
    c_t = c_mat.transpose(0, 2, 1)
    c_t_y = np.einsum("bij,bj->bi", c_t, dheading)
    # NAVSIM multiplies by pinv(); an LU solve of this positive-definite system agrees to ~1e-12 and is 15x faster.
    solution = np.linalg.solve(c_t @ c_mat + _curvature_penalty(m), c_t_y[..., None])[..., 0]
    return velocity, _integrate_profile(solution, dt)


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
