"""Route centerline and the 4-way driving command, computed the way OpenScene does (docs/data_format.md).

OpenScene: find the ego's lane on the route, search the route's lanes (up to 30 roadblocks) for the path that
gets furthest along the route, project the ego onto that centerline, look 20 m ahead and express the target in
the frame of the projected pose: lateral >= +2 m -> left, <= -2 m -> right, otherwise straight; no route (or no
lane of the route near the ego) -> unknown. The command therefore depends only on the route, not on traffic.
"""

from __future__ import annotations

import heapq

import numpy as np

from navsim_io.geometry import absolute_to_relative_points, wrap_angle
from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.town import LaneSeg

LEFT, STRAIGHT, RIGHT, UNKNOWN = 0, 1, 2, 3
LOOK_AHEAD = 20.0
LATERAL_THRESHOLD = 2.0
MAX_ROADBLOCKS = 30
MAX_LANE_DISTANCE = 6.0


def current_route_lane(lanes: dict[int, LaneSeg], route: list[int], pose: np.ndarray) -> int | None:
    """The route lane / connector the ego is on: nearest centerline, heading within 90 deg, within 6 m."""
    in_route = set(route)
    best, best_cost = None, np.inf
    for fid in sorted(lanes):
        lane = lanes[fid]
        if lane.group not in in_route:
            continue
        s, lat = pl.project(lane.centerline, lane.s, pose[None, :2])
        if abs(lat[0]) > MAX_LANE_DISTANCE:
            continue
        heading = pl.pose_at(lane.centerline, lane.s, s)[0, 2]
        dh = abs(float(wrap_angle(heading - pose[2])))
        if dh > np.pi / 2:
            continue
        cost = abs(lat[0]) + 2.0 * dh
        if cost < best_cost:
            best, best_cost = fid, cost
    return best


def route_centerline(lanes: dict[int, LaneSeg], route: list[int], pose: np.ndarray) -> np.ndarray | None:
    """Centerline (N, 2) along the route from the ego's lane, or None when the ego is not on the route."""
    start = current_route_lane(lanes, route, pose)
    if start is None:
        return None
    first = route.index(lanes[start].group)
    window = route[first: first + 2 * MAX_ROADBLOCKS]  # roadblocks and connectors alternate
    depth_of = {}
    for i, g in enumerate(window):
        depth_of.setdefault(g, i)
    # Dijkstra over route lanes; the goal is the deepest route element reached (cheapest path to it).
    dist = {start: 0.0}
    parent: dict[int, int | None] = {start: None}
    heap = [(0.0, start)]
    while heap:
        d, fid = heapq.heappop(heap)
        if d > dist[fid]:
            continue
        for nxt in lanes[fid].successors:
            if nxt not in lanes or lanes[nxt].group not in depth_of:
                continue
            if depth_of[lanes[nxt].group] < depth_of[lanes[fid].group]:
                continue
            nd = d + lanes[fid].length
            if nd < dist.get(nxt, np.inf):
                dist[nxt] = nd
                parent[nxt] = fid
                heapq.heappush(heap, (nd, nxt))
    goal = max(dist, key=lambda f: (depth_of[lanes[f].group], -dist[f]))
    chain = []
    node: int | None = goal
    while node is not None:
        chain.append(node)
        node = parent[node]
    points = [lanes[f].centerline for f in reversed(chain)]
    return np.concatenate([points[0]] + [p[1:] if np.allclose(p[0], q[-1]) else p
                                          for q, p in zip(points[:-1], points[1:])])


def command_from_centerline(centerline: np.ndarray | None, pose: np.ndarray) -> int:
    """LEFT / STRAIGHT / RIGHT from the 20 m look-ahead on `centerline`; UNKNOWN without one."""
    if centerline is None or len(centerline) < 2:
        return UNKNOWN
    s_vertices = pl.cumulative_length(centerline)
    s0, _ = pl.project(centerline, s_vertices, pose[None, :2])
    anchor = pl.pose_at(centerline, s_vertices, s0)[0]
    target_s = s0[0] + LOOK_AHEAD
    if target_s <= s_vertices[-1]:
        target = pl.pose_at(centerline, s_vertices, np.array([target_s]))[0, :2]
    else:  # past the end: continue straight along the last segment
        end = pl.pose_at(centerline, s_vertices, np.array([s_vertices[-1]]))[0]
        extra = target_s - s_vertices[-1]
        target = end[:2] + extra * np.array([np.cos(end[2]), np.sin(end[2])])
    lateral = absolute_to_relative_points(anchor, target)[1]
    if lateral >= LATERAL_THRESHOLD:
        return LEFT
    if lateral <= -LATERAL_THRESHOLD:
        return RIGHT
    return STRAIGHT


def driving_command(lanes: dict[int, LaneSeg], route: list[int], pose: np.ndarray) -> int:
    """The frame's driving command index (0 left, 1 straight, 2 right, 3 unknown)."""
    if not route:
        return UNKNOWN
    return command_from_centerline(route_centerline(lanes, route, np.asarray(pose, dtype=np.float64)), pose)
