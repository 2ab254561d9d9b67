"""PDM-Closed's batched IDM longitudinal policy (docs/pdm_score.md, 'PDM-Closed'), NAVSIM's constants and quirks.

The acceleration exponent is 10 (not the textbook 4) and the step is explicit Euler without clamping the speed.
"""

from __future__ import annotations

import numpy as np

SPEED_LIMIT_FRACTIONS = np.array([0.2, 0.4, 0.6, 0.8, 1.0])
FALLBACK_TARGET_VELOCITY = 15.0
MIN_GAP_TO_LEAD_AGENT = 1.0
HEADWAY_TIME = 1.5
ACCEL_MAX = 1.5
DECEL_MAX = 3.0
ACCELERATION_EXPONENT = 10
_COMFORT_TERM = 2.0 * float(np.sqrt(ACCEL_MAX * DECEL_MAX))


def target_velocities(speed_limit_mps: float | None) -> np.ndarray:
    """One target speed per policy: fraction x speed limit, or x 15 m/s when the limit is unknown."""
    base = FALLBACK_TARGET_VELOCITY if speed_limit_mps is None else speed_limit_mps
    return SPEED_LIMIT_FRACTIONS * base


