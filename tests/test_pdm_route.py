"""PDM-Closed's route handling on hand-built lane graphs: loop routes, the BFS quirks, the Dijkstra target.

A square loop of four one-lane roadblocks B0 -> B1 -> B2 -> B3 -> B0 (40 m sides). The objects carry exactly the
attributes the route code reads, so each case states the graph it needs and nothing else.
"""

import numpy as np
import pytest
import shapely

from navsim_io.maps.layers import SemanticMapLayer as L
from navsim_io.pdm.route import block_bfs, correct_route, dijkstra_centerline, load_route_blocks, starting_lane


class Lane:
    def __init__(self, lane_id, start, end, parent):
        self.id, self.parent, self.outgoing_edges, self.speed_limit_mps = lane_id, parent, [], 10.0
        t = np.linspace(0.0, 1.0, 9)[:, None]
        xy = np.asarray(start, float) + t * (np.asarray(end, float) - np.asarray(start, float))
        heading = np.arctan2(end[1] - start[1], end[0] - start[0])
        self.baseline_path = np.column_stack([xy, np.full(len(xy), heading)])
        self.baseline_length = float(np.hypot(*(np.asarray(end, float) - np.asarray(start, float))))
        self.polygon = shapely.LineString(xy).buffer(2.0, cap_style="flat")


class Block:
    def __init__(self, block_id, layer=L.ROADBLOCK):
        self.id, self.layer = block_id, layer
        self.interior_edges, self.incoming_edges, self.outgoing_edges = [], [], []

    @property
    def polygon(self):
        return shapely.union_all([lane.polygon for lane in self.interior_edges])


def connect(a: Block, b: Block) -> None:
    a.outgoing_edges.append(b)
    b.incoming_edges.append(a)
    for lane_a in a.interior_edges:
        lane_a.outgoing_edges.extend(b.interior_edges)


class FakeMap:
    map_name = "loop"

    def __init__(self, blocks):
        self.blocks = {b.id: b for b in blocks}

    def get_map_object(self, object_id, layer):
        block = self.blocks.get(object_id)
        return block if block is not None and block.layer == layer else None

    def get_proximal_map_objects(self, xy, radius, layers):
        box = shapely.box(xy[0] - radius, xy[1] - radius, xy[0] + radius, xy[1] + radius)
        return {layer: [b for b in self.blocks.values() if b.layer == layer and b.polygon.intersects(box)]
                for layer in layers}

    def get_distance_to_nearest_map_object(self, xy, layer):
        candidates = [b for b in self.blocks.values() if b.layer == layer]
        if not candidates:
            return None, np.inf
        best = min(candidates, key=lambda b: b.polygon.distance(shapely.Point(*xy)))
        return best.id, best.polygon.distance(shapely.Point(*xy))


def square_loop():
    corners = [(0, 0), (40, 0), (40, 40), (0, 40)]
    blocks = []
    for i in range(4):
        block = Block(f"B{i}")
        block.interior_edges.append(Lane(f"L{i}", corners[i], corners[(i + 1) % 4], block))
        blocks.append(block)
    for i in range(4):
        connect(blocks[i], blocks[(i + 1) % 4])
    return FakeMap(blocks), blocks


EGO_IN_B1 = np.array([40.0, 10.0, np.pi / 2])


def test_loop_route_whose_correction_repeats_blocks_is_deduplicated_and_targets_the_last_block():
    """Route [B1, B0, B2]: bridging B1 -> B0 inserts B2, B3 and bridging B0 -> B2 inserts B1 again, so the
    corrected list is [B1, B2, B3, B0, B1, B2]. NAVSIM keeps the first occurrences, [B1, B2, B3, B0], and the
    Dijkstra centerline then runs around the loop to B0 (without the de-duplication the window's last block is
    the repeated B2, 40 m ahead, and the centerline stops there)."""
    api, blocks = square_loop()
    route = correct_route(api, EGO_IN_B1, load_route_blocks(api, ["B1", "B0", "B2"], "tok"))
    assert [b.id for b in route] == ["B1", "B2", "B3", "B0"]
    lanes = [lane for b in route for lane in b.interior_edges]
    assert [lane.id for lane in lanes] == ["L1", "L2", "L3", "L0"]  # route lanes: each once, in route order
    start = starting_lane(lanes, EGO_IN_B1)
    assert start.id == "L1"
    centerline = dijkstra_centerline(start, route, {lane.id for lane in lanes})
    assert [lane.id for lane in centerline] == ["L1", "L2", "L3", "L0"]


def test_block_bfs_follows_navsims_levels():
    api, (b0, b1, b2, b3) = square_loop()
    # The start is level 1 and may be the goal itself.
    assert [b.id for b in block_bfs(b1, {"B1"}, forward=True, max_depth=5)] == ["B1"]
    # max_depth counts blocks, the start included: B1 -> B2 -> B3 spans 3.
    assert [b.id for b in block_bfs(b1, {"B3"}, forward=True, max_depth=3)] == ["B1", "B2", "B3"]
    assert block_bfs(b1, {"B3"}, forward=False, max_depth=2) is None  # backwards B1 <- B0 <- B3 spans 3
    assert [b.id for b in block_bfs(b1, {"B3"}, forward=False, max_depth=3)] == ["B1", "B0", "B3"]


def test_block_bfs_takes_the_last_parent_of_the_previous_level():
    """Diamond S -> {P, Q} -> T: both P and Q reach T at level 3; NAVSIM's parent table is overwritten by the
    later of them, Q, so the path runs through Q."""
    s, p, q, t = Block("S"), Block("P"), Block("Q"), Block("T")
    for a, b in ((s, p), (s, q), (p, t), (q, t)):
        a.outgoing_edges.append(b)
        b.incoming_edges.append(a)
    assert [b.id for b in block_bfs(s, {"T"}, forward=True, max_depth=30)] == ["S", "Q", "T"]
    # With several copies of a block in a level, the order of last copies decides: S -> {P, Q}, P -> Q, so
    # level 3 = [Q (from P), T (from P), T (from Q)]: T's last writer is Q.
    s2, p2, q2, t2 = Block("S"), Block("P"), Block("Q"), Block("T")
    for a, b in ((s2, p2), (s2, q2), (p2, q2), (p2, t2), (q2, t2)):
        a.outgoing_edges.append(b)
        b.incoming_edges.append(a)
    assert [b.id for b in block_bfs(s2, {"T"}, forward=True, max_depth=30)] == ["S", "Q", "T"]


def test_starting_candidate_counts_every_lane_within_the_bounds():
    """A block whose nearest lane points the wrong way still starts the route if another lane of it is
    within pi/4 and 3 m (NAVSIM tests the bounds per lane, not on the nearest lane only)."""
    block = Block("R")
    wrong_way = Lane("back", (60, 0), (0, 0), block)  # baseline through the ego, heading -x
    right_way = Lane("fwd", (0, 2.5), (60, 2.5), block)  # 2.5 m to the side, heading +x
    block.interior_edges += [wrong_way, right_way]
    other = Block("O")
    other.interior_edges.append(Lane("far", (0, -20), (60, -20), other))
    api = FakeMap([block, other])
    route = correct_route(api, np.array([30.0, 0.0, 0.0]), [other])
    # R is a valid starting candidate, off the route [O]; neither BFS connects them, so the route stays [O].
    assert [b.id for b in route] == ["O"]
    from navsim_io.pdm.route import starting_block

    start, candidates = starting_block(api, np.array([30.0, 0.0, 0.0]), ["O"])
    assert start.id == "R" and [c.id for c in candidates] == ["R"]


def test_unknown_route_block_is_named():
    api, _ = square_loop()
    with pytest.raises(ValueError, match="route roadblock id B9 .*roadblock_ids"):
        load_route_blocks(api, ["B1", "B9"], "tok")
