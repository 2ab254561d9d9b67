"""Unit tests of the PDM evaluator's pieces against hand-computed values."""

import json

import numpy as np
import pytest
import shapely

from navsim_io.pdm import bicycle, ego, metrics
from navsim_io.pdm.comfort import comfort_checks
from navsim_io.pdm.drivable_map import DrivableMap
from navsim_io.pdm.observation import interpolate_observation
from navsim_io.pdm.scenario import ScenarioError, load_scenario, parse_scenario
from navsim_io.pdm.scorer import score_proposals
from navsim_io.pdm.simulation import simulate
from navsim_io.pdm.tracker import fit_velocity_curvature_profiles, lqr_command, tracking_targets
from navsim_io.pdm.world import AgentTracks, MapPolygon, PDMWorld


def _state(x=0.0, y=0.0, heading=0.0, v=0.0, a=0.0, steering=0.0):
    s = np.zeros(11)
    s[[0, 1, 2, 3, 5, 7]] = [x, y, heading, v, a, steering]
    return s


def _command(reference, state, index=0):
    velocity, curvature = fit_velocity_curvature_profiles(reference)
    v_ref, windows = tracking_targets(velocity, curvature)
    return lqr_command(state, reference[0, index], v_ref[0, index], windows[0, index], 0.1)


def test_lqr_longitudinal_step_hand_computed():
    # Reference: straight line at 10 m/s -> fitted velocity profile is exactly 10 m/s, curvature 0.
    reference = np.zeros((1, 41, 3))
    reference[0, :, 0] = np.arange(41) * 1.0
    velocity, curvature = fit_velocity_curvature_profiles(reference)
    np.testing.assert_allclose(velocity, 10.0, atol=1e-9)
    np.testing.assert_allclose(curvature, 0.0, atol=1e-12)
    accel, steering_rate = _command(reference, _state(v=8.0))
    assert accel == pytest.approx(-(10.0 / 11.0) * (8.0 - 10.0))  # a = -B q (v - v_ref) / (B^2 q + r), B = 1
    assert steering_rate == pytest.approx(0.0, abs=1e-12)
    # Near standstill the proportional stopping controller takes over: a = -0.5 (v - v_ref), no steering.
    accel, steering_rate = _command(np.zeros((1, 41, 3)), _state(v=0.1))
    assert accel == pytest.approx(-0.05) and steering_rate == 0.0


def test_lqr_velocity_fit_penalises_accelerations_as_coded():
    # nuPlan's banded matrix overwrites its +1 band: a constant 2 m/s^2 ramp is NOT fitted exactly.
    t = np.arange(41) * 0.1
    reference = np.zeros((1, 41, 3))
    reference[0, :, 0] = 5.0 * t + t**2
    velocity, _ = fit_velocity_curvature_profiles(reference)
    exact = 5.0 + 2.0 * (np.arange(40) + 0.5) * 0.1
    assert np.abs(velocity[0] - exact).max() > 1e-3


def test_lqr_lateral_step_matches_matrix_composition():
    reference = np.zeros((1, 41, 3))
    reference[0, :, 0] = np.arange(41) * 1.0
    state = _state(y=0.5, v=10.0, steering=0.02)
    accel, steering_rate = _command(reference, state)
    # Hand composition of the 10 Euler steps of (e, psi, delta) as NAVSIM does, with 3x3 matrices.
    dt, wheel_base = 0.1, ego.WHEEL_BASE
    a_mat, b_vec = np.eye(3), np.zeros(3)
    for k in range(10):
        v = 10.0 + k * dt * accel
        step = np.array([[1, v * dt, 0], [0, 1, v * dt / wheel_base], [0, 0, 1]])
        a_mat, b_vec = step @ a_mat, step @ b_vec + np.array([0, 0, dt])
    z = a_mat @ np.array([0.5, 0.0, 0.02])
    q = np.array([1.0, 10.0, 0.0])
    expected = -(b_vec * q) @ z / ((b_vec * q) @ b_vec + 1.0)
    assert steering_rate == pytest.approx(expected, rel=1e-12)
    assert expected < 0  # ego is left of the reference: steer right


def test_bicycle_step_hand_computed():
    state = _state(v=10.0, steering=0.1)
    out = bicycle.propagate(state[None], np.array([1.0]), np.array([0.5]), 0.1)[0]
    new_accel = 0.1 / 0.3 * 1.0
    new_steering = 0.1 + 0.1 / 0.15 * (0.1 * 0.5)
    assert out[0] == pytest.approx(1.0) and out[1] == pytest.approx(0.0)
    assert out[2] == pytest.approx(10.0 * np.tan(0.1) / 3.089 * 0.1)  # previous speed and steering
    assert out[3] == pytest.approx(10.0 + 0.1 * new_accel)
    assert out[4] == 0.0 and out[6] == 0.0  # no lateral velocity / acceleration after t = 0
    assert out[5] == pytest.approx(new_accel)
    assert out[7] == pytest.approx(new_steering)
    assert out[8] == pytest.approx((new_steering - 0.1) / 0.1)
    yaw_rate = out[3] * np.tan(new_steering) / 3.089
    assert out[9] == pytest.approx(yaw_rate) and out[10] == pytest.approx(yaw_rate / 0.1)


def test_simulation_tracks_constant_speed_exactly():
    reference = np.zeros((2, 41, 3))
    reference[:, :, 0] = np.arange(41) * 1.0
    states = simulate(reference, _state(v=10.0))
    np.testing.assert_allclose(states[:, -1, 0], 40.0, atol=1e-9)
    np.testing.assert_allclose(states[:, :, 3], 10.0, atol=1e-9)


def _tracks(entries, frames=11):
    """entries: token -> (type, {frame: (x, y, heading, length, width, vx, vy)})."""
    n = len(entries)
    boxes, vel, present = np.zeros((frames, n, 6)), np.zeros((frames, n, 2)), np.zeros((frames, n), bool)
    for i, (_, (_, samples)) in enumerate(entries.items()):
        for k, (x, y, h, length, width, vx, vy) in samples.items():
            boxes[k, i] = [x, y, h, length, width, 1.5]
            vel[k, i] = [vx, vy]
            present[k, i] = True
    return AgentTracks(list(entries), [t for t, _ in entries.values()], boxes, vel, present)


def test_interpolation_single_sighting_span_and_heading_unwrap():
    tracks = _tracks({
        "once": ("vehicle", {7: (30.0, 0.0, 0.0, 4.0, 2.0, 3.0, 0.0)}),  # seen only at t = 3.5 s
        "span": ("vehicle", {1: (0.0, 0.0, np.pi - 0.1, 4.0, 2.0, 1.0, 0.0),
                             3: (2.0, 4.0, -np.pi + 0.1, 5.0, 3.0, 3.0, 2.0)}),  # t = 0.5 .. 1.5 s
        "cone": ("traffic_cone", {0: (5.0, 5.0, 0.0, 0.5, 0.5, 9.0, 9.0), 1: (5.0, 5.0, 0.0, 0.5, 0.5, 9.0, 9.0)}),
    })
    obs = interpolate_observation(tracks, 5.0)
    assert obs.num_steps == 51
    once, span, cone = 0, 1, 2
    assert obs.present[:, once].all()  # single sighting: present and frozen at every step, from t = 0
    np.testing.assert_allclose(obs.boxes[:, once, 0], 30.0)
    # Present only within its first..last sighting (0.5 .. 1.5 s): never extrapolated.
    assert list(np.flatnonzero(obs.present[:, span])) == list(range(5, 16))
    k = 10  # t = 1.0 s: halfway between the sightings (linear, gap bridged)
    assert obs.boxes[k, span, 0] == pytest.approx(1.0) and obs.boxes[k, span, 1] == pytest.approx(2.0)
    assert abs(obs.boxes[k, span, 2]) == pytest.approx(np.pi)  # through +-pi, not through 0
    assert obs.boxes[k, span, 3] == 4.0 and obs.boxes[k, span, 4] == 2.0  # size of the first sighting
    assert obs.first_speed[span] == pytest.approx(1.0)
    assert obs.first_speed[cone] == 0.0 and not obs.is_agent[cone]  # static objects carry no velocity
    v2 = interpolate_observation(tracks, 4.0)
    assert v2.num_steps == 41


def test_interpolation_bridges_gaps_between_sightings_and_keeps_tracks_apart():
    tracks = _tracks({
        "gap": ("vehicle", {0: (0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0), 3: (6.0, 3.0, 0.3, 4.0, 2.0, 4.0, 0.0),
                            4: (8.0, 3.0, 0.3, 4.0, 2.0, 4.0, 0.0)}),  # unseen at 0.5 s and 1.0 s
        "late": ("bicycle", {6: (50.0, 1.0, 1.0, 2.0, 1.0, 1.0, 1.0), 8: (51.0, 2.0, 1.2, 2.0, 1.0, 1.0, 1.0)}),
        "never": ("vehicle", {}),
    })
    obs = interpolate_observation(tracks, 5.0)
    assert obs.tokens == ["gap", "late"]  # a track never seen in the horizon is dropped
    gap, late = 0, 1
    assert list(np.flatnonzero(obs.present[:, gap])) == list(range(0, 21))  # 0 .. 2.0 s, through the gap
    np.testing.assert_allclose(obs.boxes[[0, 5, 10, 15, 20], gap, 0], [0.0, 2.0, 4.0, 6.0, 8.0], atol=1e-12)
    np.testing.assert_allclose(obs.boxes[5, gap, 1], 1.0, atol=1e-12)  # a third of the way from y 0 to 3
    assert list(np.flatnonzero(obs.present[:, late])) == list(range(30, 41))  # 3.0 .. 4.0 s only
    np.testing.assert_allclose(obs.boxes[35, late, :3], [50.5, 1.5, 1.1], atol=1e-12)
    assert obs.first_speed[late] == pytest.approx(np.sqrt(2.0))  # its first 10 Hz appearance (t = 3.0 s)


def _world(agents=None, polygons=None, **kw):
    polygons = polygons if polygons is not None else [
        MapPolygon("rb", "roadblock", shapely.box(-50, -1.75, 150, 5.25)),
        MapPolygon("lane_0", "lane", shapely.box(-50, -1.75, 150, 1.75)),
        MapPolygon("lane_1", "lane", shapely.box(-50, 1.75, 150, 5.25)),
    ]
    centerline = np.stack([np.arange(-50, 151, 1.0), np.zeros(201), np.zeros(201)], axis=-1)
    return PDMWorld("test", _state(v=kw.pop("v", 10.0)), 0, agents or AgentTracks.empty(), polygons, centerline,
                    ["lane_0", "lane_1"], 10.0, **kw)


def _areas(world, states):
    coords = ego.footprint_coords(states)
    return coords, metrics.ego_areas(states, coords, DrivableMap(world.map_polygons), world.route_lane_ids)


def test_collision_typing():
    # Ego (rear axle at 0, 10 m/s, heading +x) at step 0; objects placed around it.
    states = np.zeros((1, 41, 11))
    states[0, :, 3] = 10.0
    front_x = ego.REAR_AXLE_TO_CENTER + ego.HALF_LENGTH  # 4.049 m
    tracks = _tracks({
        "lead_moving": ("vehicle", {0: (front_x + 1.9, 0.0, 0.0, 4.0, 2.0, 5.0, 0.0)}),
        "cone": ("traffic_cone", {0: (1.0, 1.3, 0.0, 0.5, 0.5, 0.0, 0.0)}),
        "rear": ("vehicle", {0: (-ego.REAR_LENGTH - 1.9, 0.0, 0.0, 4.0, 2.0, 12.0, 0.0)}),
        "side": ("vehicle", {0: (1.0, -2.0, 0.0, 4.0, 2.0, 10.0, 0.0)}),
    })
    obs = interpolate_observation(tracks, 5.0)
    world = _world(tracks)
    coords, areas = _areas(world, states)

    def nc(keep):
        return metrics.no_at_fault_collisions(states, coords, obs.without(~np.isin(obs.tokens, keep)), areas)

    assert nc(["lead_moving"])[0][0] == 0.0  # ACTIVE_FRONT with an agent
    assert nc(["lead_moving"])[1][0] == 0.0  # at step 0
    assert nc(["cone"])[0][0] == 0.5  # static object: STOPPED_TRACK, not an agent -> 0.5
    assert nc(["rear"])[0][0] == 1.0  # ACTIVE_REAR: not at fault
    assert nc(["side"])[0][0] == 1.0  # lateral while in a single lane: not at fault
    # Same lateral contact while straddling two lanes is at fault.
    shifted = states.copy()
    shifted[0, :, 1] = 1.75
    coords_s, areas_s = _areas(world, shifted)
    assert areas_s.multiple_lanes[0, 0]
    side = obs.without(~np.isin(obs.tokens, ["side"]))
    side.boxes[..., 1] += 1.75
    side.corners[..., 1] += 1.75
    assert metrics.no_at_fault_collisions(shifted, coords_s, side, areas_s)[0][0] == 0.0
    # A stopped ego is never at fault.
    stopped = states.copy()
    stopped[0, :, 3] = 0.0
    assert metrics.no_at_fault_collisions(stopped, coords, obs, areas)[0][0] == 1.0


def test_ego_progress_masking_and_threshold():
    raw = np.array([20.0, 20.0, 3.0])
    ep = metrics.ego_progress_v11(raw, np.array([1.0, 0.5, 1.0]), np.full(3, 40.0))
    np.testing.assert_allclose(ep, [0.5, 0.25, 3.0 / 40.0])  # NC 0.5 halves the numerator
    # Below 5 m of best masked progress: 1, or 0 where a multiplier is 0.
    np.testing.assert_allclose(metrics.ego_progress_v11(np.array([3.0, 3.0]), np.array([1.0, 0.0]),
                                                        np.full(2, 4.0)), [1.0, 0.0])
    # Out-progressing the reference gives exactly 1.
    assert metrics.ego_progress_v11(np.array([50.0]), np.ones(1), np.array([40.0]))[0] == 1.0
    # v2: unmasked numerator over the best masked progress, clipped; all 1 below the threshold.
    np.testing.assert_allclose(metrics.ego_progress_v2(np.array([20.0, 50.0]), np.array([0.0, 0.0]),
                                                       np.full(2, 40.0)), [0.5, 1.0])
    assert metrics.ego_progress_v2(np.array([20.0]), np.zeros(1), np.array([4.0]))[0] == 1.0


def test_comfort_bounds_are_strict():
    def states_with(acc_x=0.0, yaw_rate=0.0):
        s = np.zeros((1, 41, 11))
        s[0, :, 5] = acc_x
        s[0, :, 2] = yaw_rate * np.arange(41) * 0.1
        return s

    assert comfort_checks(states_with(acc_x=2.39))[0].all()
    assert not comfort_checks(states_with(acc_x=2.41))[0, 0]
    assert not comfort_checks(states_with(acc_x=2.40))[0, 0]  # strict bound
    assert comfort_checks(states_with(acc_x=-4.04))[0, 0] and not comfort_checks(states_with(acc_x=-4.05))[0, 0]
    assert comfort_checks(states_with(yaw_rate=0.94))[0, 5] and not comfort_checks(states_with(yaw_rate=0.96))[0, 5]
    # Longitudinal jerk of an acceleration ramp is about its slope (+-5 % from the even-window-8 half-sample
    # offset of SciPy's Savitzky-Golay, a quirk NAVSIM inherits): 3 m/s^3 passes, 5 m/s^3 fails (bound 4.13).
    def ramp(slope):
        s = states_with()
        s[0, :, 5] = slope * (np.arange(41) * 0.1 - 2.0) * 0.25
        return comfort_checks(s)[0]
    assert ramp(3.0 * 4)[3] and not ramp(5.0 * 4)[3]


def test_drivable_area_is_strict_and_lanes_are_not_drivable():
    world = _world(polygons=[MapPolygon("lane_only", "lane", shapely.box(-50, -5, 150, 5))])
    states = np.zeros((1, 41, 11))
    _, areas = _areas(world, states)
    assert areas.non_drivable.all()  # lane polygons alone are not drivable area


def test_score_proposals_batch_equals_single_and_rejects_bad_input():
    tracks = _tracks({"lead": ("vehicle", {k: (30.0 + 2.5 * k, 0.0, 0.0, 4.5, 2.0, 5.0, 0.0) for k in range(11)})})
    world = _world(tracks, reference_poses=np.stack([np.arange(51) * 0.9, np.zeros(51), np.zeros(51)], -1),
                   reference_times_s=np.arange(51) * 0.1)
    speeds = np.array([4.0, 8.0, 12.0])
    proposals = np.zeros((3, 8, 3))
    proposals[:, :, 0] = speeds[:, None] * (np.arange(8) + 1) * 0.5
    batch = score_proposals(world, proposals, "v1.1")
    for i in range(3):
        single = score_proposals(world, proposals[i:i + 1], "v1.1")[0]
        assert single.keys() == batch[i].keys()
        for key, value in single.items():  # batched LAPACK calls may differ in the last bits only
            assert value == pytest.approx(batch[i][key], abs=1e-9) if value is not None else batch[i][key] is None
    assert batch[0]["ego_progress"] < batch[1]["ego_progress"] <= 1.0
    with pytest.raises(ValueError, match="non-finite"):
        score_proposals(world, np.full((1, 8, 3), np.nan))
    with pytest.raises(ValueError, match="shape"):
        score_proposals(world, np.zeros((1, 8, 2)))
    with pytest.raises(ValueError, match="metric"):
        score_proposals(world, proposals, "v3")


def test_scenario_errors_name_file_and_field(tmp_path):
    good = json.loads(open("tests/data/scenarios/h1_straight_constant_speed.json").read())
    bad = dict(good, candidate=[[0, 0]] * 8)
    with pytest.raises(ScenarioError, match=r"bad\.json: field 'candidate'"):
        parse_scenario(bad, tmp_path / "bad.json")
    bad = dict(good, agents=[{"token": "a", "type": "spaceship", "states": [[0, 0, 0, 0, 4, 2, 1, 0, 0]]}])
    with pytest.raises(ScenarioError, match=r"agents\[0\]\.type"):
        parse_scenario(bad, tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ScenarioError, match="broken.json: not valid JSON"):
        load_scenario(tmp_path / "broken.json")


def test_path_interpolation_kernel_equals_numpy_interp_bit_for_bit():
    # PDM-Closed's compiled interpolation must give np.interp's exact bits (clip to [1e-5, length], repeated
    # arc lengths from duplicated centerline points, both ends), or the reference trajectories would drift.
    from navsim_io.geometry import wrap_angle
    from navsim_io.pdm.closed_planner import Path

    rng = np.random.default_rng(3)
    poses = np.cumsum(rng.uniform(0.0, 1.0, (60, 3)), axis=0)
    poses[10] = poses[9]  # a zero-length segment
    path = Path(poses)
    distances = np.concatenate([rng.uniform(-1.0, path.length + 1.0, 500), path.progress, [0.0, 1e-5, path.length]])
    clipped = np.clip(distances, 1e-5, path.length)
    expected = np.stack([np.interp(clipped, path.progress, path.poses[:, i]) for i in range(3)], axis=-1)
    expected[:, 2] = wrap_angle(expected[:, 2])
    np.testing.assert_array_equal(path.interpolate(distances), expected)
    assert path.interpolate(np.full((2, 3), 4.0)).shape == (2, 3, 3)


def test_drivable_map_covered_equals_any_contains():
    polygons = [MapPolygon("a", "roadblock", shapely.box(0, 0, 10, 10)),
                MapPolygon("b", "roadblock", shapely.box(5, 5, 20, 20)),
                MapPolygon("c", "lane", shapely.box(0, 0, 30, 2))]
    dmap = DrivableMap(polygons)
    points = np.random.default_rng(0).uniform(-2.0, 22.0, (7, 30, 2))
    points[0, 0] = (10.0, 3.0)  # on a's boundary, outside b: not covered (strict interior)
    for mask in (dmap.drivable, dmap.lanes, np.ones(3, bool)):
        np.testing.assert_array_equal(dmap.covered(points, mask), dmap.contains(points, mask)[..., mask].any(-1))
    assert not dmap.covered(points, dmap.drivable)[0, 0]


def test_observation_kernel_equals_numpy_interp_over_each_tracks_sightings_bit_for_bit():
    # The compiled 10 Hz interpolation must give np.interp's bits over a track's own sightings (headings
    # np.unwrap'ped over them), present exactly from its first to its last sighting.
    from navsim_io.geometry import box_corners, wrap_angle

    rng = np.random.default_rng(5)
    frames, n = 11, 40
    present = rng.random((frames, n)) < 0.5
    present[:, 0] = [True] * 2 + [False] * 9  # plus tracks seen twice and seen once
    present[:, 1] = [False] * 10 + [True]
    boxes = np.concatenate([rng.normal(0.0, 20.0, (frames, n, 2)), rng.uniform(-4.0, 4.0, (frames, n, 1)),
                            rng.uniform(1.0, 5.0, (frames, n, 3))], axis=-1)
    types = list(rng.choice(["vehicle", "pedestrian", "traffic_cone"], n))
    tracks = AgentTracks([f"t{i}" for i in range(n)], types, boxes, rng.normal(0.0, 5.0, (frames, n, 2)), present)
    obs = interpolate_observation(tracks, 5.0)
    step_t, sighting_t = np.arange(51.0) * 0.1, np.arange(11.0) * 0.5
    kept = [i for i in range(n) if present[:, i].any()]
    assert obs.tokens == [f"t{i}" for i in kept]
    for j, i in enumerate(kept):
        sightings = np.flatnonzero(present[:, i])
        if len(sightings) == 1:
            assert obs.present[:, j].all() and (obs.boxes[:, j] == boxes[sightings[0], i, :5]).all()
            continue
        ts = sighting_t[sightings]
        inside = (step_t >= ts[0]) & (step_t <= ts[-1])
        np.testing.assert_array_equal(obs.present[:, j], inside)
        heading = np.unwrap(boxes[sightings, i, 2])
        for column, values in ((0, boxes[sightings, i, 0]), (1, boxes[sightings, i, 1]), (2, heading)):
            expected = np.interp(step_t[inside], ts, values)
            np.testing.assert_array_equal(obs.boxes[inside, j, column], wrap_angle(expected) if column == 2 else
                                          expected)
        assert (obs.boxes[~inside, j] == 0.0).all() and (obs.boxes[inside, j, 3:] == boxes[sightings[0], i, 3:5]).all()
    b = obs.boxes
    np.testing.assert_array_equal(obs.corners, box_corners(b[..., 0], b[..., 1], b[..., 2], b[..., 3], b[..., 4]))


def test_pose_interpolation_kernel_equals_numpy_unwrap_and_lerp_bit_for_bit():
    from navsim_io.geometry import wrap_angle
    from navsim_io.pdm.trajectory import interpolate_states_us

    rng = np.random.default_rng(6)
    times_us = np.cumsum(rng.integers(50_000, 700_000, 9))
    states = rng.normal(0.0, 3.0, (4, 9, 11))
    states[..., 2] = np.cumsum(rng.uniform(-4.0, 4.0, (4, 9)), axis=-1)  # jumps across +-pi
    states[0, 2:5, 2] = (0.0, np.pi, 0.0)  # differences of exactly +-pi: the ambiguous boundary
    sample_us = np.concatenate([[times_us[0]], rng.integers(times_us[0], times_us[-1], 60), [times_us[-1]]])
    hi = np.clip(np.searchsorted(times_us, sample_us, side="right"), 1, len(times_us) - 1)
    frac = (sample_us - times_us[hi - 1]) / (times_us[hi] - times_us[hi - 1])
    values = states.copy()
    values[..., 2] = np.unwrap(states[..., 2], axis=-1)
    expected = values[:, hi - 1] + (values[:, hi] - values[:, hi - 1]) * frac[:, None]
    expected[..., 2] = wrap_angle(expected[..., 2])
    np.testing.assert_array_equal(interpolate_states_us(times_us, states, sample_us), expected)
    np.testing.assert_array_equal(interpolate_states_us(times_us, states[1], sample_us), expected[1])


def test_footprint_corners_equal_geometry_box_corners_bit_for_bit():
    from navsim_io.geometry import box_corners

    states = np.random.default_rng(7).normal(0.0, 10.0, (3, 41, 11))
    x, y, heading = states[..., 0], states[..., 1], states[..., 2]
    cx, cy = x + ego.REAR_AXLE_TO_CENTER * np.cos(heading), y + ego.REAR_AXLE_TO_CENTER * np.sin(heading)
    coords = ego.footprint_coords(states)
    np.testing.assert_array_equal(coords[..., :4, :], box_corners(cx, cy, heading, ego.LENGTH, ego.WIDTH))
    np.testing.assert_array_equal(coords[..., ego.CENTER, :], np.stack([cx, cy], axis=-1))
