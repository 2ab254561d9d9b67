"""Traffic of the synthetic world: IDM vehicles and bicycles on the lane graph, pedestrians, parked cars, objects.

This is what makes planning hard in NAVSIM's ways: leads that brake hard, queues behind red lights and stalled
cars, cyclists to follow, pedestrians walking and crossing (at crosswalks and mid-block), cones and barriers
closing a lane. Vehicles react to whatever occupies their path ahead (any agent, of any kind) and to red lights;
pedestrians do not react, so vehicles must. Jaywalkers (jaywalker.py) are stepped and recorded here too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from navsim_io.synthetic import lane_change as lc
from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.idm import idm_acceleration
from navsim_io.synthetic.lanepath import LanePath
from navsim_io.synthetic.town import STOP_LINE_FROM_END, Town

# nuPlan categories (docs/data_format.md, 'Box annotations') with (length, width, height) ranges.
SIZES = {
    "vehicle": ((4.2, 5.2), (1.8, 2.1), (1.45, 1.9)),
    "bicycle": ((1.7, 1.9), (0.55, 0.7), (1.6, 1.8)),
    "pedestrian": ((0.5, 0.8), (0.5, 0.75), (1.55, 1.9)),
    "traffic_cone": ((0.35, 0.45), (0.35, 0.45), (0.6, 0.8)),
    "barrier": ((1.8, 2.2), (0.4, 0.5), (0.9, 1.1)),
    "czone_sign": ((0.5, 0.7), (0.2, 0.3), (1.2, 1.5)),
    "generic_object": ((0.5, 1.2), (0.5, 1.0), (0.6, 1.2)),
}
STATIC_KINDS = ("traffic_cone", "barrier", "czone_sign", "generic_object")
PED_LOOK_S = 2.0  # s: a pedestrian does not step where a car will be within this time


def draw_size(rng: np.random.Generator, category: str) -> tuple[float, float, float]:
    (l0, l1), (w0, w1), (h0, h1) = SIZES[category]
    return float(rng.uniform(l0, l1)), float(rng.uniform(w0, w1)), float(rng.uniform(h0, h1))


@dataclass
class AgentState:
    """Everything another road user needs to know about an agent at one instant (global frame)."""

    xy: np.ndarray        # (M, 2)
    heading: np.ndarray   # (M,)
    speed: np.ndarray     # (M,)
    length: np.ndarray
    width: np.ndarray
    ids: list[str]
    static: np.ndarray    # (M,) bool: parked / stalled / objects, never going to move
    approaching: frozenset = frozenset()  # (node, arm) with through / right-turn traffic entering the junction
    # (M, 3) pose each vehicle changing lanes is moving onto (its target lane's centre at its arc length), every
    # other agent's own pose; None while nobody changes lanes (what the expert anticipates, expert.py)
    lane_target: np.ndarray | None = None
    # (M, 4) (x, y, heading, length) of one box over where each jaywalker on its way across the road will walk
    # (jaywalker.py), every other agent's own box; None while no jaywalker is on its way
    crossing: np.ndarray | None = None

    def crossers(self) -> np.ndarray:
        """Indices of the jaywalkers on their way across the road (their `crossing` row is their walk)."""
        if self.crossing is None:
            return np.zeros(0, dtype=int)
        return np.nonzero(self.crossing[:, 3] != self.length)[0]


def lead_on_path(path: LanePath, s: float, half_length: float, width: float, agents: AgentState, exclude: int,
                 horizon: float) -> tuple[float, float, int]:
    """Bumper gap, along-path speed and index of the nearest agent occupying the path ahead (inf, 0, -1 if none).

    An agent counts when its footprint reaches into the vehicle's corridor and its centre is ahead of the
    vehicle's centre; the second rule breaks the symmetry when two lanes merge, so one of the two yields.
    """
    if len(agents.ids) == 0:
        return np.inf, 0.0, -1
    here = path.pose(s)
    d = agents.xy - here[:2]
    near = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] < (horizon + 8.0) ** 2
    if 0 <= exclude < len(near):
        near[exclude] = False
    idx = np.nonzero(near)[0]
    if len(idx) == 0:
        return np.inf, 0.0, -1
    ss, pts, hs = path.vertices_ahead(s, horizon)
    d2 = np.sum((pts[:, None, :] - agents.xy[idx][None]) ** 2, axis=2)
    k = np.argmin(d2, axis=0)
    lateral = np.sqrt(d2[k, np.arange(len(idx))])
    dh = agents.heading[idx] - hs[k]
    c, sn = np.abs(np.cos(dh)), np.abs(np.sin(dh))
    half_w = 0.5 * (sn * agents.length[idx] + c * agents.width[idx])
    half_l = 0.5 * (c * agents.length[idx] + sn * agents.width[idx])
    blocking = (lateral < width / 2 + half_w + 0.15) & (ss[k] > s + 0.1)
    if not np.any(blocking):
        return np.inf, 0.0, -1
    gaps = np.where(blocking, ss[k] - s - half_length - half_l, np.inf)
    j = int(np.argmin(gaps))
    return float(gaps[j]), float(agents.speed[idx[j]] * np.cos(dh[j])), int(idx[j])


def red_light_gap(path: LanePath, town: Town, s_front: float, v: float, t: float, horizon: float,
                  approaching: frozenset = frozenset(), decel: float = 3.5) -> float:
    """Distance from the front bumper to the stop line of the next signalled connector if it says stop, else inf.

    Yellow means stop only when the vehicle can still stop comfortably; a permissive left turn waits while
    oncoming traffic enters the junction; once past the stop line a vehicle clears the junction.
    """
    first = path.lane_index_at(s_front)
    for i in range(first, len(path.lanes)):
        start = path.lane_start[i]
        if start - s_front > horizon:
            break
        lane = town.lanes[path.lanes[i]]
        if not lane.is_connector:
            continue
        state = town.light_state(lane.fid, t)
        if state is None:
            continue
        gap = start - STOP_LINE_FROM_END[1] - s_front
        if gap < -0.5:
            return np.inf  # already committed to this junction
        if state == "red" or (state == "yellow" and gap > v * v / (2 * decel)):
            return max(gap, 0.0)
        if lane.turn == "left":
            opposite = town.signals[lane.node].opposite(lane.arm)
            if opposite is not None and (lane.node, opposite) in approaching:
                return max(gap, 0.0)
        return np.inf
    return np.inf


@dataclass
class Vehicle:
    """A car or bicycle that follows a random walk over the lane graph with IDM speed control."""

    track: str
    category: str
    path: LanePath
    s: float
    v: float
    v0: float
    length: float
    width: float
    height: float
    lateral: float = 0.0
    a_max: float = 1.6
    b: float = 2.5
    headway: float = 1.4
    stalled: bool = False
    brake_at: float | None = None
    brake_hold: float = 2.0
    brake_decel: float = 6.0
    brake_speed: float = 0.0
    hold_until: float | None = None
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    mobil: bool = False                        # changes lanes when it pays (lane_change.py)
    cutter: bool = False                       # changes into the ego's lane in front of it (lane_change.py)
    lane_change: lc.LaneChange | None = None   # the move under way onto the path's centreline
    next_check: float = 0.0                    # when it next reconsiders its lane

    def pose(self, settled: bool = False) -> np.ndarray:
        """Global centre pose (x, y, heading); `settled`: where it will be once its lane change is done (the
        change's offset left out), at its current arc length."""
        p = self.path.pose(self.s)
        lateral, h = self.lateral, p[2]
        if self.lane_change is not None and not settled:
            offset, slope = self.lane_change.offset(self.s)
            lateral += offset
            p[2] += np.arctan(slope)
        if lateral:
            p[:2] += lateral * np.array([-np.sin(h), np.cos(h)])
        return p

    def desired_speed(self) -> float:
        """IDM desired speed now: its factor of the lane's limit (bicycles: their own speed), slowed for curves."""
        lane_limit = self.path.town.lanes[self.path.lanes[self.path.lane_index_at(self.s)]].speed_limit
        return self.path.curve_speed(self.s, self.v0 * lane_limit if self.category == "vehicle" else self.v0,
                                     3.0, 2.0)

    def change_to(self, target: int, xy: np.ndarray) -> None:
        """Start a lane change: the path becomes `target` (then a random walk), the offset decays over 3-4 s."""
        lane = self.path.town.lanes[target]
        s_new, lat = pl.project(lane.centerline, lane.s, xy[None])
        self.path = LanePath(self.path.town, [target])
        self.s = float(s_new[0])
        self.extend()
        distance = max(self.v, lc.MIN_SPEED) * float(self.rng.uniform(*lc.DURATION_S))
        self.lane_change = lc.LaneChange(float(lat[0]), self.s, distance)

    def extend(self) -> None:
        while self.path.length - self.s < 120.0:
            succ = self.path.town.lanes[self.path.lanes[-1]].successors
            self.path.append(succ[int(self.rng.integers(len(succ)))])

    def step(self, dt: float, t: float, agents: AgentState, index: int) -> None:
        if self.stalled:
            self.v = 0.0
            return
        self.extend()
        if self.brake_at is not None and t >= self.brake_at:
            # a hard-braking event: brake to brake_speed, hold it, then drive on
            if self.hold_until is None:
                self.v = max(self.brake_speed, self.v - self.brake_decel * dt)
                if self.v <= self.brake_speed + 1e-9:
                    self.hold_until = t + self.brake_hold
                self.s += self.v * dt
                return
            if t < self.hold_until:
                self.s += self.v * dt
                return
        horizon = max(30.0, self.v * 4.0 + 15.0)
        v0 = self.desired_speed()
        gap, v_lead, _ = lead_on_path(self.path, self.s, self.length / 2, self.width, agents, index, horizon)
        acc = idm_acceleration(self.v, v0, gap, v_lead, self.a_max, self.b, self.headway)
        if self.lane_change is not None and self.lane_change.done(self.s):
            self.lane_change = None
        if self.category == "vehicle" and (self.mobil or self.cutter) and self.lane_change is None and \
                t >= self.next_check:
            self.next_check = t + lc.CHECK_EVERY_S
            target = lc.choose_lane(self, agents, index, acc, agents.ids.index("ego") if "ego" in agents.ids
                                    else -1)
            if target is not None:
                self.change_to(target, self.pose()[:2])
                self.cutter = False
                self.next_check = t + lc.SETTLE_S
        stop = red_light_gap(self.path, self.path.town, self.s + self.length / 2, self.v, t, horizon,
                             agents.approaching)
        if np.isfinite(stop):
            acc = min(acc, idm_acceleration(self.v, v0, stop + 1.5, 0.0, self.a_max, self.b, self.headway, 1.5))
        acc = max(acc, -8.0)
        self.v = max(0.0, self.v + acc * dt)
        self.s += self.v * dt


@dataclass
class Pedestrian:
    """Walks along a polyline at constant speed, waits at the ends, then walks back (cross, wait, return).

    Its own clock only runs while the way ahead is free, so a pedestrian waits for a car stopped across its path
    and does not step in front of a car that would reach its next step within PED_LOOK_S (it lets it pass).
    """

    track: str
    line: np.ndarray
    speed: float
    start: float
    wait: float
    length: float
    width: float
    height: float

    def __post_init__(self):
        self.s_line = pl.cumulative_length(self.line)
        self.clock = -self.start

    def state(self) -> tuple[np.ndarray, float]:
        """Pose (x, y, heading) and speed now (piecewise in its clock: wait, walk there, wait, walk back, ...)."""
        total = self.s_line[-1]
        walk = total / self.speed
        period = 2 * (walk + self.wait)
        tau = self.clock % period
        forward = True
        if tau < self.wait:
            s, v = 0.0, 0.0
        elif tau < self.wait + walk:
            s, v = (tau - self.wait) * self.speed, self.speed
        elif tau < 2 * self.wait + walk:
            s, v, forward = total, 0.0, False
        else:
            s, v, forward = total - (tau - 2 * self.wait - walk) * self.speed, self.speed, False
        i = min(int(np.searchsorted(self.s_line, s, side="right")) - 1, len(self.line) - 2)
        i = max(i, 0)
        seg = self.line[i + 1] - self.line[i]
        a = (s - self.s_line[i]) / max(self.s_line[i + 1] - self.s_line[i], 1e-9)
        xy = self.line[i] + min(max(a, 0.0), 1.0) * seg
        heading = float(np.arctan2(seg[1], seg[0])) + (0.0 if forward else np.pi)
        return np.array([xy[0], xy[1], heading]), v


@dataclass
class StaticObject:
    """Parked car, stalled-free static object (cone, barrier, sign, generic object)."""

    track: str
    category: str
    pose: np.ndarray
    length: float
    width: float
    height: float


@dataclass
class Traffic:
    vehicles: list[Vehicle]
    pedestrians: list[Pedestrian]
    statics: list[StaticObject]
    jaywalkers: list = field(default_factory=list)  # jaywalker.Jaywalker (that module builds on this one)

    def snapshot(self, t: float, extra_movers=()) -> tuple[list[dict], AgentState]:
        """Box records of every agent at time t and the AgentState vehicles react to."""
        records = []
        for veh in self.vehicles:
            p = veh.pose()
            records.append(dict(track=veh.track, category=veh.category, pose=p, speed=veh.v, size=(
                veh.length, veh.width, veh.height), static=veh.stalled))
        for ped in self.pedestrians:
            p, v = ped.state()
            records.append(dict(track=ped.track, category="pedestrian", pose=p, speed=v,
                                size=(ped.length, ped.width, ped.height), static=False))
        for jw in self.jaywalkers:
            p, v = jw.state()
            records.append(dict(track=jw.track, category="pedestrian", pose=p, speed=v,
                                size=(jw.length, jw.width, jw.height), static=False))
        if getattr(self, "_static_records", None) is None:
            self._static_records = [dict(track=o.track, category=o.category, pose=o.pose, speed=0.0,
                                         size=(o.length, o.width, o.height), static=True) for o in self.statics]
        records.extend(self._static_records)
        movers = [(v.path, v.s + v.length / 2, v.v) for v in self.vehicles if not v.stalled] + list(extra_movers)
        state = agent_state(records, junction_demand(self.vehicles[0].path.town, movers) if self.vehicles else
                            frozenset())
        if any(v.lane_change is not None for v in self.vehicles):
            state.lane_target = np.column_stack([state.xy, state.heading])
            for i, veh in enumerate(self.vehicles):  # the vehicles are the first records
                if veh.lane_change is not None:
                    state.lane_target[i] = veh.pose(settled=True)
        if any(jw.on_its_way() for jw in self.jaywalkers):
            state.crossing = np.column_stack([state.xy, state.heading, state.length])
            first = len(self.vehicles) + len(self.pedestrians)
            for k, jw in enumerate(self.jaywalkers):
                if jw.on_its_way():
                    state.crossing[first + k] = jw.sweep()
        return records, state

    def step(self, dt: float, t: float, agents: AgentState, focus: np.ndarray, radius: float = 170.0) -> None:
        """Advance the vehicles; those farther than `radius` from `focus` (the ego) wait, which nobody sees."""
        for i, veh in enumerate(self.vehicles):
            if np.sum((agents.xy[i] - focus) ** 2) < radius * radius:
                veh.step(dt, t, agents, i)
        first = len(self.vehicles)
        look = np.full(len(agents.ids), PED_LOOK_S)
        n = len(self.pedestrians)
        if n:
            blocked = _way_blocked(agents, first, n, look)
            walking = agents.speed[first: first + n] > 0
            for ped, stop in zip(self.pedestrians, blocked & walking):
                if not stop:
                    ped.clock += dt
        if self.jaywalkers:
            e = agents.ids.index("ego") if "ego" in agents.ids else -1
            if e >= 0:
                look[e] = 0.0  # a jaywalker does not let the ego pass, but does not walk into it either
            blocked = _way_blocked(agents, first + n, len(self.jaywalkers), look)
            ego = (agents.xy[e], float(agents.heading[e]), float(agents.speed[e])) if e >= 0 else None
            for jw, stop in zip(self.jaywalkers, blocked):
                jw.step(dt, bool(stop), ego)


def _way_blocked(agents: AgentState, first: int, n: int, look: np.ndarray) -> np.ndarray:
    """(n,) whether the walkers at agents[first: first + n] would step (1.2 m ahead) into a car's box or where
    a moving car will be within its `look` (M,) seconds."""
    cars = agents.length >= 1.5
    xy = agents.xy[first: first + n]
    h = agents.heading[first: first + n]
    ahead = xy + 1.2 * np.stack([np.cos(h), np.sin(h)], axis=1)
    rel = ahead[:, None, :] - agents.xy[None, cars]
    ch, sh = np.cos(agents.heading[cars]), np.sin(agents.heading[cars])
    along = rel[..., 0] * ch + rel[..., 1] * sh
    across = -rel[..., 0] * sh + rel[..., 1] * ch
    half = 0.5 * agents.length[None, cars] + 0.8
    # the car's box and, for a moving car, where it will be in the next `look` seconds
    reach = half + agents.speed[None, cars] * look[None, cars]
    return np.any((along > -half) & (along < reach) & (np.abs(across) < 0.5 * agents.width[None, cars] + 0.8),
                  axis=1)


def junction_demand(town: Town, movers: list[tuple[LanePath, float, float]]) -> frozenset:
    """(node, arm) pairs whose through / right-turn traffic is in or about to enter a signalled junction.

    `movers` are (path, arc length of the front, speed); permissive left turns yield to these.
    """
    out = set()
    for path, s, v in movers:
        i = path.lane_index_at(s)
        lane = town.lanes[path.lanes[i]]
        if not lane.is_connector and i + 1 < len(path.lanes) and path.lane_end(i) - s < 35.0 and v > 1.5:
            lane = town.lanes[path.lanes[i + 1]]
        if lane.is_connector and lane.turn != "left" and lane.node in town.signals:
            out.add((lane.node, lane.arm))
    return frozenset(out)


def agent_state(records: list[dict], approaching: frozenset = frozenset()) -> AgentState:
    if not records:
        z = np.zeros(0)
        return AgentState(np.zeros((0, 2)), z, z, z, z, [], np.zeros(0, dtype=bool), approaching)
    poses = np.array([r["pose"] for r in records])
    sizes = np.array([r["size"] for r in records])
    return AgentState(poses[:, :2].copy(), poses[:, 2].copy(), np.array([r["speed"] for r in records]),
                      sizes[:, 0].copy(), sizes[:, 1].copy(), [r["track"] for r in records],
                      np.array([r["static"] for r in records], dtype=bool), approaching)


def _occupied(points: list[np.ndarray], xy: np.ndarray, radius: float) -> bool:
    return any(np.linalg.norm(p - xy) < radius for p in points)


def spawn_traffic(town: Town, rng: np.random.Generator, token, density: float, ped_count: int,
                  keep_clear: np.ndarray, keep_radius: float = 14.0) -> Traffic:
    """Populate the town: vehicles and bicycles on lanes, stalled cars and cone lines in some right lanes,
    pedestrians on sidewalks and crosswalks, parked cars in car parks, objects on sidewalks.

    `token(kind, i)` makes stable track tokens; `keep_clear` (2,) is the ego start, left free of agents.
    """
    vehicles: list[Vehicle] = []
    statics: list[StaticObject] = []
    taken: list[np.ndarray] = [keep_clear]
    n_track = 0

    def next_track():
        nonlocal n_track
        n_track += 1
        return token("agent", n_track)

    for fid in sorted(town.lanes):
        lane = town.lanes[fid]
        if lane.is_connector:
            continue
        group = town.groups[lane.group]
        multi = len(group.lanes) > 1
        rightmost = lane.right is None
        s = float(rng.uniform(4.0, 20.0))
        blocked_from = np.inf
        if multi and rightmost and rng.random() < 0.18:
            # a closed stretch: cones or a stalled car; traffic queues behind it, the ego must change lanes
            s_block = float(rng.uniform(25.0, max(26.0, lane.length - 30.0)))
            blocked_from = s_block - 6.0
            path = LanePath(town, [fid])
            if rng.random() < 0.5:
                for k in range(4):
                    p = path.pose(s_block + 3.0 * k)
                    lat = 0.6 * np.array([-np.sin(p[2]), np.cos(p[2])]) * (k - 1.5) * 0.3
                    kind = "traffic_cone" if k < 3 else "barrier"
                    ln, wd, ht = draw_size(rng, kind)
                    statics.append(StaticObject(next_track(), kind, np.array([*(p[:2] + lat), p[2]]), ln, wd, ht))
                sign_pose = path.pose(s_block - 4.0)
                out = -(lane.width / 2 + 1.5) * np.array([-np.sin(sign_pose[2]), np.cos(sign_pose[2])])
                ln, wd, ht = draw_size(rng, "czone_sign")
                statics.append(StaticObject(next_track(), "czone_sign",
                                            np.array([*(sign_pose[:2] + out), sign_pose[2]]), ln, wd, ht))
            else:
                ln, wd, ht = draw_size(rng, "vehicle")
                vehicles.append(Vehicle(next_track(), "vehicle", path, s_block, 0.0, 0.0, ln, wd, ht, stalled=True,
                                        rng=np.random.default_rng(rng.integers(2 ** 32))))
            taken.append(path.pose(s_block)[:2])
        while s < lane.length - 6.0 and s < blocked_from:
            path = LanePath(town, [fid])
            xy = path.pose(s)[:2]
            if not _occupied(taken, xy, keep_radius if np.linalg.norm(xy - keep_clear) < keep_radius else 9.0):
                is_bike = rightmost and rng.random() < 0.08
                category = "bicycle" if is_bike else "vehicle"
                ln, wd, ht = draw_size(rng, category)
                v0 = float(rng.uniform(3.5, 6.0)) if is_bike else float(rng.uniform(0.75, 1.05))
                lateral = -(lane.width / 2 - wd / 2 - 0.35) if is_bike else 0.0
                v_init = v0 if is_bike else v0 * lane.speed_limit * float(rng.uniform(0.5, 1.0))
                veh = Vehicle(next_track(), category, path, s, v_init, v0, ln, wd, ht, lateral=lateral,
                              a_max=float(rng.uniform(1.2, 2.2)), headway=float(rng.uniform(1.0, 1.8)),
                              rng=np.random.default_rng(rng.integers(2 ** 32)))
                vehicles.append(veh)
                taken.append(xy)
            s += float(rng.exponential(1.0 / density)) + 9.0

    pedestrians: list[Pedestrian] = []
    lines = town.sidewalk_lines
    for i in range(ped_count):
        ln, wd, ht = draw_size(rng, "pedestrian")
        if rng.random() < 0.45 and town.crossing_lines:
            line = town.crossing_lines[int(rng.integers(len(town.crossing_lines)))]
            speed = float(rng.uniform(1.0, 1.6))
            wait = float(rng.uniform(3.0, 15.0))
        elif rng.random() < 0.3:
            # mid-block crossing: across a road from one sidewalk to the other
            g = town.groups[sorted(fid for fid, g in town.groups.items() if not g.is_connector)[
                int(rng.integers(sum(not g.is_connector for g in town.groups.values())))]]
            lane = town.lanes[g.lanes[0]]
            s_cross = float(rng.uniform(0.3, 0.7)) * lane.length
            p = LanePath(town, [lane.fid]).pose(s_cross)
            nrm = np.array([-np.sin(p[2]), np.cos(p[2])])
            reach = len(g.lanes) * lane.width + 2.0
            edge = p[:2] + nrm * lane.width / 2
            line = np.array([edge - nrm * reach, edge + nrm * reach])
            speed = float(rng.uniform(1.1, 1.8))
            wait = float(rng.uniform(4.0, 20.0))
        else:
            base = lines[int(rng.integers(len(lines)))]
            a = int(rng.integers(0, max(1, len(base) - 20)))
            line = base[a: a + int(rng.integers(15, 60))]
            if len(line) < 2:
                continue
            speed = float(rng.uniform(0.9, 1.5))
            wait = float(rng.uniform(0.5, 4.0))
        pedestrians.append(Pedestrian(next_track(), line, speed, float(rng.uniform(0, 30)), wait, ln, wd, ht))

    for poly in town.carparks.values():
        rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]
        e = np.diff(np.vstack([rect, rect[:1]]), axis=0)
        long_i = int(np.argmax(np.linalg.norm(e, axis=1)))
        along = e[long_i] / np.linalg.norm(e[long_i])
        across = np.array([-along[1], along[0]])
        centre = rect.mean(axis=0)
        heading = float(np.arctan2(across[1], across[0]))
        for k in np.arange(-12.0, 12.5, 2.8):
            if rng.random() < 0.6:
                ln, wd, ht = draw_size(rng, "vehicle")
                p = centre + along * k + across * rng.uniform(-0.3, 0.3)
                statics.append(StaticObject(next_track(), "vehicle", np.array([*p, heading + np.pi * (k > 0)]),
                                            ln, wd, ht))
    for line in lines:
        for _ in range(int(rng.poisson(0.6))):
            kind = STATIC_KINDS[int(rng.integers(len(STATIC_KINDS)))]
            ln, wd, ht = draw_size(rng, kind)
            p = line[int(rng.integers(len(line)))]
            statics.append(StaticObject(next_track(), kind, np.array([p[0], p[1], float(rng.uniform(-np.pi, np.pi))]),
                                        ln, wd, ht))
    return Traffic(vehicles, pedestrians, statics)
