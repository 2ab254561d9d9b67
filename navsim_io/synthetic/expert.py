"""The ego expert: the "human" of the synthetic world.

It picks a route over roadblocks (turning at junctions), keeps its lane with a little wobble, holds an IDM
speed (a bit under or over the limit, its own headway), slows for curves, stops for red lights, pedestrians and
queues, changes lanes when the route needs it, when its lane is closed or blocked, and now and then for no
reason. Good but imperfect, like the logged drivers NAVSIM scores as "human".

Two things keep its logs scoreable the way real logs are (docs/synthetic_world.md):
- tight turns are driven at a lateral acceleration the scorer's LQR tracker can follow from its zero-steering
  start (TURN_LAT_ACC; open-road curves keep the livelier CURVE_LAT_ACC);
- it keeps its straight-ahead projection clear (what the TTC metric checks): approaching or turning past queued
  or oncoming cars it slows until TTC_HORIZON_S at its current speed and heading stays clear of every box but its
  lead's; inside a junction never below JUNCTION_MIN_SPEED, so it clears the junction before crossing traffic
  gets green instead of crawling through it.
It anticipates lateral moves: a vehicle changing lanes into its path is its IDM leader from the move's start, at
the place in the target lane it is moving onto, and behind it the expert eases off (the ACC model's tempered IDM)
rather than brake hard for a close leader, as a driver who sees a car drift towards its lane does; a jaywalker on
its way across the road is its leader wherever it will walk in the next few seconds (jaywalker.py), so it brakes
for someone stepping off the kerb towards its lane and waits until they have crossed.
Its imperfections, drawn per log: a late braker (LATE_BRAKER_PROB) brakes later and harder for red lights and
stopped cars; a lane-offset driver (LANE_OFFSET_PROB) keeps a constant offset of up to LANE_OFFSET_MAX from the
centre; every driver wobbles a few centimetres and picks its own speed factor and headway.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from navsim_io import vehicle
from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.idm import acc_model_acceleration, idm_acceleration
from navsim_io.synthetic.jaywalker import crossing_lead
from navsim_io.synthetic.lane_change import changing_lanes, lane_occupants, smooth_offset
from navsim_io.synthetic.lanepath import LanePath
from navsim_io.synthetic.town import Town
from navsim_io.synthetic.traffic import AgentState, lead_on_path, red_light_gap

EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = vehicle.LENGTH, vehicle.WIDTH, vehicle.HEIGHT  # nuPlan's Chrysler Pacifica
REAR_AXLE_TO_CENTER = vehicle.REAR_AXLE_TO_CENTER
TURN_WEIGHTS = {"straight": 0.4, "left": 0.28, "right": 0.32}
LANE_CHANGE_S = 4.0
FRONT_LENGTH = vehicle.FRONT_LENGTH  # rear axle -> front bumper
CURVE_LAT_ACC = 2.0        # m/s^2 on open-road curves
TURN_LAT_ACC = 1.4         # m/s^2 on junction connectors (tight turns)
APPROACH_DECEL = 2.5       # m/s^2 it brakes at for a curve or turn ahead (later and firmer than a gentle 1.6: less
                           # time crawling towards the many junctions of a small town, the same speed in the turn)
TTC_HORIZON_S = 1.2        # the straight-ahead projection kept clear (NAVSIM's TTC looks 1 s ahead)
TTC_MARGIN = 0.35          # m added around every box (laterally) and before it
TTC_STANDOFF = 1.5         # m the projection stops short of a box (the ego never creeps up to one)
JUNCTION_MIN_SPEED = 3.0   # m/s the projection rule never slows it below inside a junction (IDM still may)
LATE_BRAKER_PROB = 0.15    # share of logs whose driver brakes late (IDM comfortable decel 3.4 instead of 2.2)
LANE_OFFSET_PROB = 0.3     # share of logs whose driver keeps off the lane centre ...
LANE_OFFSET_MAX = 0.3      # ... by up to this much (m), constant over the log


def plan_route(town: Town, start_lane: int, rng: np.random.Generator, length: float) -> list[int]:
    """Roadblock / roadblock-connector ids from the start lane's roadblock on, at least `length` metres long."""
    group = town.lanes[start_lane].group
    route = [group]
    total = 0.0
    while total < length:
        options = sorted(g.fid for g in town.groups.values() if g.is_connector and g.from_group == route[-1])
        turns = [town.lanes[town.groups[g].lanes[0]].turn for g in options]
        weights = np.array([TURN_WEIGHTS[t] for t in turns])
        pick = options[int(rng.choice(len(options), p=weights / weights.sum()))]
        conn = town.groups[pick]
        route += [pick, conn.to_group]
        total += town.lanes[conn.lanes[0]].length + town.lanes[town.groups[conn.to_group].lanes[0]].length
    return route


def plan_lanes(town: Town, lane: int, route: list[int]) -> list[int]:
    """Lanes that follow `route` from `lane` without changing lanes; stops where a lane change is needed."""
    lanes = [lane]
    idx = route.index(town.lanes[lane].group)
    for g in route[idx + 1:]:
        group = town.groups[g]
        nxt = [f for f in group.lanes if f in town.lanes[lanes[-1]].successors] if group.is_connector else \
            [f for f in town.lanes[lanes[-1]].successors if f in group.lanes]
        if not nxt:
            break
        lanes.append(nxt[0])
    return lanes


class Expert:
    def __init__(self, town: Town, rng: np.random.Generator, start_lane: int, start_s: float, route: list[int],
                 v_init: float):
        self.town, self.rng, self.route = town, rng, route
        self.path = LanePath(town, plan_lanes(town, start_lane, route))
        self.s = start_s
        self.v = v_init
        self.speed_factor = float(rng.uniform(0.97, 1.08))
        self.headway = float(rng.uniform(1.3, 1.9))
        self.a_max = float(rng.uniform(1.3, 2.0))
        self.wobble = (float(rng.uniform(0.03, 0.12)), float(rng.uniform(5.0, 11.0)), float(rng.uniform(0, 6.3)))
        traits = np.random.default_rng(rng.integers(2 ** 32))  # the driver's imperfections (one draw of `rng`)
        self.late_braker = bool(traits.random() < LATE_BRAKER_PROB)
        self.comfort_decel = 3.4 if self.late_braker else 2.2
        self.lane_offset = float(traits.uniform(-LANE_OFFSET_MAX, LANE_OFFSET_MAX)) \
            if traits.random() < LANE_OFFSET_PROB else 0.0
        self.offset0, self.lc_start, self.lc_side = 0.0, -1e9, 0
        self.last_lead: tuple[float, float, int] = (np.inf, 0.0, -1)
        self.last_stop_gap = np.inf

    # ----------------------------------------------------------------------------------------------- geometry
    def lateral(self, t: float) -> float:
        lc, _ = smooth_offset(self.offset0, (t - self.lc_start) / LANE_CHANGE_S)
        amp, period, phase = self.wobble
        return lc + self.lane_offset + amp * np.sin(2 * np.pi * t / period + phase)

    def pose(self, t: float) -> np.ndarray:
        """Global rear-axle pose (x, y, heading), including the lane-change offset and wobble."""
        p = self.path.pose(self.s)
        d = self.lateral(t)
        dd = (self.lateral(t + 0.05) - self.lateral(t - 0.05)) / 0.1
        p[:2] += d * np.array([-np.sin(p[2]), np.cos(p[2])])
        p[2] += np.arctan2(dd, max(self.v, 0.5))
        return p

    def current_lane(self) -> int:
        return self.path.lanes[self.path.lane_index_at(self.s)]

    def in_lane_change(self, t: float) -> bool:
        return 0.0 <= t - self.lc_start < LANE_CHANGE_S

    # ----------------------------------------------------------------------------------------------- decisions
    def _extend_route(self) -> None:
        while self.path.length - self.s < 150.0:
            last = self.path.lanes[-1]
            if self.town.lanes[last].group == self.route[-1]:
                self.route += plan_route(self.town, last, self.rng, 200.0)[1:]
            more = plan_lanes(self.town, last, self.route)
            if len(more) == 1:
                return  # needs a lane change first
            for fid in more[1:]:
                self.path.append(fid)

    def _gap_free(self, lane_fid: int, agents: AgentState) -> bool:
        """No agent on (or moving into) the target lane next to the ego, from 12 m behind to 10 m ahead (more if
        fast)."""
        lane = self.town.lanes[lane_fid]
        if len(agents.ids) == 0:
            return True
        ego_xy = self.path.pose(self.s)[:2]
        near = np.linalg.norm(agents.xy - ego_xy, axis=1) < 45.0
        if not np.any(near):
            return True
        ahead, occupying = lane_occupants(lane, ego_xy, agents.xy[near], agents.heading[near], agents.speed[near],
                                          changing_lanes(agents)[near])
        behind_room = 12.0 + self.v * 1.0
        ahead_room = 10.0 + self.v * 1.0
        conflict = occupying & (ahead > -behind_room) & (ahead < ahead_room)
        return not bool(np.any(conflict))

    def _change_to(self, target: int, t: float) -> None:
        ego_xy = self.pose(t)[:2]
        lane = self.town.lanes[target]
        s_new, lat = pl.project(lane.centerline, lane.s, ego_xy[None])
        self.offset0 = float(lat[0])
        self.lc_start = t
        self.path = LanePath(self.town, plan_lanes(self.town, target, self.route))
        self.s = float(s_new[0])

    def _route_lanes(self, group_fid: int) -> list[int]:
        """Lanes of a roadblock from which the route's next connector can be taken."""
        idx = self.route.index(group_fid)
        if idx + 1 >= len(self.route):
            return list(self.town.groups[group_fid].lanes)
        nxt = set(self.town.groups[self.route[idx + 1]].lanes)
        return [f for f in self.town.groups[group_fid].lanes if nxt & set(self.town.lanes[f].successors)]

    def _maybe_change_lane(self, t: float, dt: float, agents: AgentState) -> None:
        lane = self.town.lanes[self.current_lane()]
        if lane.is_connector or self.in_lane_change(t) or t - self.lc_start < LANE_CHANGE_S + 2.0:
            return
        idx = self.path.lane_index_at(self.s)
        to_end = self.path.lane_end(idx) - self.s
        if to_end < 12.0:
            return
        good = self._route_lanes(lane.group)
        sides = [n for n in (lane.left, lane.right) if n is not None]
        target = None
        if lane.fid not in good:
            # the route turns from another lane: move towards it
            order = self.town.groups[lane.group].lanes
            want = min(good, key=lambda f: abs(order.index(f) - order.index(lane.fid)))
            target = lane.left if order.index(want) < order.index(lane.fid) else lane.right
            if to_end > 140.0:
                target = None
        else:
            gap, v_lead, j = self.last_lead
            # (a jaywalker in the way is waited for, not driven round)
            blocked = j >= 0 and gap < 35.0 and (agents.static[j] or v_lead < 2.5) and not \
                np.isfinite(self.last_stop_gap) and j not in agents.crossers()
            want_random = to_end > 60.0 and self.rng.random() < 0.02 * dt
            if blocked or want_random:
                options = [n for n in sides if n in good or to_end > 90.0]
                if options:
                    target = options[int(self.rng.integers(len(options)))]
        if target is not None and self._gap_free(target, agents):
            self._change_to(target, t)

    def _turn_speed(self, v_max: float, horizon: float = 45.0, decel: float = APPROACH_DECEL) -> float:
        """Highest speed that reaches every junction connector within `horizon` at TURN_LAT_ACC for its sharpest
        curvature, held through the whole connector (a driver who stays slow until the turn is done)."""
        v = v_max
        first = self.path.lane_index_at(self.s)
        for i in range(first, len(self.path.lanes)):
            start, end = self.path.lane_start[i], self.path.lane_end(i)
            if start - self.s > horizon:
                break
            if not self.town.lanes[self.path.lanes[i]].is_connector:
                continue
            mask = (self.path.s >= max(start, self.s)) & (self.path.s <= end)
            if not np.any(mask):
                continue
            kappa = max(float(np.max(self.path.kappa[mask])), 1e-4)
            v_turn = np.sqrt(TURN_LAT_ACC / kappa)
            v = min(v, float(np.sqrt(v_turn ** 2 + 2 * decel * max(0.0, start - self.s))))
        return v

    def _lead(self, centre: float, half: float, corridor: float, agents: AgentState,
              horizon: float) -> tuple[float, float, int]:
        """The IDM leader (gap, speed, index): the nearest box in the corridor ahead, or a vehicle changing lanes
        into it, placed where it is moving onto (its target lane's centre, at its arc length): the expert opens the
        gap from the moment a cut-in starts, as a driver who sees a car drift towards its lane does, instead of
        braking once the car's footprint reaches its corridor (and, behind such a car, it eases off rather than
        brake as hard as IDM would for a close leader: acc_model_acceleration)."""
        lead = lead_on_path(self.path, centre, half, corridor, agents, -1, horizon)
        if agents.lane_target is not None:
            moving_onto = replace(agents, xy=agents.lane_target[:, :2], heading=agents.lane_target[:, 2])
            lead = min(lead, lead_on_path(self.path, centre, half, corridor, moving_onto, -1, horizon))
        if agents.crossing is not None:  # a jaywalker: where its walk meets the path (jaywalker.py)
            lead = min(lead, crossing_lead(self.path, centre, half, corridor, agents, horizon))
        return lead

    def _clear_projection_acc(self, t: float, agents: AgentState, lead: int) -> float:
        """Acceleration that keeps TTC_HORIZON_S of straight-ahead driving at the current speed, plus TTC_STANDOFF,
        clear of every box but the lead's (IDM follows that one; +inf when nothing is in the way)."""
        if len(agents.ids) == 0 or self.v < 0.5:
            return np.inf
        p = self.pose(t)
        c, sn = np.cos(p[2]), np.sin(p[2])
        rel = agents.xy - p[:2]
        reach = FRONT_LENGTH + self.v * TTC_HORIZON_S + 8.0
        near = np.einsum("ij,ij->i", rel, rel) < reach * reach
        if not np.any(near):
            return np.inf
        rel = rel[near]
        along = rel[:, 0] * c + rel[:, 1] * sn
        lat = -rel[:, 0] * sn + rel[:, 1] * c
        dh = agents.heading[near] - p[2]
        cd, sd = np.abs(np.cos(dh)), np.abs(np.sin(dh))
        half_lat = 0.5 * (sd * agents.length[near] + cd * agents.width[near])
        half_along = 0.5 * (cd * agents.length[near] + sd * agents.width[near])
        gap = along - half_along - FRONT_LENGTH - TTC_MARGIN
        hit = (np.abs(lat) < EGO_WIDTH / 2 + half_lat + TTC_MARGIN) & (along > 0.0) & (gap < reach)
        if 0 <= lead < len(near) and near[lead]:
            hit[int(np.sum(near[:lead]))] = False
        if not np.any(hit):
            return np.inf
        v_allowed = max(0.0, float(np.min(gap[hit])) - TTC_STANDOFF) / TTC_HORIZON_S
        if self.town.lanes[self.current_lane()].is_connector:
            v_allowed = max(v_allowed, JUNCTION_MIN_SPEED)  # inside a junction: clear it, never crawl
        return max((v_allowed - self.v) / 0.75, -4.5) if v_allowed < self.v else np.inf

    # ----------------------------------------------------------------------------------------------- control
    def step(self, dt: float, t: float, agents: AgentState) -> None:
        self._extend_route()
        self._maybe_change_lane(t, dt, agents)
        lane = self.town.lanes[self.current_lane()]
        v_max = self.speed_factor * lane.speed_limit
        v0 = min(self.path.curve_speed(self.s, v_max, CURVE_LAT_ACC, APPROACH_DECEL), self._turn_speed(v_max))
        horizon = max(35.0, self.v * 4.5 + 15.0)
        half = EGO_LENGTH / 2
        centre = self.s + REAR_AXLE_TO_CENTER
        b = self.comfort_decel
        # the corridor covers the ego's offset from the centreline too (lane offset + wobble), never narrower
        corridor = EGO_WIDTH + 2.0 * (abs(self.lane_offset) + self.wobble[0])
        gap, v_lead, j = self._lead(centre, half, corridor, agents, horizon)
        self.last_lead = (gap, v_lead, j)
        acc = idm_acceleration(self.v, v0, gap, v_lead, self.a_max, b, self.headway, 3.0)
        if agents.lane_target is not None and j >= 0 and np.any(agents.lane_target[j, :2] != agents.xy[j]):
            acc = acc_model_acceleration(acc, self.v, gap, v_lead, b)  # it is changing lanes: ease off
        stop = red_light_gap(self.path, self.town, centre + half, self.v, t, horizon, agents.approaching)
        self.last_stop_gap = stop
        if np.isfinite(stop):
            acc = min(acc, idm_acceleration(self.v, v0, stop + 1.0, 0.0, self.a_max, b, self.headway, 1.0))
        end_gap = self.path.length - (centre + half)
        if end_gap < horizon:
            acc = min(acc, idm_acceleration(self.v, v0, end_gap, 0.0, self.a_max, b, self.headway, 1.0))
        acc = min(acc, self._clear_projection_acc(t, agents, j))
        acc = float(np.clip(acc, -7.0, self.a_max))
        self.v = max(0.0, self.v + acc * dt)
        self.s += self.v * dt
