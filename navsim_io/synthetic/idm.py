"""The Intelligent Driver Model: the car-following law of every vehicle in the world, the ego included."""

from __future__ import annotations

import numpy as np


def idm_acceleration(v: float, v0: float, gap: float, v_lead: float, a_max: float, b: float, headway: float,
                     s0: float = 2.0) -> float:
    """Intelligent Driver Model acceleration (Treiber et al.), gap = bumper-to-bumper distance to the leader."""
    v0 = max(v0, 0.1)
    free = 1.0 - (v / v0) ** 4
    if not np.isfinite(gap):
        return a_max * free
    s_star = s0 + max(0.0, v * headway + v * (v - v_lead) / (2.0 * np.sqrt(a_max * b)))
    return a_max * (free - (s_star / max(gap, 0.1)) ** 2)
