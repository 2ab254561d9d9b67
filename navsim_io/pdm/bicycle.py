"""NAVSIM's batched kinematic bicycle model (docs/pdm_score.md): first-order command lags + Euler steps."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from navsim_io.vehicle import WHEEL_BASE

MAX_STEERING_ANGLE = math.pi / 3.0
ACCEL_TIME_CONSTANT = 0.2
STEERING_ANGLE_TIME_CONSTANT = 0.05


@njit(cache=True)
def step(state, accel_cmd: float, steering_rate_cmd: float, dt: float, out) -> None:
    """Write the next (11,) state into `out`; derivatives use the previous speed, heading and steering."""
    accel, steering, velocity, heading = state[5], state[7], state[3], state[2]
    new_accel = dt / (dt + ACCEL_TIME_CONSTANT) * (accel_cmd - accel) + accel
    ideal_steering = dt * steering_rate_cmd + steering
    new_steering = dt / (dt + STEERING_ANGLE_TIME_CONSTANT) * (ideal_steering - steering) + steering
    new_steering_rate = (new_steering - steering) / dt
    out[0] = state[0] + velocity * math.cos(heading) * dt
    out[1] = state[1] + velocity * math.sin(heading) * dt
    yaw = heading + velocity * math.tan(steering) / WHEEL_BASE * dt
    out[2] = math.atan2(math.sin(yaw), math.cos(yaw))
    out[3] = velocity + new_accel * dt
    out[4] = 0.0  # no lateral velocity after t = 0
    out[5] = new_accel
    out[6] = 0.0  # nor lateral acceleration
    out[7] = min(max(steering + new_steering_rate * dt, -MAX_STEERING_ANGLE), MAX_STEERING_ANGLE)
    out[8] = new_steering_rate
    out[9] = out[3] * math.tan(out[7]) / WHEEL_BASE
    out[10] = (out[9] - state[9]) / dt


@njit(cache=True)
def propagate(states, accel_cmd, steering_rate_cmd, dt: float):
    """Batched `step`: (B, 11) states and (B,) commands -> (B, 11) next states."""
    out = np.empty_like(states)
    for b in range(states.shape[0]):
        step(states[b], accel_cmd[b], steering_rate_cmd[b], dt, out[b])
    return out
