import numpy as np
import pytest

from navsim_io.agents_basic import (Agent, ConstantVelocityAgent, HumanAgent, PDMClosedAgent, build_agent,
                                    reference_trajectory, register_agent)
from navsim_io.dataset import LoaderSpec
from navsim_io.scene import AgentInput, EgoStatus, TrajectorySampling
from navsim_io.splits import read_split
from tests.eval_world_fixtures import EGO_SPEED, write_straight_dataset


@pytest.fixture(scope="module")
def loader(tmp_path_factory):
    root = tmp_path_factory.mktemp("straight")
    write_straight_dataset(root)
    data_split, scene_filter = read_split(root / "splits", "navtest")
    return LoaderSpec(root / "navsim_logs" / data_split, root / "sensor_blobs" / data_split, scene_filter,
                      root / "maps").open()


def _input(vx, vy):
    status = EgoStatus(np.zeros(3), np.array([vx, vy], np.float32), np.zeros(2, np.float32), np.array([0, 1, 0, 0]))
    return AgentInput([status, status], [None, None], [None, None])


def test_constant_velocity_uses_the_speed_norm_straight_ahead():
    traj = ConstantVelocityAgent().compute_trajectory(_input(3.0, 4.0))  # |v| = 5 even with lateral velocity
    np.testing.assert_allclose(traj.poses, [[2.5 * (k + 1), 0.0, 0.0] for k in range(8)])
    assert traj.trajectory_sampling.num_poses == 8 and traj.trajectory_sampling.interval_length == 0.5
    dense = ConstantVelocityAgent(TrajectorySampling(num_poses=4, interval_length=0.25))
    np.testing.assert_allclose(dense.compute_trajectory(_input(2.0, 0.0)).poses[:, 0], [0.5, 1.0, 1.5, 2.0])


def test_agents_satisfy_the_protocol_and_declare_privilege():
    agents = [ConstantVelocityAgent(), HumanAgent(), PDMClosedAgent()]
    assert all(isinstance(a, Agent) for a in agents)
    assert [a.requires_scene for a in agents] == [False, True, True]
    assert [a.name() for a in agents] == ["constant_velocity", "human", "pdm_closed"]
    assert all(not any(vars(a.get_sensor_config()).values()) for a in agents)  # no sensors needed
    with pytest.raises(ValueError, match="needs the scene"):
        HumanAgent().compute_trajectory(_input(1.0, 0.0))
    with pytest.raises(ValueError, match="replays the 0.5 s log frames"):
        HumanAgent(TrajectorySampling(num_poses=40, interval_length=0.1))


def test_human_agent_replays_the_logged_future(loader):
    token = loader.tokens[0]
    traj = HumanAgent().compute_trajectory(loader.get_agent_input_from_token(token),
                                           loader.get_scene_from_token(token))
    np.testing.assert_allclose(traj.poses, [[EGO_SPEED * 0.5 * (k + 1), 0.0, 0.0] for k in range(8)], atol=1e-9)


def test_reference_resampling_to_the_output_sampling():
    times = np.arange(51) * 0.1
    ego = np.array([100.0, 50.0, np.pi / 2])  # facing +y: global +y is local +x
    poses = np.stack([np.full(51, 100.0), 50.0 + 2.0 * times, np.full(51, np.pi / 2)], axis=1)
    traj = reference_trajectory(ego, poses, times, TrajectorySampling(time_horizon=4, interval_length=0.5))
    np.testing.assert_allclose(traj.poses, [[1.0 * (k + 1), 0.0, 0.0] for k in range(8)], atol=1e-9)
    with pytest.raises(ValueError, match="covers"):
        reference_trajectory(ego, poses[:20], times[:20], TrajectorySampling(time_horizon=4, interval_length=0.5))


def test_registry_names_and_hook():
    assert isinstance(build_agent("constant_velocity"), ConstantVelocityAgent)
    with pytest.raises(ValueError, match="unknown agent 'nope'.*constant_velocity"):
        build_agent("nope")
    register_agent("cv_fast", lambda: ConstantVelocityAgent(TrajectorySampling(num_poses=8, interval_length=0.1)))
    assert build_agent("cv_fast").compute_trajectory(_input(1.0, 0.0)).poses[-1, 0] == pytest.approx(0.8)


def test_pdm_closed_agent_follows_the_lane_behind_the_lead(loader):
    pytest.importorskip("navsim_io.pdm.closed_planner")
    token = loader.tokens[0]
    traj = PDMClosedAgent().compute_trajectory(loader.get_agent_input_from_token(token),
                                               loader.get_scene_from_token(token))
    poses = traj.poses
    assert poses.shape == (8, 3) and np.all(np.isfinite(poses))
    np.testing.assert_allclose(poses[:, 1:], 0.0, atol=1e-6)  # stays on the straight lane centre
    assert np.all(np.diff(poses[:, 0]) > 0) and poses[-1, 0] < 20.0 + EGO_SPEED * 4.0  # never reaches the lead


def test_stand_still_keeps_the_safety_terms_and_loses_progress():
    """Zero poses on a straight road with nobody around, from 10 m/s: NC, DAC and TTC kept; only the braking
    distance of the simulated ego counts as progress, and the hard stop is not comfortable."""
    from pathlib import Path

    from navsim_io.agents_basic import StandStillAgent
    from navsim_io.pdm.scenario import load_scenario
    from navsim_io.pdm.scorer import score_proposals

    agent = build_agent("stand_still")
    assert isinstance(agent, StandStillAgent) and not agent.requires_scene
    traj = agent.compute_trajectory(_input(7.0, 0.0))
    np.testing.assert_array_equal(traj.poses, np.zeros((8, 3)))
    scenario = load_scenario(Path(__file__).parent / "data" / "scenarios" / "h1_straight_constant_speed.json")
    row = score_proposals(scenario.world, traj.poses[None], "v1.1")[0]
    assert (row["no_at_fault_collisions"], row["drivable_area_compliance"], row["time_to_collision_within_bound"],
            row["comfort"]) == (1.0, 1.0, 1.0, 0.0)
    assert 0.0 < row["ego_progress"] < 0.5  # the simulated ego brakes from its initial speed
    assert row["score"] == pytest.approx((5 * row["ego_progress"] + 5) / 12)
