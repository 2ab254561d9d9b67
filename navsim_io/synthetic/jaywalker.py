"""Jaywalkers: pedestrians who cross the road in front of the ego, away from any crosswalk, without waiting for it.

Every other pedestrian of the world lets an approaching car pass (traffic.py), so without these the expert never
has to yield to someone stepping into its lane. A jaywalker waits on the sidewalk beside a point of the ego's
route until the ego would reach it soon (it steps out so as to be in the ego's lane JAYWALK_WARNING_S before the
ego gets there at its current speed, and only while the ego can still stop comfortably), then walks straight
across the whole road to the far sidewalk and stays there. It still yields to every other vehicle, like any
pedestrian, so that no car but the ego ever has to brake for it (and it never walks into the ego's box). While it
is on its way, the stretch it will walk in the next JAYWALK_LOOK_S (`sweep`, AgentState.crossing) is what the
expert anticipates (`crossing_lead`): it brakes when it sees someone step off the kerb towards its lane, not once
the pedestrian is already in it.

The scenario kind "jaywalker" (`on_road_ahead`) counts any pedestrian on a roadblock (not on or at a crosswalk, not
in a junction) ahead of the ego, so the mid-block crossers of traffic.py count too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely import contains_xy, prepare
from shapely.ops import unary_union

from navsim_io import vehicle
from navsim_io.synthetic.lanepath import LanePath
from navsim_io.synthetic.town import SIDEWALK_GAP, SIDEWALK_WIDTH, Town
from navsim_io.synthetic.traffic import AgentState, draw_size

JAYWALK_AHEAD = (35.0, 120.0)   # m along the ego's path from its start to the crossing point
LANE_END_CLEARANCE = 12.0      # m the crossing keeps from both ends of its lane (crosswalks lie within 4.4 m)
OBJECT_CLEARANCE = 10.0        # m the crossing keeps from static objects and stalled cars (it would wait forever)
JAYWALK_SPEED = (1.2, 1.8)     # m/s, brisker than the sidewalk walkers
JAYWALK_WARNING_S = (2.0, 4.0)  # s it is in the ego's lane before the ego would get there at its current speed
JAYWALK_DECEL = 2.5            # m/s^2: it steps out only while the ego can still stop at this deceleration ...
JAYWALK_MIN_GAP = 8.0          # m ... this far before the crossing
JAYWALK_LOOK_S = 6.0           # s of its walk ahead that the expert anticipates
KIND_AHEAD = 30.0              # m ahead of the ego's front a pedestrian on the road counts as a jaywalker scene
KIND_LATERAL = 10.0            # m either side of the ego's heading line
CROSSWALK_MARGIN = 1.0         # m round a crosswalk that still counts as on it (its ends reach over the shoulder)


@dataclass
class Jaywalker:
    """Walks once from `start` to `end` (a straight line across the road) when triggered by the ego."""

    track: str
    start: np.ndarray        # (2,) on one sidewalk
    end: np.ndarray          # (2,) on the other
    crossing: np.ndarray     # (2,) where the line meets the centre of the ego's lane
    speed: float
    go_s: float              # s: it steps out when the ego would reach the crossing within this time
    length: float
    width: float
    height: float

    def __post_init__(self):
        d = self.end - self.start
        self.total = float(np.hypot(*d))
        self.direction = d / self.total
        self.heading = float(np.arctan2(d[1], d[0]))
        self.walked = 0.0
        self.v = 0.0     # its real speed over the last step: 0 while it waits

    def state(self) -> tuple[np.ndarray, float]:
        xy = self.start + self.walked * self.direction
        return np.array([xy[0], xy[1], self.heading]), self.v

    def on_its_way(self) -> bool:
        return 0.0 < self.walked < self.total

    def sweep(self) -> np.ndarray:
        """(x, y, heading, length): the stretch it will walk in the next JAYWALK_LOOK_S at its own speed (also
        while it waits for a car to pass), as a box along its walk; `crossing_lead` reads it as a segment."""
        ahead = min(self.speed * JAYWALK_LOOK_S, self.total - self.walked)
        centre = self.start + (self.walked + ahead / 2) * self.direction
        return np.array([centre[0], centre[1], self.heading, self.length + ahead])

    def ego_in_window(self, ego_xy: np.ndarray, ego_heading: float, ego_speed: float) -> bool:
        """The ego (centre pose) heads for the crossing, reaches it within go_s and can still stop before it."""
        forward = np.array([np.cos(ego_heading), np.sin(ego_heading)])
        rel = self.crossing - (ego_xy + vehicle.HALF_LENGTH * forward)
        ahead = float(rel @ forward)
        lateral = abs(float(rel[1] * forward[0] - rel[0] * forward[1]))
        return lateral < KIND_LATERAL and \
            ego_speed ** 2 / (2 * JAYWALK_DECEL) + JAYWALK_MIN_GAP <= ahead <= ego_speed * self.go_s

    def step(self, dt: float, blocked: bool, ego: tuple[np.ndarray, float, float] | None) -> None:
        """`blocked`: a vehicle other than the ego is in its way (traffic.py's rule); `ego`: (centre xy, heading,
        speed), None when there is no ego."""
        waiting = self.walked == 0.0 and (ego is None or not self.ego_in_window(*ego))
        if self.walked >= self.total or waiting or blocked:
            self.v = 0.0
            return
        self.v = self.speed
        self.walked = min(self.total, self.walked + self.speed * dt)


def crossing_lead(path: LanePath, s: float, half_length: float, width: float, agents: AgentState,
                  horizon: float) -> tuple[float, float, int]:
    """Bumper gap, speed along the path (0: it crosses it) and index of the nearest jaywalker on its way whose
    walk (AgentState.crossing) meets the path ahead of the vehicle's front, within `horizon` (inf, 0, -1 if none).

    The walk is a segment, not a box: where it meets the path is exact on curved roads too, and a walk that meets
    the path only beside or behind the vehicle's front (it has passed the crossing) is no reason to stop.
    """
    best = (np.inf, 0.0, -1)
    crossers = agents.crossers()
    if len(crossers) == 0:
        return best
    ss, pts, _ = path.vertices_ahead(s, horizon)
    for j in crossers:
        x, y, heading, length = agents.crossing[j]
        d = np.array([np.cos(heading), np.sin(heading)])
        rel = pts - (np.array([x, y]) - d * length / 2)
        along = np.clip(rel @ d, 0.0, length)
        off = np.hypot(rel[:, 0] - along * d[0], rel[:, 1] - along * d[1])
        hit = np.nonzero((off < width / 2 + agents.width[j] / 2 + 0.15) & (ss > s + half_length))[0]
        if len(hit):
            best = min(best, (float(ss[hit[0]] - s - half_length), 0.0, int(j)))
    return best


def place_jaywalker(town: Town, rng: np.random.Generator, path: LanePath, s_from: float, avoid: list[np.ndarray],
                    track: str) -> Jaywalker | None:
    """A jaywalker crossing `path` (the ego's) JAYWALK_AHEAD beyond `s_from`, on a road lane at least
    LANE_END_CLEARANCE from its ends and OBJECT_CLEARANCE from every point of `avoid`; None where no such point
    exists. It starts on either sidewalk (even odds)."""
    size = draw_size(rng, "pedestrian")
    speed = float(rng.uniform(*JAYWALK_SPEED))
    warning = float(rng.uniform(*JAYWALK_WARNING_S))
    from_right = bool(rng.random() < 0.5)
    u = float(rng.random())
    candidates = []
    for s in path.s[(path.s >= s_from + JAYWALK_AHEAD[0]) & (path.s <= s_from + JAYWALK_AHEAD[1])]:
        i = path.lane_index_at(s)
        lane = town.lanes[path.lanes[i]]
        if lane.is_connector or not path.lane_start[i] + LANE_END_CLEARANCE <= s <= path.lane_end(i) - \
                LANE_END_CLEARANCE:
            continue
        xy = path.pose(float(s))[:2]
        if all(np.hypot(*(xy - p)) > OBJECT_CLEARANCE for p in avoid):
            candidates.append(float(s))
    if not candidates:
        return None
    s = candidates[min(int(u * len(candidates)), len(candidates) - 1)]
    lane = town.lanes[path.lanes[path.lane_index_at(s)]]
    p = path.pose(s)
    left = np.array([-np.sin(p[2]), np.cos(p[2])])
    n = len(town.groups[lane.group].lanes)  # both directions of a road have as many lanes (town.py)
    centre = p[:2] + left * (lane.lane_index + 0.5) * lane.width  # the road's centre line
    reach = n * lane.width + SIDEWALK_GAP + SIDEWALK_WIDTH / 2  # to the middle of either sidewalk
    side = -1.0 if from_right else 1.0
    start, end = centre + side * reach * left, centre - side * reach * left
    # from its start to the near edge of the ego's lane (whose centre is (lane_index + 0.5) lane widths right of
    # the road's centre)
    to_lane = abs(side * reach + (lane.lane_index + 0.5) * lane.width) - lane.width / 2
    return Jaywalker(track, start, end, p[:2].copy(), speed, to_lane / speed + warning, *size)


def road_area(town: Town):
    """The roadblocks less their crosswalks and a CROSSWALK_MARGIN round them (junctions are not roadblocks),
    prepared for point tests."""
    area = unary_union([g.polygon for g in town.groups.values() if not g.is_connector]).difference(
        unary_union([cw.buffer(CROSSWALK_MARGIN) for cw in town.crosswalks.values()]))
    prepare(area)
    return area


def on_road_ahead(area, ego_pose: np.ndarray, records: list[dict]) -> bool:
    """Some pedestrian record is in `area` (road_area) within KIND_AHEAD of the ego's front (rear-axle pose) and
    KIND_LATERAL of its heading line."""
    peds = [r["pose"][:2] for r in records if r["category"] == "pedestrian"]
    if not peds:
        return False
    forward = np.array([np.cos(ego_pose[2]), np.sin(ego_pose[2])])
    rel = np.array(peds) - (ego_pose[:2] + vehicle.FRONT_LENGTH * forward)
    ahead = rel @ forward
    lateral = rel[:, 1] * forward[0] - rel[:, 0] * forward[1]
    near = (ahead > 0.0) & (ahead < KIND_AHEAD) & (np.abs(lateral) < KIND_LATERAL)
    return bool(np.any(near) and np.any(contains_xy(area, *np.array(peds)[near].T)))
