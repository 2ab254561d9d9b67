"""The Intelligent Driver Model: the car-following law of every vehicle in the world, the ego included; and its ACC
variant, with which the expert follows a car that is changing into its lane."""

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


COOLNESS = 0.99  # the ACC model's weight of the constant-acceleration heuristic (Kesting, Treiber & Helbing 2010)


def acc_model_acceleration(a_idm: float, v: float, gap: float, v_lead: float, b: float) -> float:
    """IDM acceleration `a_idm` tempered by the constant-acceleration heuristic (the ACC model, leader at constant
    speed): a leader that appears close but is not closing in (a car cutting in at the follower's speed) makes
    IDM brake hard, a driver only eases off, braking about `b` more than the kinematics need to avoid it."""
    a_cah = -max(0.0, v - v_lead) ** 2 / (2.0 * max(gap, 0.1))
    if a_idm >= a_cah:
        return a_idm
    return (1.0 - COOLNESS) * a_idm + COOLNESS * (a_cah + b * float(np.tanh((a_idm - a_cah) / b)))
