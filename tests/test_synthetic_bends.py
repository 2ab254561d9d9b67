"""Bends of the synthetic towns (a node where two roads meet): the lanes turning right round a bend keep NAVSIM's
TTC projection (the ego box pushed straight ahead at its speed for up to 0.9 s) off the oncoming lanes, which the
concentric lanes of a tight corner did not. The geometry is what matters: the test drives nothing, it places the
projected box along each inner connector at the expert's turn speed and intersects it with the oncoming lanes."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon

from navsim_io import vehicle
from navsim_io.synthetic import expert, town as town_mod
from navsim_io.synthetic import polyline as pl
from navsim_io.synthetic.town import LOCATIONS, build_town

TTC_SHIFTS_S = (0.0, 0.3, 0.6, 0.9)  # the offsets NAVSIM's TTC projects the ego by
ONCOMING_HALF_WIDTH = 1.0            # a car's half width round the oncoming lane's centreline


def _bends(town):
    """{node: (inner connectors turning right, outer connectors turning left)} of the nodes with two arms whose
    roads meet at more than 35 degrees."""
    out = {}
    for node in {ln.node for ln in town.lanes.values() if ln.is_connector}:
        conns = [ln for ln in town.lanes.values() if ln.is_connector and ln.node == node]
        if len({ln.arm for ln in conns}) != 2:
            continue
        turns = {c.fid: float(np.arctan2(np.sin(d), np.cos(d))) for c in conns
                 for d in [pl.headings(c.centerline)[-1] - pl.headings(c.centerline)[0]]}
        inner = [c for c in conns if turns[c.fid] < -np.radians(35)]
        outer = [c for c in conns if turns[c.fid] > np.radians(35)]
        if inner and outer:
            out[node] = (inner, outer)
    return out


def _box(x, y, heading):
    c, s = np.cos(heading), np.sin(heading)
    half_l, half_w = vehicle.LENGTH / 2, vehicle.WIDTH / 2
    return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy)
                    for dx, dy in ((half_l, half_w), (half_l, -half_w), (-half_l, -half_w), (-half_l, half_w))])


def _projection_hits(inner, outer) -> tuple[int, int]:
    """(projected boxes touching an oncoming lane, boxes tested) for a car on `inner` at its turn speed."""
    oncoming = [LineString(c.centerline).buffer(ONCOMING_HALF_WIDTH) for c in outer]
    heading = pl.headings(inner.centerline)
    kappa = np.abs(np.gradient(np.unwrap(heading), inner.s))
    speed = max(float(np.sqrt(expert.TURN_LAT_ACC / max(kappa.max(), 1e-4))), expert.JUNCTION_MIN_SPEED)
    hits = tested = 0
    for rear, h in zip(inner.centerline[::2], heading[::2]):
        for shift in TTC_SHIFTS_S:
            centre = rear + (vehicle.REAR_AXLE_TO_CENTER + speed * shift) * np.array([np.cos(h), np.sin(h)])
            box = _box(centre[0], centre[1], h)
            tested += 1
            hits += any(box.intersects(lane) for lane in oncoming)
    return hits, tested


def _all_hits() -> tuple[int, int, int]:
    """(projections touching an oncoming lane, projections tested, bends) over the four towns of seed 0."""
    hits = tested = bends = 0
    for location in LOCATIONS:
        town = build_town(location, 0)
        for inner, outer in _bends(town).values():
            bends += 1
            for conn in inner:
                h, t = _projection_hits(conn, outer)
                hits, tested = hits + h, tested + t
    return hits, tested, bends


def test_right_turns_round_a_bend_keep_the_ttc_projection_off_the_oncoming_lanes(monkeypatch):
    hits, tested, bends = _all_hits()
    assert bends >= 8  # the grid corners of the four towns of seed 0
    # concentric lanes round the same corners (the geometry before wide bends)
    with monkeypatch.context() as patch:
        patch.setattr(town_mod, "BEND_SETBACK_EXTRA", 0.0)
        patch.setattr(town_mod, "BEND_OUTER_HANDLE", town_mod.CONNECTOR_HANDLE)
        old_hits, old_tested, _ = _all_hits()
    assert old_hits / old_tested > 0.1  # seed 0: 106 of 924
    assert hits / tested < 0.01          # seed 0: none of 2012


def test_bend_roads_start_further_from_their_node_than_junction_roads():
    town = build_town("us-ma-boston", 0)
    bends = _bends(town)
    assert bends
    for node, (inner, _) in bends.items():
        conn = inner[0]
        start = town.lanes[conn.predecessors[0]].centerline[-1]
        lanes = len(town.groups[town.lanes[conn.predecessors[0]].group].lanes)
        reach = float(np.linalg.norm(start - town.node_xy[node]))
        # the lane end sits setback metres along the road from the node (and up to a few lane widths beside it)
        assert reach > lanes * town.lane_width + 7.0 + town_mod.BEND_SETBACK_EXTRA - 1.0


@pytest.mark.parametrize("location", LOCATIONS)
def test_outer_lanes_hug_their_corner(location):
    """The two directions round a bend part at the apex: from the middle of a right-turning (inner) connector the
    nearest left-turning (outer) one is more than a lane width plus a metre away, where concentric lanes run a
    lane width apart all round."""
    town = build_town(location, 0)
    for node, (inner, outer) in _bends(town).items():
        apex_gap = min(float(LineString(o.centerline).distance(Point(i.centerline[len(i.centerline) // 2])))
                       for o in outer for i in inner)
        assert apex_gap > town.lane_width + 1.0, (location, node, apex_gap)
