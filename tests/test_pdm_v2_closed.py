"""v2-only metrics (TLC, LK, human filter) and PDM-Closed quirks, against hand-computed values."""

import numpy as np
import pytest
import shapely

from navsim_io.pdm import ego, metrics_v2
from navsim_io.pdm.closed_planner import plan
from navsim_io.pdm.drivable_map import DrivableMap
from navsim_io.pdm.metrics import EgoAreas
from navsim_io.pdm.world import AgentTracks, MapPolygon, PDMWorld


def _world(y0=0.0, red=None, polygons=()):
    state = np.zeros(11)
    state[1], state[3] = y0, 10.0
    base = [MapPolygon("rb", "roadblock", shapely.box(-50, -1.75, 200, 5.25)),
            MapPolygon("lane_0", "lane", shapely.box(-50, -1.75, 200, 1.75))]
    centerline = np.stack([np.arange(-50, 201, 1.0), np.zeros(251), np.zeros(251)], axis=-1)
    return PDMWorld("t", state, 0, AgentTracks.empty(), base + list(polygons), centerline, ["lane_0", "lc"], 10.0,
                    red_light_ids=red or [])


def _coords_along(y, steps=41, speed=10.0):
    states = np.zeros((1, steps, 11))
    states[0, :, 0] = np.arange(steps) * speed * 0.1
    states[0, :, 1] = y
    return ego.footprint_coords(states)


def test_pdm_closed_snaps_start_and_brakes_on_first_step():
    poses, times = plan(_world(y0=0.3), "v1.1")
    assert poses.shape == (51, 3) and times[-1] == pytest.approx(5.0)
    assert poses[0, 1] == pytest.approx(0.0, abs=1e-12) or abs(poses[0, 1]) == pytest.approx(1.0)  # on a path
    assert poses[1, 0] - poses[0, 0] == pytest.approx(1.0)  # x += dt * v0
    assert poses[2, 0] - poses[1, 0] == pytest.approx(0.97)  # v1 = 10 - 0.1 * 3: the all-zero "leader" quirk


def test_traffic_light_compliance_only_while_red():
    connector = MapPolygon("lc", "lane_connector", shapely.box(20, -1.75, 25, 1.75))
    world = _world(red=[["lc"]], polygons=[connector])
    schedule = metrics_v2.red_light_schedule(world, DrivableMap(world.map_polygons), 41)
    assert len(schedule) == 1 and schedule[0][1].all()  # one 2 Hz frame: held for the whole horizon
    assert metrics_v2.traffic_light_compliance(_coords_along(0.0), schedule)[0] == 0.0
    assert metrics_v2.traffic_light_compliance(_coords_along(0.0, speed=1.0), schedule)[0] == 1.0  # never reaches
    # Red only in the first 2 Hz frame (steps 0..4), green afterwards: passing later is compliant.
    later = metrics_v2.red_light_schedule(_world(red=[["lc"], []], polygons=[connector]),
                                          DrivableMap(world.map_polygons), 41)
    assert list(np.flatnonzero(later[0][1])) == [0, 1, 2, 3, 4]
    assert metrics_v2.traffic_light_compliance(_coords_along(0.0), later)[0] == 1.0


def test_lane_keeping_needs_20_consecutive_steps():
    centerline = shapely.linestrings(np.array([[-50.0, 0.0], [200.0, 0.0]]))
    y = np.zeros(41)
    y[5:24] = 0.6  # 19 steps > 0.5 m off the centerline
    coords = ego.footprint_coords(np.stack([np.arange(41.0), y, np.zeros(41)], -1)[None])
    no_intersection = EgoAreas(*(np.zeros((1, 41), bool),) * 5)
    assert metrics_v2.lane_keeping(coords, no_intersection, centerline)[0] == 1.0
    y[24] = 0.6  # 20 consecutive
    coords = ego.footprint_coords(np.stack([np.arange(41.0), y, np.zeros(41)], -1)[None])
    assert metrics_v2.lane_keeping(coords, no_intersection, centerline)[0] == 0.0
    # Steps inside an intersection neither count nor reset the run.
    in_intersection = np.zeros((1, 41), bool)
    in_intersection[0, 10:15] = True
    areas = EgoAreas(*(np.zeros((1, 41), bool),) * 3, in_intersection, np.zeros((1, 41), bool))
    assert metrics_v2.lane_keeping(coords, areas, centerline)[0] == 1.0


def test_human_filter_sets_agent_to_one_where_human_is_zero():
    sub = {"a": np.array([0.0]), "b": np.array([0.5]), "c": np.array([0.0])}
    human = {"a": np.array([0.0]), "b": np.array([0.0]), "c": np.array([0.5])}
    metrics_v2.apply_human_filter(sub, human, ("a", "b", "c"))
    assert sub == {"a": np.array([1.0]), "b": np.array([1.0]), "c": np.array([0.0])}


def _red_connector_world(connector_start_x: float):
    """Straight road along +x, ego at the origin at 8 m/s; the route's lane connector from `connector_start_x`
    to x = 40 is red."""
    from navsim_io.pdm.scenario import parse_scenario

    def box(x0, x1):
        return [[x0, -1.75], [x1, -1.75], [x1, 1.75], [x0, 1.75]]

    data = {
        "ego": {"x": 0.0, "y": 0.0, "heading": 0.0, "vx": 8.0, "vy": 0.0, "ax": 0.0, "ay": 0.0},
        "candidate": [[4.0 * (k + 1), 0.0, 0.0] for k in range(8)],
        "map": {"polygons": [{"id": "rb", "layer": "roadblock", "coords": box(-50.0, 150.0)},
                             {"id": "lane_0", "layer": "lane", "coords": box(-50.0, connector_start_x)},
                             {"id": "lc_1", "layer": "lane_connector", "coords": box(connector_start_x, 40.0)},
                             {"id": "lane_2", "layer": "lane", "coords": box(40.0, 150.0)}],
                "centerline": [[x, 0.0, 0.0] for x in range(-50, 151)],
                "route_lane_ids": ["lane_0", "lc_1", "lane_2"], "speed_limit_mps": 10.0},
        "traffic_lights": [{"lane_connector_id": "lc_1", "status": "RED"}],
    }
    return parse_scenario(data, "red_connector.json", metric="v2").world


def test_pdm_closed_ignores_a_red_light_whose_connector_already_holds_the_ego():
    """NAVSIM puts a red light into collided_track_ids when the ego footprint lies entirely within its lane
    connector at t = 0, and the leading-object search skips those: PDM-Closed drives on instead of braking for
    the light it is already past. With the connector ahead it stops before it. (v1.1's internal scoring, which
    has no traffic-light term: under v2 every proposal already inside a red connector has TLC 0.)"""
    from navsim_io.pdm.closed_planner import plan

    ahead, _ = plan(_red_connector_world(25.0), "v1.1")
    inside, _ = plan(_red_connector_world(-5.0), "v1.1")  # the ego box spans x -1.1 .. 4.05: inside the connector
    assert ahead[-1, 0] + 4.049 < 25.0  # stopped with its front bumper before the connector
    assert inside[-1, 0] > 35.0  # drove on at about the target speed
