"""How the synthetic expert slows for a junction turn: it reaches the connector at the speed that holds
TURN_LAT_ACC at the connector's sharpest point, and before it its speed limit grows as a constant deceleration of
APPROACH_DECEL would (v^2 - v_turn^2 = 2 a d), up to the road's limit beyond the 45 m it looks ahead."""

from __future__ import annotations

import numpy as np
import pytest

from navsim_io.synthetic import expert as expert_mod
from navsim_io.synthetic.town import build_town


@pytest.fixture(scope="module")
def approach():
    """An expert on a lane that ends in a right turn at a junction, and the turn connector's start on its path."""
    town = build_town("us-ma-boston", 0)
    lane = next(ln for _, ln in sorted(town.lanes.items()) if not ln.is_connector and ln.length > 60 and
                any(town.lanes[f].turn == "right" for f in ln.successors))
    conn = next(town.lanes[f] for f in lane.successors if town.lanes[f].turn == "right")
    route = [lane.group, conn.group, town.lanes[conn.successors[0]].group]
    ego = expert_mod.Expert(town, np.random.default_rng(0), lane.fid, 5.0, route, 5.0)
    start = ego.path.lane_start[ego.path.lanes.index(conn.fid)]
    end = ego.path.lane_end(ego.path.lanes.index(conn.fid))
    in_turn = (ego.path.s >= start) & (ego.path.s <= end)
    v_turn = float(np.sqrt(expert_mod.TURN_LAT_ACC / np.max(ego.path.kappa[in_turn])))
    return ego, start, v_turn


def test_the_turn_is_entered_at_the_lateral_acceleration_limit(approach):
    ego, start, v_turn = approach
    ego.s = start
    assert ego._turn_speed(30.0) == pytest.approx(v_turn, rel=1e-9)
    assert 2.0 < v_turn < 8.0  # a junction turn of a few metres' radius


@pytest.mark.parametrize("distance", [5.0, 12.0, 25.0, 40.0])
def test_before_the_turn_the_limit_follows_constant_braking_at_approach_decel(approach, distance):
    ego, start, v_turn = approach
    ego.s = start - distance
    v = ego._turn_speed(30.0)
    assert v ** 2 - v_turn ** 2 == pytest.approx(2.0 * expert_mod.APPROACH_DECEL * distance, rel=1e-6)
    assert expert_mod.APPROACH_DECEL == 2.5


def test_beyond_its_horizon_and_below_the_road_limit_the_turn_does_not_matter(approach):
    ego, start, v_turn = approach
    ego.s = start - 46.0
    assert ego._turn_speed(30.0) == 30.0
    ego.s = start - 10.0
    slow = float(np.sqrt(v_turn ** 2 + 2.0 * expert_mod.APPROACH_DECEL * 10.0)) - 0.5
    assert ego._turn_speed(slow) == slow  # the road's own limit is lower: it holds that
