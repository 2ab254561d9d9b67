"""PDM-Closed's route handling: route blocks, route correction, starting lane and the Dijkstra centerline.

These follow NAVSIM's PDM planner utilities (`pdm_planner/utils/route_utils.py`, `graph_search/bfs_roadblock.py`,
`graph_search/dijkstra.py`, `abstract_pdm_planner.py`) decision for decision, because every tie-break and search
bound changes which centerline the reference drives and so the ego-progress denominator (docs/pdm_score.md,
"Route and centerline"). The quirks kept on purpose:

- the block BFS keeps no visited set: it expands level by level (the start is level 1 and may itself be the goal;
  a path spans at most `max_depth` blocks) and the parent of a block at a level is the *last* block of the level
  before that reaches it;
- a roadblock counts as a starting candidate once per interior lane that is within the heading and distance
  bounds, with that lane's displacement;
- the corrected route is de-duplicated (order kept) before its lanes are collected, as `_load_route_dicts` does;
  a loop route that re-enters a block would otherwise make the Dijkstra target the wrong roadblock.
"""

from __future__ import annotations

import heapq

import numpy as np
import shapely

from navsim_io.geometry import wrap_angle
from navsim_io.maps.layers import SemanticMapLayer
from navsim_io.pdm.ego import footprint_coords
from navsim_io.vehicle import REAR_AXLE_TO_CENTER

ROUTE_WINDOW = 30  # Dijkstra target: last roadblock of a 30-roadblock window
BACKWARD_DEPTH, FORWARD_DEPTH = 15, 30  # route correction BFS depths (in blocks, the start counting as 1)
CANDIDATE_HEADING_ERROR, CANDIDATE_DISPLACEMENT_M = np.pi / 4.0, 3.0
LOOP_OVERLAP_M2 = 1.0
L = SemanticMapLayer


def unique_blocks(blocks: list) -> list:
    """Blocks in order with repeated ids dropped (the first occurrence stays)."""
    seen: dict = {}
    for block in blocks:
        seen.setdefault(block.id, block)
    return list(seen.values())


def load_route_blocks(map_api, roadblock_ids, token: str) -> list:
    """Route roadblocks in order, de-duplicated; each id is a ROADBLOCK, else a ROADBLOCK_CONNECTOR."""
    blocks = []
    for block_id in dict.fromkeys(str(i) for i in roadblock_ids):
        block = map_api.get_map_object(block_id, L.ROADBLOCK) or map_api.get_map_object(block_id,
                                                                                        L.ROADBLOCK_CONNECTOR)
        if block is None:
            raise ValueError(f"token {token}: route roadblock id {block_id} (field roadblock_ids) is neither a "
                             f"roadblock nor a roadblock connector of map {map_api.map_name}")
        blocks.append(block)
    return blocks


def _nearest_baseline_errors(lane, pose: np.ndarray) -> tuple[float, float]:
    """(displacement, |heading error|) of the lane baseline point nearest to the pose (first of equals)."""
    path = lane.baseline_path
    distances = np.hypot(path[:, 0] - pose[0], path[:, 1] - pose[1])
    i = int(np.argmin(distances))
    return float(distances[i]), float(abs(wrap_angle(path[i, 2] - pose[2])))


def starting_block(map_api, pose: np.ndarray, route_ids: list[str]):
    """The block the ego starts in and the candidate blocks (route_utils.get_current_roadblock_candidates)."""
    layers = (L.ROADBLOCK, L.ROADBLOCK_CONNECTOR)
    proximal = map_api.get_proximal_map_objects(pose[:2], 1.0, layers)
    blocks = proximal[L.ROADBLOCK] + proximal[L.ROADBLOCK_CONNECTOR]
    if not blocks:
        for layer in layers:
            nearest_id, _ = map_api.get_distance_to_nearest_map_object(pose[:2], layer)
            block = None if nearest_id is None else map_api.get_map_object(nearest_id, layer)
            if block is not None:
                blocks.append(block)
    if not blocks:
        raise ValueError("no roadblock or roadblock connector near the ego")
    route = set(route_ids)
    nearest_displacement = []
    on_route, off_route = [], []  # (displacement, block), one entry per lane within the bounds
    for block in blocks:
        best_displacement = np.inf
        for lane in block.interior_edges:
            displacement, heading_error = _nearest_baseline_errors(lane, pose)
            best_displacement = min(best_displacement, displacement)
            if heading_error < CANDIDATE_HEADING_ERROR and displacement < CANDIDATE_DISPLACEMENT_M:
                (on_route if block.id in route else off_route).append((displacement, block))
        nearest_displacement.append(best_displacement)
    for group in (on_route, off_route):
        if group:
            best_index = int(np.argmin([d for d, _ in group]))
            return group[best_index][1], [b for _, b in group]
    return blocks[int(np.argmin(nearest_displacement))], blocks


def _dedup(blocks: list, keep_last: bool) -> list:
    """One entry per id, ordered by first (or last) occurrence."""
    if keep_last:
        return unique_blocks(blocks[::-1])[::-1]
    return unique_blocks(blocks)


def block_bfs(start, targets: set[str], forward: bool, max_depth: int) -> list | None:
    """Blocks start -> first target reached (in driving order for a forward search, start first), or None.

    NAVSIM's BreadthFirstSearchRoadBlock without its visited-set-free queue blow-up: a level's queue holds every
    path's copy of a block, but only two orders of it matter, the order of first copies (which target is popped
    first) and of last copies (whose parent entry is written last), so each level is kept as those two lists.
    """
    edges = "outgoing_edges" if forward else "incoming_edges"
    first, last = [start], [start]
    parents: dict = {(start.id, 1): None}
    depth = 1
    while depth <= max_depth:
        goal = next((block for block in first if block.id in targets), None)
        if goal is not None:
            path = [goal]
            while parents[(path[-1].id, depth)] is not None:
                path.append(parents[(path[-1].id, depth)])
                depth -= 1
            return path[::-1]
        next_last = []
        for block in last:
            for nxt in getattr(block, edges):
                parents[(nxt.id, depth + 1)] = block
                next_last.append(nxt)
        first = _dedup([nxt for block in first for nxt in getattr(block, edges)], keep_last=False)
        last = _dedup(next_last, keep_last=True)
        if not first:
            return None
        depth += 1
    return None


def correct_route(map_api, pose: np.ndarray, blocks: list) -> list:
    """PDM-Closed's route_roadblock_correction (start on route, connected consecutive blocks, no loops), then
    the order-keeping de-duplication of `_load_route_dicts`."""
    if not blocks:
        return blocks
    route = list(blocks)
    start, candidates = starting_block(map_api, pose, [b.id for b in route])
    if start.id not in {b.id for b in route}:
        # Fix 1: ego off route. Backward from the first route block to a candidate, else forward to the route.
        back = block_bfs(route[0], {c.id for c in candidates}, forward=False, max_depth=BACKWARD_DEPTH)
        if back is not None:  # [route[0], ..., candidate]: prepend it in driving order, route[0] excluded
            route = back[::-1][:-1] + route
        else:
            ahead = block_bfs(start, {b.id for b in route[:3]}, forward=True, max_depth=FORWARD_DEPTH)
            if ahead is not None:
                end = [b.id for b in route].index(ahead[-1].id)
                route = ahead + route[end + 1:]
    # Fix 2: bridge consecutive blocks that are not connected.
    fixed = [route[0]]
    for prev, nxt in zip(route, route[1:]):
        if prev.id not in {b.id for b in nxt.incoming_edges}:
            bridge = block_bfs(prev, {nxt.id}, forward=True, max_depth=FORWARD_DEPTH)
            if bridge is not None and len(bridge) >= 3:
                fixed.extend(bridge[1:-1])
        fixed.append(nxt)
    return unique_blocks(_cut_loops(fixed))


def _cut_loops(route: list) -> list:
    """Cut the route at the first connector overlapping an earlier connector by more than 1 m^2."""
    connectors = []
    for i, block in enumerate(route):
        if block.layer == L.ROADBLOCK_CONNECTOR:
            if any(block.polygon.intersection(c.polygon).area > LOOP_OVERLAP_M2 for c in connectors):
                return route[:i]
            connectors.append(block)
    return route


def starting_lane(route_lanes: list, state: np.ndarray):
    """PDM-Closed's _get_starting_lane: lane containing the rear axle with the smallest heading error, else the
    first lane containing the box centre, else the lane closest to the ego footprint."""
    axle = shapely.Point(state[0], state[1])
    containing = [lane for lane in route_lanes if lane.polygon.contains(axle)]
    if containing:
        errors = [_nearest_baseline_errors(lane, state)[1] for lane in containing]
        return containing[int(np.argmin(errors))]
    centre = state[:2] + REAR_AXLE_TO_CENTER * np.array([np.cos(state[2]), np.sin(state[2])])
    footprint = shapely.Polygon(footprint_coords(state[None])[0, :4])
    best, best_distance = None, np.inf
    for lane in route_lanes:
        if lane.polygon.contains(shapely.Point(*centre)):
            return lane
        distance = lane.polygon.distance(footprint)
        if distance < best_distance:
            best, best_distance = lane, distance
    return best


def dijkstra_centerline(start_lane, route_blocks: list, route_lane_ids: set[str]) -> list:
    """Lanes from the starting lane to the last roadblock of the 30-block window (Dijkstra over outgoing route
    lanes, cost = baseline length); if unreachable, to the deepest, then cheapest, first expanded lane."""
    block_ids = [b.id for b in route_blocks]
    start_block = start_lane.parent.id
    first = block_ids.index(start_block) if start_block in block_ids else 0
    target = route_blocks[first: first + ROUTE_WINDOW][-1].id
    dist = {start_lane.id: start_lane.baseline_length}
    depth = {start_lane.id: 1}
    parent = {start_lane.id: None}
    lanes = {start_lane.id: start_lane}
    queued = {start_lane.id: 0}  # ties go to the lane queued first, as in NAVSIM's list-based frontier
    heap = [(dist[start_lane.id], 0, start_lane.id)]
    expanded: list[str] = []
    goal = None
    while heap:
        d, _, lane_id = heapq.heappop(heap)
        if d > dist[lane_id] or lane_id in expanded:
            continue
        lane = lanes[lane_id]
        if lane.parent.id == target:
            goal = lane_id
            break
        expanded.append(lane_id)
        for nxt in lane.outgoing_edges:
            if nxt.id not in route_lane_ids:
                continue
            alt = d + nxt.baseline_length
            if alt < dist.get(nxt.id, np.inf):
                dist[nxt.id], depth[nxt.id], parent[nxt.id], lanes[nxt.id] = alt, depth[lane_id] + 1, lane_id, nxt
                queued.setdefault(nxt.id, len(queued))
                heapq.heappush(heap, (alt, queued[nxt.id], nxt.id))
    if goal is None:
        deepest = max(depth[i] for i in expanded)
        goal = min((dist[i], order, i) for order, i in enumerate(expanded) if depth[i] == deepest)[2]
    path = []
    while goal is not None:
        path.append(lanes[goal])
        goal = parent[goal]
    return path[::-1]
