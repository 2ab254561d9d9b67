"""nuPlan/NAVSIM comfort checks on simulated states (docs/pdm_score.md, 'Comfort (C)', 'History comfort (HC)').

Six Savitzky-Golay filtered signals must stay strictly inside nuPlan's bounds at every sample. The two NAVSIM
versions differ only in window lengths (v1.1 passes the horizon length at four call sites, v2 keeps the defaults
8 / 15) and in v2 shifting the longitudinal/lateral acceleration to the box centre. The yaw filters always use the
default window 5 (the argument is never forwarded), the acceleration pre-smoothing of the jerks always window 8.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from navsim_io.pdm import ego
from navsim_io.pdm.world import STATE_AX, STATE_AY, STATE_HEADING, STATE_YAW_ACC, STATE_YAW_RATE

MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LAT_ACCEL = 4.89
MAX_LON_ACCEL = 2.40
MIN_LON_ACCEL = -4.05
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_RATE = 0.95
DECIMALS = 8
# Open bounds of the six checks, in comfort_checks' order.
_LOW = np.array([MIN_LON_ACCEL, -MAX_ABS_LAT_ACCEL, -MAX_ABS_MAG_JERK, -MAX_ABS_LON_JERK, -MAX_ABS_YAW_ACCEL,
                 -MAX_ABS_YAW_RATE])
_HIGH = np.array([MAX_LON_ACCEL, MAX_ABS_LAT_ACCEL, MAX_ABS_MAG_JERK, MAX_ABS_LON_JERK, MAX_ABS_YAW_ACCEL,
                  MAX_ABS_YAW_RATE])


@lru_cache(maxsize=64)
def _savgol_operator(n: int, window: int, polyorder: int, deriv: int, delta: float) -> np.ndarray:
    """(n, n) matrix M with savgol_filter(y) == M @ y for every y of length n (mode 'interp' is linear in y).

    Applying SciPy's filter to the identity once and then multiplying is the same linear map, evaluated for
    all proposals in one matmul instead of SciPy's per-row edge polynomial fits.
    """
    eye = np.eye(n)
    return savgol_filter(eye, window_length=window, polyorder=polyorder, deriv=deriv, delta=delta, axis=0)


def _filter(values: np.ndarray, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    n = values.shape[-1]
    operator = _savgol_operator(n, min(window, n), polyorder, deriv, float(delta))
    return np.einsum("...j,ij->...i", values, operator)  # batch-independent bits, unlike a BLAS matmul


def _smooth(values: np.ndarray, window: int, polyorder: int = 2) -> np.ndarray:
    return np.round(_filter(values, window, polyorder), DECIMALS)


def _derivative(values: np.ndarray, delta: float, window: int, polyorder: int = 2, deriv: int = 1) -> np.ndarray:
    return _filter(values, window, polyorder, deriv, delta)


def phase_unwrap(headings: np.ndarray) -> np.ndarray:
    """nuPlan's unwrap: subtract 2*pi times the cumulative round(diff / 2*pi)."""
    two_pi = 2.0 * np.pi
    adjustments = np.zeros_like(headings)
    adjustments[..., 1:] = np.cumsum(np.round(np.diff(headings, axis=-1) / two_pi), axis=-1)
    return headings - two_pi * adjustments


def comfort_checks(states: np.ndarray, version: str = "v1.1", step_s: float = 0.1) -> np.ndarray:
    """(B, T, 11) states at step_s -> (B, 6) bool: lon acc, lat acc, jerk magnitude, lon jerk, yaw acc, yaw rate."""
    n_time = states.shape[1]
    delta = float(np.diff(np.arange(n_time, dtype=np.float64) * step_s).mean())
    acc_x, acc_y = states[..., STATE_AX], states[..., STATE_AY]
    if version == "v1.1":
        lon_lat_window, jerk_window = n_time, n_time
        lon, lat = acc_x, acc_y
    else:
        lon_lat_window, jerk_window = 8, 15
        # nuPlan's get_acceleration_shifted as coded: displacement * (yaw_rate**2 + yaw_acc), added to x only.
        d = ego.REAR_AXLE_TO_CENTER
        lon = acc_x + d * states[..., STATE_YAW_RATE] ** 2 + d * states[..., STATE_YAW_ACC]
        lat = acc_y
    magnitude = np.hypot(acc_x, acc_y)
    heading = phase_unwrap(states[..., STATE_HEADING])
    # Signals that share a filter are filtered in one call (the same per-row arithmetic, fewer NumPy calls).
    accelerations = _smooth(np.stack([lon, lat]), lon_lat_window)
    jerks = np.round(_derivative(_smooth(np.stack([magnitude, lon]), 8), delta, jerk_window), DECIMALS)
    yaw_acc = np.round(_derivative(heading, delta, 5, polyorder=3, deriv=2), DECIMALS)
    yaw_rate = np.round(_derivative(heading, delta, 5), DECIMALS)
    values = np.concatenate([accelerations, jerks, yaw_acc[None], yaw_rate[None]])  # (6, B, T)
    return np.all((values > _LOW[:, None, None]) & (values < _HIGH[:, None, None]), axis=-1).T


def is_comfortable(states: np.ndarray, version: str = "v1.1") -> np.ndarray:
    """(B,) float 1/0: all six checks pass."""
    return comfort_checks(states, version).all(axis=-1).astype(np.float64)


# Two-frame extended comfort (EC, NAVSIM v2; docs/pdm_score.md): the simulated ego motion of a frame and of the
# frame ~0.5 s earlier must agree where they overlap in absolute time. Thresholds on the RMS feature difference.
EC_MAX_RMS_ACCELERATION = 0.7  # m/s^2
EC_MAX_RMS_JERK = 0.5  # m/s^3
EC_MAX_RMS_YAW_RATE = 0.1  # rad/s
EC_MAX_RMS_YAW_ACCELERATION = 0.1  # rad/s^2
EC_MAX_INTERVAL_S = 0.55


def extended_comfort_features(states: np.ndarray, step_s: float = 0.1) -> np.ndarray:
    """(B, T, 11) states -> (4, B, T): acceleration magnitude, jerk magnitude, yaw rate, yaw acceleration.

    NAVSIM's `extract_features` with its defaults: the unshifted hypot(acc_x, acc_y) smoothed (SG p2, window 8),
    its SG derivative (p2, window 15), and SG first/second derivatives of the unwrapped heading (both p2, window
    5), each rounded to 8 decimals.
    """
    n_time = states.shape[1]
    delta = float(np.diff(np.arange(n_time, dtype=np.float64) * step_s).mean())
    acceleration = _smooth(np.hypot(states[..., STATE_AX], states[..., STATE_AY]), 8)
    jerk = np.round(_derivative(acceleration, delta, 15), DECIMALS)
    heading = phase_unwrap(states[..., STATE_HEADING])
    yaw_rate = np.round(_derivative(heading, delta, 5), DECIMALS)
    yaw_acceleration = np.round(_derivative(heading, delta, 5, polyorder=2, deriv=2), DECIMALS)
    return np.stack([acceleration, jerk, yaw_rate, yaw_acceleration])


def two_frame_extended_comfort(current: np.ndarray, previous: np.ndarray, interval_s: float,
                               step_s: float = 0.1) -> np.ndarray:
    """EC of (B, T, 11) simulated states of a frame and of the frame `interval_s` earlier -> (B,) float 1/0.

    The overlap o = round(interval_s / step_s) aligns current[0 : T-o] with previous[o : T] (the same absolute
    times; 36 states for 41 states at 0.1 s and 0.5 s apart); EC = 1 iff the RMS over time of every feature
    difference is <= its threshold (SceneAggregator._compute_two_frame_comfort, ego_is_two_frame_extended_comfort).
    NAVSIM asserts 0 < interval < 0.55 s; so does this (ValueError), and also that the overlap is a proper one.
    """
    current, previous = np.asarray(current, dtype=np.float64), np.asarray(previous, dtype=np.float64)
    if current.ndim == 2:
        return two_frame_extended_comfort(current[None], previous[None], interval_s, step_s)
    if current.shape != previous.shape or current.ndim != 3:
        raise ValueError(f"two-frame comfort needs two (B, T, 11) state arrays of one shape, got {current.shape} "
                         f"and {previous.shape}")
    if not 0.0 < interval_s < EC_MAX_INTERVAL_S:
        raise ValueError(f"two-frame comfort needs frames 0 < dt < {EC_MAX_INTERVAL_S} s apart, got {interval_s} s")
    overlap = round(interval_s / step_s)
    if not 0 < overlap < current.shape[1] - 2:
        raise ValueError(f"two-frame comfort: frames {interval_s} s apart give no usable overlap of "
                         f"{current.shape[1]} states at {step_s} s")
    diff = extended_comfort_features(current[:, :-overlap], step_s) - \
        extended_comfort_features(previous[:, overlap:], step_s)
    rms = np.sqrt(np.mean(diff ** 2, axis=-1))  # (4, B)
    limits = np.array([EC_MAX_RMS_ACCELERATION, EC_MAX_RMS_JERK, EC_MAX_RMS_YAW_RATE, EC_MAX_RMS_YAW_ACCELERATION])
    return np.all(rms <= limits[:, None], axis=0).astype(np.float64)
