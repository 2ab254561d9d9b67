"""Lane changes: who is in a lane next to a vehicle, when a traffic vehicle changes lanes, and the lateral move.

The decision is MOBIL-like (Kesting, Treiber & Helbing 2007): a vehicle changes when its IDM acceleration behind
the target lane's leader beats its current one by CHANGE_THRESHOLD (the new follower's braking, weighted by
POLITENESS, counted against it; a move left needs KEEP_RIGHT more, a move right as much less, so overtakers
return right and oncoming traffic keeps off the centre line), and only into a safe gap: neither it nor the new
follower would brake harder than its safe deceleration. A cutter (simulation.py puts one next to the ego in some
logs) wants the ego's lane instead, accepts a harder brake of the ego (CUTTER_SAFE_DECEL) and changes only while
5-25 m ahead of it: a cut-in.

The move itself is a half-cosine of the lateral offset over the distance covered in 3-4 s: lateral acceleration
offset * pi^2 / (2 T^2) (at most 2.0 m/s^2 for a 3.7 m lane in 3 s), the heading following the offset's slope,
and a vehicle that brakes mid-change slows its sideways motion with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.idm import idm_acceleration

DURATION_S = (3.0, 4.0)        # a lane change takes this long at constant speed
CHECK_EVERY_S = 1.0            # how often a vehicle reconsiders its lane
MIN_SPEED = 2.0                # m/s: no lane changes in queues
MIN_LANE_LEFT = 25.0           # m of target lane ahead needed (no changes just before a junction)
CHANGE_THRESHOLD = 0.5         # m/s^2 of acceleration gained
SETTLE_S = 10.0                # s after a lane change before the next one (no weaving)
POLITENESS = 0.3
KEEP_RIGHT = 0.3               # m/s^2 a move left must gain on top, a move right less: traffic keeps right
SAFE_DECEL = 1.0               # m/s^2 the vehicle or its new follower may have to brake at most
CUTTER_SAFE_DECEL = 3.0        # ... what a cutter forces on the ego
CUT_IN_GAP = (5.0, 25.0)       # m, bumper to bumper: a cut-in enters the ego's lane this far ahead of it
MIN_GAP = 3.0                  # m bumper to bumper to the new leader and follower, whatever the speeds
FOLLOWER_IDM = (1.5, 2.0, 1.0)  # a_max, b, headway assumed for the new follower (its own are not known)


def smooth_offset(offset0: float, tau: float) -> tuple[float, float]:
    """Offset and its derivative in tau of a half-cosine move from `offset0` (tau = 0) to 0 (tau = 1)."""
    if not 0.0 <= tau < 1.0:
        return 0.0, 0.0
    return offset0 * 0.5 * (1.0 + np.cos(np.pi * tau)), -offset0 * 0.5 * np.pi * np.sin(np.pi * tau)


@dataclass
class LaneChange:
    """An ongoing move onto the centreline of the vehicle's (new) path, by arc length along it."""

    offset0: float     # m, the lateral offset from the new lane's centre when it began (left positive)
    s_start: float     # arc length on the new path where it began
    distance: float    # m it takes

    def offset(self, s: float) -> tuple[float, float]:
        """Lateral offset and its slope (d offset / d s) at arc length s."""
        off, d_tau = smooth_offset(self.offset0, (s - self.s_start) / self.distance)
        return off, d_tau / self.distance

    def done(self, s: float) -> bool:
        return s - self.s_start >= self.distance


def changing_lanes(agents) -> np.ndarray:
    """(M,) bool: the agents of an AgentState that are changing lanes (their lane target is not their own pose)."""
    if agents.lane_target is None:
        return np.zeros(len(agents.ids), dtype=bool)
    return np.any(agents.lane_target[:, :2] != agents.xy, axis=1)


def lane_occupants(lane, xy: np.ndarray, agent_xy: np.ndarray, heading: np.ndarray, speed: np.ndarray,
                   changing: np.ndarray, margin: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Along-lane offsets from `xy` of the agents (positions, headings, speeds), and which of them occupy `lane`.

    An agent occupies the lane when it is within half a lane width plus `margin` of its centre, or, if it is
    changing lanes (`changing`, (M,) bool, see changing_lanes), within 1.6 lane widths and moving sideways towards
    it (already changing into it from the far side), so two vehicles do not change into the same gap from both
    sides. A pedestrian crossing the road moves sideways too but changes no lane, and does not count.
    """
    s_ref, _ = pl.project(lane.centerline, lane.s, xy[None])
    s_ag, lat = pl.project(lane.centerline, lane.s, agent_xy)
    occupying = np.abs(lat) < lane.width / 2 + margin
    changing = np.asarray(changing, dtype=bool)
    if np.any(changing):
        k = np.clip(np.searchsorted(lane.s, s_ag) - 1, 0, len(lane.s) - 2)
        seg = lane.centerline[k + 1] - lane.centerline[k]
        dh = heading - np.arctan2(seg[:, 1], seg[:, 0])
        towards = -np.sign(lat) * speed * np.sin(dh) > 0.2
        occupying |= changing & (np.abs(lat) < 1.6 * lane.width) & towards
    return s_ag - s_ref[0], occupying


def choose_lane(veh, agents, index: int, a_now: float, ego: int) -> int | None:
    """The neighbour lane `veh` (a traffic Vehicle, index `index` in `agents`, -1 if not there) should change to now,
    or None.

    `a_now` is its IDM acceleration in its own lane, `ego` the index of the ego in `agents` (-1 if absent).
    """
    town = veh.path.town
    lane = town.lanes[veh.path.lanes[veh.path.lane_index_at(veh.s)]]
    if lane.is_connector or veh.v < MIN_SPEED:
        return None
    xy = veh.pose()[:2]
    near = np.sum((agents.xy - xy) ** 2, axis=1) < 60.0 ** 2
    if 0 <= index < len(near):
        near[index] = False
    idx = np.nonzero(near)[0]
    best, best_gain = None, CHANGE_THRESHOLD
    for target, bias in ((lane.left, KEEP_RIGHT), (lane.right, -KEEP_RIGHT)):
        if target is None:
            continue
        tl = town.lanes[target]
        if tl.length - float(pl.project(tl.centerline, tl.s, xy[None])[0][0]) < MIN_LANE_LEFT:
            continue
        along, occupying = lane_occupants(tl, xy, agents.xy[idx], agents.heading[idx], agents.speed[idx],
                                          changing_lanes(agents)[idx])
        half = 0.5 * (veh.length + agents.length[idx])
        gaps = np.where(along > 0, along - half, -along - half)
        ahead, behind = occupying & (along > 0), occupying & (along <= 0)
        if np.any(occupying & (gaps < MIN_GAP)):
            continue
        gap_lead, v_lead = np.inf, 0.0
        if np.any(ahead):
            j = int(np.argmin(np.where(ahead, gaps, np.inf)))
            gap_lead, v_lead = float(gaps[j]), float(agents.speed[idx[j]])
        a_new = idm_acceleration(veh.v, veh.desired_speed(), gap_lead, v_lead, veh.a_max, veh.b, veh.headway)
        a_follower = 0.0
        follower = -1
        if np.any(behind):
            j = int(np.argmin(np.where(behind, gaps, np.inf)))
            follower = int(idx[j])
            v_f = float(agents.speed[follower])
            a_follower = idm_acceleration(v_f, v_f + 1.0, float(gaps[j]), veh.v, *FOLLOWER_IDM)
        if veh.cutter:
            ego_gap = float(gaps[list(idx).index(ego)]) if ego in idx and follower == ego else None
            if ego_gap is None or not CUT_IN_GAP[0] <= ego_gap <= CUT_IN_GAP[1] or \
                    min(a_new, a_follower) < -CUTTER_SAFE_DECEL:
                continue
            return target
        if min(a_new, a_follower) < -SAFE_DECEL:
            continue
        gain = a_new - a_now - POLITENESS * max(0.0, -a_follower) - bias
        if gain > best_gain:
            best, best_gain = target, gain
    return best

