"""Procedural towns: a road graph turned into a nuPlan-style lane graph, area polygons and map-layer records.

One town per nuPlan location. Nodes of a jittered grid are junctions (4-way, T, or a bend where two roads meet);
edges are straight or curved roads with 1-3 lanes per direction. Each direction of a road is a roadblock (lane
group); each allowed movement through a junction (straight / left / right) is a roadblock connector holding lane
connectors. Junctions with three or more arms are signalled, one protected phase per incoming arm, so a green
connector never crosses another green one. Everything downstream (traffic, expert, camera, LiDAR, map writer,
driving command) reads this one structure, so the map on disk and the simulated world cannot disagree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import LineString, MultiPolygon, Point, Polygon
from shapely.ops import unary_union

from navsim_io.geometry import wrap_angle
from navsim_io.synthetic import polyline as pl

LOCATIONS = ("us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hazelwood", "sg-one-north")

# nuPlan StopLineType.TRAFFIC_LIGHT and boundary_type_fid values (docs/map_format.md, 'Layers and columns').
STOP_LINE_TRAFFIC_LIGHT = 2
BOUNDARY_DASHED_WHITE = 0
BOUNDARY_SOLID_WHITE = 2

SIGNAL_YELLOW_S = 2.0
SIGNAL_ALL_RED_S = 1.0

SIDEWALK_GAP = 1.0     # kerb-side strip between the outer lane edge and the sidewalk
SHOULDER = 0.8         # of that strip, drivable (part of the roadblock polygon), as real road surfaces are
JUNCTION_MARGIN = 2.5  # intersection polygons reach this far beyond their connectors (corner radii, kerbs)
SIDEWALK_WIDTH = 3.0
STOP_LINE_FROM_END = (5.0, 5.6)   # stop-line band, metres before the lane end
CROSSWALK_FROM_END = (0.8, 4.4)   # crosswalk band, metres before the lane end
# A bend (a node where two roads meet) is a wide corner: its roads start BEND_SETBACK_EXTRA further from the node than
# a junction's, and the lanes that turn left round it (the outer side) hug their corner (Bezier handles
# BEND_OUTER_HANDLE x the chord instead of a near-circular CONNECTOR_HANDLE), so the two directions' paths part at
# the apex. With concentric lanes, a car turning right has the oncoming lane across its straight-ahead line a few
# metres ahead, whatever its speed, and NAVSIM's TTC (a 1 s straight projection) fails every such meeting.
CONNECTOR_HANDLE = 0.36     # Bezier handle / chord of a straight-through connector (about a circular arc)
TURN_HANDLE = 0.5           # ... of a junction turn
BEND_SETBACK_EXTRA = 15.0   # m
BEND_OUTER_HANDLE = 0.55    # ... of a bend's left-turning (outer) connector


@dataclass(frozen=True)
class TownSpec:
    """Shape of one town: grid size, spacing, lane counts, curviness, speed limits."""

    grid: tuple[int, int]
    spacing: float
    lane_choices: tuple[int, ...]
    curve_share: float
    speed_limits: tuple[float, ...]
    lane_width: float = 3.7
    drop_edges: int = 1
    carpark_share: float = 0.35


TOWN_SPECS = {
    "us-nv-las-vegas-strip": TownSpec((3, 3), 150.0, (2, 3), 0.15, (13.41, 15.65, 17.88, 20.12)),
    "us-ma-boston": TownSpec((3, 3), 115.0, (1, 1, 2), 0.35, (8.94, 11.18, 13.41), drop_edges=0),
    "us-pa-pittsburgh-hazelwood": TownSpec((3, 3), 130.0, (1, 2), 0.6, (11.18, 13.41, 15.65)),
    "sg-one-north": TownSpec((3, 3), 135.0, (1, 2, 2), 0.3, (11.11, 13.89, 16.67), drop_edges=0),
}


@dataclass
class LaneSeg:
    """A lane or lane connector: centerline in travel direction plus its place in the lane graph."""

    fid: int
    is_connector: bool
    group: int
    centerline: np.ndarray
    width: float
    speed_limit: float
    lane_index: int = 0
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left: int | None = None
    right: int | None = None
    turn: str = ""
    node: int | None = None
    arm: int | None = None
    stop_line: int | None = None
    left_boundary: int = -1
    right_boundary: int = -1

    def __post_init__(self):
        self.centerline = np.asarray(self.centerline, dtype=np.float64)
        self.s = pl.cumulative_length(self.centerline)

    @property
    def length(self) -> float:
        return float(self.s[-1])


@dataclass
class Group:
    """A roadblock (lane group) or roadblock connector."""

    fid: int
    is_connector: bool
    lanes: list[int]
    polygon: Polygon
    from_group: int | None = None
    to_group: int | None = None
    node: int | None = None
    edge: int | None = None
    intersection: int | None = None


@dataclass
class Signal:
    """Fixed-time signal. Opposite arms share a phase (left turns from them are permissive and must yield to
    oncoming traffic); an arm with no opposite (the stem of a T) has its own protected phase."""

    phases: list[list[int]]
    offset: float
    green_s: float = 12.0

    @property
    def slot(self) -> float:
        return self.green_s + SIGNAL_YELLOW_S + SIGNAL_ALL_RED_S

    @property
    def cycle(self) -> float:
        return len(self.phases) * self.slot

    def phase_of(self, arm: int) -> int:
        return next(i for i, p in enumerate(self.phases) if arm in p)

    def opposite(self, arm: int) -> int | None:
        others = [a for a in self.phases[self.phase_of(arm)] if a != arm]
        return others[0] if others else None

    def state(self, arm: int, t: float) -> str:
        local = (t + self.offset) % self.cycle - self.phase_of(arm) * self.slot
        if 0.0 <= local < self.green_s:
            return "green"
        if self.green_s <= local < self.green_s + SIGNAL_YELLOW_S:
            return "yellow"
        return "red"


def signal_phases(arm_angles: list[float]) -> list[list[int]]:
    """Pair each arm with the arm most nearly opposite it (within 35 degrees); unpaired arms get own phases."""
    phases, used = [], set()
    for a, ang in enumerate(arm_angles):
        if a in used:
            continue
        best = None
        for b in range(a + 1, len(arm_angles)):
            dev = abs(abs(float(wrap_angle(arm_angles[b] - ang))) - np.pi)
            if b not in used and dev < np.radians(35) and (best is None or dev < best[0]):
                best = (dev, b)
        phase = [a] if best is None else [a, best[1]]
        used.update(phase)
        phases.append(phase)
    return phases


@dataclass
class Town:
    """The whole world map of one location."""

    location: str
    lanes: dict[int, LaneSeg]
    groups: dict[int, Group]
    signals: dict[int, Signal]
    intersections: dict[int, Polygon]
    stop_lines: dict[int, Polygon]
    crosswalks: dict[int, Polygon]
    walkways: dict[int, Polygon]
    carparks: dict[int, Polygon]
    boundaries: dict[int, tuple[np.ndarray, int]]
    markings: list[tuple[np.ndarray, str]]
    sidewalk_lines: list[np.ndarray]
    crossing_lines: list[np.ndarray]
    signal_heads: list[tuple[int, int, float, float, float]]  # node, arm, x, y, heading it faces
    node_xy: np.ndarray
    bounds: tuple[float, float, float, float]
    lane_width: float

    def light_state(self, connector_fid: int, t: float) -> str | None:
        """'green' / 'yellow' / 'red' for a signalled connector, None if it has no light."""
        lane = self.lanes[connector_fid]
        if lane.node is None or lane.node not in self.signals:
            return None
        return self.signals[lane.node].state(lane.arm, t)

    def signalled_connectors(self) -> list[int]:
        return sorted(f for f, ln in self.lanes.items() if ln.is_connector and ln.node in self.signals)


class _Ids:
    """Globally unique map ids, handed out in build order (deterministic)."""

    def __init__(self, start: int = 1000):
        self.next = start

    def __call__(self) -> int:
        self.next += 1
        return self.next


def _single_polygon(geom) -> Polygon:
    """Polygon layers must hold single Polygons (TransFuser reads `.exterior`)."""
    if not geom.is_valid:
        geom = geom.buffer(0)
    if isinstance(geom, MultiPolygon):
        geom = max(geom.geoms, key=lambda g: g.area)
    return geom


def _ring_polygon(ring: np.ndarray) -> Polygon:
    return _single_polygon(Polygon(ring))


def _grid_edges(spec: TownSpec, rng: np.random.Generator) -> list[tuple[int, int]]:
    nx, ny = spec.grid
    idx = lambda i, j: i * ny + j  # noqa: E731
    edges = []
    for i in range(nx):
        for j in range(ny):
            if i + 1 < nx:
                edges.append((idx(i, j), idx(i + 1, j)))
            if j + 1 < ny:
                edges.append((idx(i, j), idx(i, j + 1)))
    for _ in range(spec.drop_edges):
        degree = np.bincount(np.array(edges).ravel(), minlength=nx * ny)
        candidates = [e for e in edges if degree[e[0]] >= 4 or (degree[e[0]] >= 3 and degree[e[1]] >= 3)]
        candidates = [e for e in candidates if degree[e[0]] > 2 and degree[e[1]] > 2]
        if not candidates:
            break
        drop = candidates[int(rng.integers(len(candidates)))]
        trial = [e for e in edges if e != drop]
        if _connected(trial, nx * ny):
            edges = trial
    return edges


def _connected(edges: list[tuple[int, int]], n: int) -> bool:
    adj = {i: set() for i in range(n)}
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    seen, stack = {0}, [0]
    while stack:
        for m in adj[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == n


def build_town(location: str, seed: int = 0, spec: TownSpec | None = None) -> Town:
    """Build the town of `location` deterministically from `seed`."""
    if location not in LOCATIONS:
        raise ValueError(f"unknown location {location!r}; expected one of {LOCATIONS}")
    spec = spec or TOWN_SPECS[location]
    rng = np.random.default_rng([seed, LOCATIONS.index(location), 7])
    ids = _Ids()
    w = spec.lane_width
    nx, ny = spec.grid
    node_xy = np.array([[i * spec.spacing, j * spec.spacing] for i in range(nx) for j in range(ny)], dtype=float)
    node_xy += rng.uniform(-0.06, 0.06, size=node_xy.shape) * spec.spacing
    edges = _grid_edges(spec, rng)
    n_lanes = [int(rng.choice(spec.lane_choices)) for _ in edges]
    limits = [float(rng.choice(spec.speed_limits)) for _ in edges]
    bends = [float(rng.uniform(-0.16, 0.16)) if rng.random() < spec.curve_share else 0.0 for _ in edges]

    degree = np.bincount(np.array(edges).ravel(), minlength=len(node_xy))
    setback = np.zeros(len(node_xy))
    for (a, b), n in zip(edges, n_lanes):
        for v in (a, b):
            setback[v] = max(setback[v], n * w + 7.0 + (BEND_SETBACK_EXTRA if degree[v] == 2 else 0.0))

    lanes: dict[int, LaneSeg] = {}
    groups: dict[int, Group] = {}
    boundaries: dict[int, tuple[np.ndarray, int]] = {}
    walkways: dict[int, Polygon] = {}
    carparks: dict[int, Polygon] = {}
    stop_lines: dict[int, Polygon] = {}
    crosswalks: dict[int, Polygon] = {}
    markings: list[tuple[np.ndarray, str]] = []
    sidewalk_lines: list[np.ndarray] = []
    crossing_lines: list[np.ndarray] = []
    signal_heads: list[tuple[int, int, float, float, float]] = []
    # per node: list of (arm angle, incoming group fid, outgoing group fid, edge index)
    arms: dict[int, list[tuple[float, int, int, int]]] = {v: [] for v in range(len(node_xy))}
    road_lines: dict[int, np.ndarray] = {}

    for e, ((a, b), n, limit, bend) in enumerate(zip(edges, n_lanes, limits, bends)):
        pa, pb = node_xy[a], node_xy[b]
        d = pb - pa
        length = float(np.linalg.norm(d))
        perp = np.array([-d[1], d[0]]) / length
        ctrl = (pa + pb) / 2 + perp * bend * length
        t = np.linspace(0, 1, 400)[:, None]
        curve = (1 - t) ** 2 * pa + 2 * (1 - t) * t * ctrl + t ** 2 * pb
        s = pl.cumulative_length(curve)
        keep = (s >= setback[a]) & (s <= s[-1] - setback[b])
        road = pl.resample(curve[keep], 1.0)
        road_lines[e] = road
        group_ids = {}
        for direction, line in (("ab", road), ("ba", road[::-1].copy())):
            gid = ids()
            lane_ids = []
            bnd = [ids() for _ in range(n + 1)]
            for k in range(n + 1):
                kind = BOUNDARY_DASHED_WHITE if 0 < k < n else BOUNDARY_SOLID_WHITE
                boundaries[bnd[k]] = (pl.offset(line, -k * w), kind)
            for k in range(n):
                fid = ids()
                lanes[fid] = LaneSeg(fid, False, gid, pl.offset(line, -(k + 0.5) * w), w, limit, lane_index=k,
                                     left_boundary=bnd[k], right_boundary=bnd[k + 1])
                lane_ids.append(fid)
            for k, fid in enumerate(lane_ids):
                lanes[fid].left = lane_ids[k - 1] if k > 0 else None
                lanes[fid].right = lane_ids[k + 1] if k + 1 < n else None
            groups[gid] = Group(gid, False, lane_ids, _ring_polygon(pl.band_polygon(line, 0.0, -n * w - SHOULDER)),
                                edge=e)
            group_ids[direction] = gid
            for k in range(1, n):
                markings.append((pl.offset(line, -k * w), "dashed"))
            markings.append((pl.offset(line, -n * w + 0.25), "edge"))
            sidewalk_lines.append(pl.offset(line, -n * w - SIDEWALK_GAP - SIDEWALK_WIDTH / 2))
            walkways[ids()] = _ring_polygon(pl.band_polygon(line, -n * w - SIDEWALK_GAP,
                                                            -n * w - SIDEWALK_GAP - SIDEWALK_WIDTH))
        markings.append((pl.offset(road, 0.12), "center"))
        markings.append((pl.offset(road, -0.12), "center"))
        if rng.random() < spec.carpark_share and len(road) > 50:
            mid = len(road) // 2
            side = 1.0 if rng.random() < 0.5 else -1.0
            inner = n * w + SIDEWALK_GAP + SIDEWALK_WIDTH + 0.6
            seg = road[mid - 16: mid + 16]
            carparks[ids()] = _ring_polygon(pl.band_polygon(seg, side * inner, side * (inner + 12.0)))
        # arm at node a: incoming = "ba" (ends at a), outgoing = "ab"; at node b the reverse.
        ang_a = float(np.arctan2(*(road[min(3, len(road) - 1)] - pa)[::-1]))
        ang_b = float(np.arctan2(*(road[-min(4, len(road))] - pb)[::-1]))
        arms[a].append((ang_a, group_ids["ba"], group_ids["ab"], e))
        arms[b].append((ang_b, group_ids["ab"], group_ids["ba"], e))

    signals: dict[int, Signal] = {}
    intersections: dict[int, Polygon] = {}
    for v in range(len(node_xy)):
        node_arms = sorted(arms[v])
        signalled = degree[v] >= 3
        if signalled:
            signal = Signal(signal_phases([arm[0] for arm in node_arms]), 0.0, float(rng.uniform(8.0, 11.0)))
            signal.offset = float(rng.uniform(0, signal.cycle))
            signals[v] = signal
        node_connector_polys = []
        for k_in, (ang_in, g_in, _, e_in) in enumerate(node_arms):
            stop_fid = None
            in_lanes = [lanes[f] for f in groups[g_in].lanes]
            if signalled:
                stop_fid = ids()
                first = in_lanes[0].centerline
                line = pl.offset(first, in_lanes[0].width / 2)  # lane-group left edge
                cut = _tail(line, *STOP_LINE_FROM_END)
                n_in = len(in_lanes)
                stop_lines[stop_fid] = _ring_polygon(pl.band_polygon(cut, 0.0, -n_in * w))
                pole = pl.offset(cut, -n_in * w - 1.0)[0]
                h_travel = float(pl.headings(cut)[0])
                signal_heads.append((v, k_in, float(pole[0]), float(pole[1]), float(wrap_angle(h_travel + np.pi))))
                cw = _tail(line, *CROSSWALK_FROM_END)
                crosswalks[ids()] = _ring_polygon(pl.band_polygon(cw, n_in * w, -n_in * w))
                mid = cw[len(cw) // 2]
                nrm = pl.normals(cw)[len(cw) // 2]
                reach = n_in * w + SIDEWALK_GAP + SIDEWALK_WIDTH / 2
                crossing_lines.append(np.array([mid - nrm * reach, mid + nrm * reach]))
            movements = []
            for k_out, (_, _, g_out, _) in enumerate(node_arms):
                if k_out == k_in:
                    continue
                out_lanes = [lanes[f] for f in groups[g_out].lanes]
                h_in = pl.headings(in_lanes[0].centerline)[-2]
                h_out = pl.headings(out_lanes[0].centerline)[0]
                dh = float(wrap_angle(h_out - h_in))
                turn = "straight" if degree[v] == 2 or abs(dh) < np.radians(35) else ("left" if dh > 0 else "right")
                handle = TURN_HANDLE if turn != "straight" else \
                    BEND_OUTER_HANDLE if degree[v] == 2 and dh > np.radians(35) else CONNECTOR_HANDLE
                movements.append((g_out, out_lanes, turn, handle))
            has_straight = any(m[2] == "straight" for m in movements)
            for g_out, out_lanes, turn, handle in movements:
                pairs = _lane_pairs(len(in_lanes), len(out_lanes), turn, has_straight)
                lgc = ids()
                conn_ids, polys = [], []
                for i, j in pairs:
                    src, dst = in_lanes[i], out_lanes[j]
                    p0, p3 = src.centerline[-1], dst.centerline[0]
                    t0 = src.centerline[-1] - src.centerline[-2]
                    t3 = dst.centerline[1] - dst.centerline[0]
                    t0, t3 = t0 / np.linalg.norm(t0), t3 / np.linalg.norm(t3)
                    k = np.linalg.norm(p3 - p0) * handle
                    cl = pl.resample(pl.cubic_bezier(p0, p0 + t0 * k, p3 - t3 * k, p3, 80), 1.0)
                    fid = ids()
                    lb, rb = ids(), ids()
                    boundaries[lb] = (pl.offset(cl, w / 2), BOUNDARY_DASHED_WHITE)
                    boundaries[rb] = (pl.offset(cl, -w / 2), BOUNDARY_DASHED_WHITE)
                    lanes[fid] = LaneSeg(fid, True, lgc, cl, w, min(src.speed_limit, dst.speed_limit),
                                         lane_index=i, turn=turn, node=v, arm=k_in, stop_line=stop_fid,
                                         left_boundary=lb, right_boundary=rb)
                    src.successors.append(fid)
                    lanes[fid].predecessors.append(src.fid)
                    lanes[fid].successors.append(dst.fid)
                    dst.predecessors.append(fid)
                    conn_ids.append(fid)
                    polys.append(connector_polygon(cl, w))
                hull = _single_polygon(unary_union(polys).convex_hull)
                groups[lgc] = Group(lgc, True, conn_ids, hull, from_group=g_in, to_group=g_out, node=v)
                node_connector_polys.append(hull)
        inter_fid = ids()
        intersections[inter_fid] = _single_polygon(unary_union(node_connector_polys).convex_hull.buffer(
            JUNCTION_MARGIN))
        for g in groups.values():
            if g.is_connector and g.node == v:
                g.intersection = inter_fid

    lo = node_xy.min(axis=0) - 60.0
    hi = node_xy.max(axis=0) + 60.0
    return Town(location, lanes, groups, signals, intersections, stop_lines, crosswalks, walkways, carparks,
                boundaries, markings, sidewalk_lines, crossing_lines, signal_heads, node_xy,
                (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])), w)


def _lane_pairs(n_in: int, n_out: int, turn: str, has_straight: bool) -> list[tuple[int, int]]:
    """(incoming lane index, outgoing lane index) pairs of one movement, so that every incoming lane has a way on.

    Straight keeps the lane; a left turn leaves from the leftmost lane, a right turn from the rightmost; where no
    straight movement exists (the stem of a T), the left and right turns share the incoming lanes between them.
    """
    if turn == "straight":
        return [(i, min(i, n_out - 1)) for i in range(n_in)]
    half = (n_in - 1) // 2
    if turn == "left":
        extra = range(1, half + 1) if not has_straight else range(0)
        return [(0, 0)] + [(i, min(i, n_out - 1)) for i in extra]
    extra = range(half + 1, n_in - 1) if not has_straight else range(0)
    return [(i, max(n_out - n_in + i, 0)) for i in extra] + [(n_in - 1, n_out - 1)]


def connector_polygon(centerline: np.ndarray, width: float) -> Polygon:
    """Area of a lane connector: its centerline widened to the lane width with flat ends."""
    return _single_polygon(LineString(centerline).buffer(width / 2, cap_style="flat"))


def _tail(line: np.ndarray, from_end: float, to_end: float) -> np.ndarray:
    """The piece of a polyline between `to_end` and `from_end` metres before its end (in travel order)."""
    s = pl.cumulative_length(line)
    total = s[-1]
    ss = np.linspace(total - to_end, total - from_end, 6)
    return pl.pose_at(line, s, ss)[:, :2]


def town_map_layers(town: Town) -> dict[str, list[dict]]:
    """The town as nuPlan GeoPackage layer records for `navsim_io.maps.writer.write_gpkg`."""
    layers: dict[str, list[dict]] = {name: [] for name in (
        "lane_groups_polygons", "intersections", "lane_group_connectors", "boundaries", "lanes_polygons",
        "stop_polygons", "lane_connectors", "gen_lane_connectors_scaled_width_polygons", "baseline_paths",
        "crosswalks", "walkways", "carpark_areas", "generic_drivable_areas", "road_segments", "traffic_lights")}
    for fid in sorted(town.boundaries):
        line, kind = town.boundaries[fid]
        layers["boundaries"].append({"fid": fid, "boundary_type_fid": kind, "geometry": LineString(line)})
    for fid in sorted(town.groups):
        g = town.groups[fid]
        if g.is_connector:
            layers["lane_group_connectors"].append({
                "fid": fid, "from_lane_group_fid": g.from_group, "to_lane_group_fid": g.to_group,
                "intersection_fid": g.intersection, "geometry": g.polygon})
        else:
            layers["lane_groups_polygons"].append({"fid": fid, "geometry": g.polygon})
            layers["road_segments"].append({"lane_group_fids": str(fid), "geometry": g.polygon})
    for fid in sorted(town.intersections):
        layers["intersections"].append({"fid": fid, "geometry": town.intersections[fid]})
    for fid in sorted(town.lanes):
        lane = town.lanes[fid]
        left = town.boundaries[lane.left_boundary][0]
        right = town.boundaries[lane.right_boundary][0]
        if lane.is_connector:
            layers["lane_connectors"].append({
                "fid": fid, "exit_lane_fid": lane.predecessors[0], "entry_lane_fid": lane.successors[0],
                "lane_group_connector_fid": lane.group, "speed_limit_mps": lane.speed_limit,
                "traffic_light_stop_line_fids": "" if lane.stop_line is None else str(lane.stop_line),
                "exit_lane_group_fid": town.lanes[lane.predecessors[0]].group,
                "entry_lane_group_fid": town.lanes[lane.successors[0]].group,
                "intersection_fid": town.groups[lane.group].intersection,
                "geometry": LineString(lane.centerline)})
            layers["gen_lane_connectors_scaled_width_polygons"].append({
                "lane_connector_fid": fid, "left_boundary_fid": lane.left_boundary,
                "right_boundary_fid": lane.right_boundary, "geometry": connector_polygon(lane.centerline, lane.width)})
            layers["baseline_paths"].append({"lane_connector_fid": fid, "geometry": LineString(lane.centerline)})
        else:
            layers["lanes_polygons"].append({
                "fid": fid, "lane_group_fid": lane.group, "lane_index": lane.lane_index,
                "left_boundary_fid": lane.left_boundary, "right_boundary_fid": lane.right_boundary,
                "speed_limit_mps": lane.speed_limit, "lane_type_fid": 0, "width": lane.width,
                "geometry": _ring_polygon(np.concatenate([left, right[::-1]]))})
            layers["baseline_paths"].append({"lane_fid": fid, "geometry": LineString(lane.centerline)})
    for fid in sorted(town.stop_lines):
        layers["stop_polygons"].append({"fid": fid, "stop_polygon_type_fid": STOP_LINE_TRAFFIC_LIGHT,
                                        "geometry": town.stop_lines[fid]})
    for name, polys in (("crosswalks", town.crosswalks), ("walkways", town.walkways),
                        ("carpark_areas", town.carparks)):
        for fid in sorted(polys):
            layers[name].append({"fid": fid, "geometry": polys[fid]})
    for node, arm, x, y, facing in town.signal_heads:
        layers["traffic_lights"].append({"ori_mean_yaw": facing, "geometry": Point(x, y)})
    return layers
