"""The ego expert: the "human" of the synthetic world.

It picks a route over roadblocks (turning at junctions), keeps its lane with a little wobble, holds an IDM
speed (a bit under or over the limit, its own headway), slows for curves, stops for red lights, pedestrians and
queues, changes lanes when the route needs it, when its lane is closed or blocked, and now and then for no
reason. Good but imperfect, like the logged drivers NAVSIM scores as "human".
"""

from __future__ import annotations

import numpy as np

from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.lanepath import LanePath
from navsim_io.synthetic.town import Town
from navsim_io.synthetic.traffic import AgentState, idm_acceleration, lead_on_path, red_light_gap

EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 5.176, 2.297, 1.777  # nuPlan's Chrysler Pacifica
REAR_AXLE_TO_CENTER = 1.461
TURN_WEIGHTS = {"straight": 0.4, "left": 0.28, "right": 0.32}
LANE_CHANGE_S = 4.0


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
        self.speed_factor = float(rng.uniform(0.88, 1.04))
        self.headway = float(rng.uniform(1.3, 1.9))
        self.a_max = float(rng.uniform(1.3, 2.0))
        self.wobble = (float(rng.uniform(0.03, 0.12)), float(rng.uniform(5.0, 11.0)), float(rng.uniform(0, 6.3)))
        self.offset0, self.lc_start, self.lc_side = 0.0, -1e9, 0
        self.last_lead: tuple[float, float, int] = (np.inf, 0.0, -1)
        self.last_stop_gap = np.inf

    # ----------------------------------------------------------------------------------------------- geometry
    def lateral(self, t: float) -> float:
        tau = (t - self.lc_start) / LANE_CHANGE_S
        lc = self.offset0 * 0.5 * (1.0 + np.cos(np.pi * tau)) if 0.0 <= tau < 1.0 else 0.0
        amp, period, phase = self.wobble
        return lc + amp * np.sin(2 * np.pi * t / period + phase)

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
        """No agent next to the ego on the target lane, from 12 m behind to 18 m ahead (or more if fast)."""
        lane = self.town.lanes[lane_fid]
        if len(agents.ids) == 0:
            return True
        ego_xy = self.path.pose(self.s)[:2]
        near = np.linalg.norm(agents.xy - ego_xy, axis=1) < 45.0
        if not np.any(near):
            return True
        s_ego, _ = pl.project(lane.centerline, lane.s, ego_xy[None])
        s_ag, lat = pl.project(lane.centerline, lane.s, agents.xy[near])
        ahead = s_ag - s_ego[0]
        behind_room = 12.0 + self.v * 1.0
        ahead_room = 10.0 + self.v * 1.0
        conflict = (np.abs(lat) < lane.width / 2 + 0.9) & (ahead > -behind_room) & (ahead < ahead_room)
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
            blocked = j >= 0 and gap < 35.0 and (agents.static[j] or v_lead < 2.5) and not \
                np.isfinite(self.last_stop_gap)
            want_random = to_end > 60.0 and self.rng.random() < 0.02 * dt
            if blocked or want_random:
                options = [n for n in sides if n in good or to_end > 90.0]
                if options:
                    target = options[int(self.rng.integers(len(options)))]
        if target is not None and self._gap_free(target, agents):
            self._change_to(target, t)

    # ----------------------------------------------------------------------------------------------- control
    def step(self, dt: float, t: float, agents: AgentState) -> None:
        self._extend_route()
        self._maybe_change_lane(t, dt, agents)
        lane = self.town.lanes[self.current_lane()]
        v0 = self.path.curve_speed(self.s, self.speed_factor * lane.speed_limit, 1.8, 1.6)
        horizon = max(35.0, self.v * 4.5 + 15.0)
        half = EGO_LENGTH / 2
        centre = self.s + REAR_AXLE_TO_CENTER
        gap, v_lead, j = lead_on_path(self.path, centre, half, EGO_WIDTH, agents, -1, horizon)
        self.last_lead = (gap, v_lead, j)
        acc = idm_acceleration(self.v, v0, gap, v_lead, self.a_max, 2.2, self.headway, 3.0)
        stop = red_light_gap(self.path, self.town, centre + half, self.v, t, horizon, agents.approaching)
        self.last_stop_gap = stop
        if np.isfinite(stop):
            acc = min(acc, idm_acceleration(self.v, v0, stop + 1.0, 0.0, self.a_max, 2.2, self.headway, 1.0))
        end_gap = self.path.length - (centre + half)
        if end_gap < horizon:
            acc = min(acc, idm_acceleration(self.v, v0, end_gap, 0.0, self.a_max, 2.2, self.headway, 1.0))
        acc = float(np.clip(acc, -7.0, self.a_max))
        self.v = max(0.0, self.v + acc * dt)
        self.s += self.v * dt
