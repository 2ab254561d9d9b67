"""Motion-aware perception options of the TransFuser encoder and what the DeMo planner's score heads read from
them: stacked LiDAR sweeps moved into the current ego frame (lidar_seq_len), the forecast occupancy of the moving
agents at every future pose time (occupancy_forecast), and that forecast read at each waypoint's own time."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from e2e.agents import build_agent
from e2e.agents.demo.planner import forecast_occupancy_along, resolve_planner_config
from e2e.agents.transfuser.agent import transfuser_sensor_config
from e2e.agents.transfuser.features import TransfuserFeatureBuilder, TransfuserTargetBuilder, lidar_feature, \
    occupancy_forecast, sweep_in_current_frame
from e2e.agents.transfuser.loss import occupancy_forecast_loss, transfuser_loss
from e2e.agents.transfuser.model import transfuser_config
from test_demo_agent import CONFIG, ENCODER, _batch

RASTER = {**ENCODER, "lidar_seq_len": 2}  # +-32 m at 1 px/m: row i = x in [i - 32, i - 31), column j = y likewise


def _sweep(*points_xyz) -> np.ndarray:
    rows = np.zeros((6, len(points_xyz)), dtype=np.float32)
    rows[:3] = np.asarray(points_xyz, dtype=np.float32).T
    return rows


def _agent_input(sweeps, poses):
    return SimpleNamespace(lidars=[SimpleNamespace(lidar_pc=s) for s in sweeps],
                           ego_statuses=[SimpleNamespace(ego_pose=np.asarray(p, dtype=np.float32)) for p in poses])


def test_an_earlier_sweep_is_moved_by_its_ego_pose_into_the_current_frame():
    # the ego was 5 m behind and turned by +90 deg: its x axis is the current y axis
    moved = sweep_in_current_frame(_sweep([2.0, 0.0, 1.0], [0.0, 3.0, 1.0]), [-5.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(moved[:3].T, [[-5.0, 2.0, 1.0], [-8.0, 0.0, 1.0]], atol=1e-5)
    current = _sweep([2.0, 0.0, 1.0])
    assert sweep_in_current_frame(current, [0.0, 0.0, 0.0]) is current


def test_stacked_lidar_keeps_the_current_sweep_last_and_compensates_ego_motion():
    config = transfuser_config(RASTER)
    # the same parked car seen from the ego 4 m further back half a second earlier: 14 m ahead then, 10 m now
    earlier, now = _sweep([14.5, 0.5, 1.0]), _sweep([10.5, 0.5, 1.0])
    feature = lidar_feature(_agent_input([now, earlier, now], [[-9, 0, 0], [-4.0, 0.0, 0.0], [0, 0, 0]]), config)
    assert feature.shape == (2, 64, 64)
    assert feature[0].nonzero().tolist() == feature[1].nonzero().tolist() == [[42, 32]]  # both at x = 10.5 m
    single = lidar_feature(_agent_input([earlier, now], [[-4.0, 0.0, 0.0], [0, 0, 0]]), transfuser_config(ENCODER))
    assert torch.equal(single, feature[1:])  # NAVSIM's one-sweep feature is the stack's last channel
    with pytest.raises(ValueError, match="lidar_seq_len = 2 needs 2 history frames"):
        lidar_feature(_agent_input([now], [[0, 0, 0]]), config)
    with pytest.raises(ValueError, match="lidar_pc of the last 2"):
        lidar_feature(_agent_input([None, now], [[-4, 0, 0], [0, 0, 0]]), config)


def test_the_sensor_config_loads_the_sweeps_the_stack_needs():
    assert transfuser_sensor_config(transfuser_config(ENCODER)).lidar_pc == [3]
    assert transfuser_sensor_config(transfuser_config(RASTER)).lidar_pc == [2, 3]
    assert transfuser_sensor_config(transfuser_config({**ENCODER, "latent": True})).lidar_pc is False
    agent = build_agent("demo_e2e", {**CONFIG, "encoder": RASTER})
    assert agent.get_sensor_config().get_sensors_at_iteration(2) == ["lidar_pc"]
    with pytest.raises(ValueError, match="lidar_seq_len = 5 must be 1..4"):
        transfuser_config({**ENCODER, "lidar_seq_len": 5})


def test_the_new_options_leave_the_navsim_cache_keys_alone():
    plain = transfuser_config(ENCODER)
    assert "lidar_seq_len" not in TransfuserFeatureBuilder(plain).cache_key()
    assert "occupancy_forecast" not in TransfuserTargetBuilder(plain).cache_key()
    assert TransfuserFeatureBuilder(transfuser_config(RASTER)).cache_key()["lidar_seq_len"] == 2
    with_forecast = transfuser_config({**ENCODER, "occupancy_forecast": True})
    assert TransfuserTargetBuilder(with_forecast).cache_key()["occupancy_forecast"] is True


def _frame(token, ego_pose, boxes, names):
    annotations = SimpleNamespace(boxes=np.asarray(boxes, dtype=np.float64).reshape(-1, 7), names=list(names))
    return SimpleNamespace(token=token, ego_status=SimpleNamespace(ego_pose=np.asarray(ego_pose, dtype=np.float64)),
                           annotations=annotations)


def test_occupancy_forecast_draws_future_boxes_in_the_current_ego_frame():
    config = transfuser_config({**ENCODER, "num_poses": 2, "occupancy_forecast": True})
    # global frame: the ego starts at (100, 50) heading +y; each future frame's boxes are in that frame's ego frame
    start = [100.0, 50.0, np.pi / 2]
    frames = [_frame("h", start, [], []) for _ in range(4)]
    car = [10.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    frames.append(_frame("f1", [100.0, 55.0, np.pi / 2], [car, [3.0, 0.0, 0.0, 0.5, 0.5, 1.0, 0.0]],
                         ["vehicle", "traffic_cone"]))  # the ego 5 m on, the car 10 m ahead of it, 2 m left
    frames.append(_frame("f2", [99.0, 60.0, np.pi], [[20.5, -3.5, 0.0, 0.4, 0.4, 1.0, 0.0]], ["pedestrian"]))
    scene = SimpleNamespace(frames=frames, scene_metadata=SimpleNamespace(num_history_frames=4, initial_token="s"))
    occupancy = occupancy_forecast(scene, config)
    assert occupancy.shape == (2, 32, 64) and occupancy.dtype == bool
    rows, cols = np.nonzero(occupancy[0])  # the car at x = 15 m, y = 2 m of the current frame, 4 x 2 m
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (13, 17, 33, 35)  # the cone is not an agent
    rows, cols = np.nonzero(occupancy[1])  # f2 heads -x globally: 20.5 m ahead, 3.5 m right: global (78.5, 63.5)
    assert set(rows) == {13} and set(cols) == {53}  # current frame: x = 13.5, y = 21.5 (column 32 + 21)
    frames[5].annotations = None
    with pytest.raises(ValueError, match="future frame f2 has no annotations"):
        occupancy_forecast(scene, config)
    scene.frames = frames[:5]
    with pytest.raises(ValueError, match="needs 2 future frames, the scene has 1"):
        occupancy_forecast(scene, config)


def test_forecast_occupancy_is_read_at_each_waypoints_own_time():
    occupancy = torch.zeros(1, 2, 32, 64)  # 1 m pixels: row 10 = x in [10, 11), column 40 = y in [8, 9)
    occupancy[0, 0, 10, 40] = 0.9  # taken at the first pose time
    occupancy[0, 1, 20, 32] = 0.7  # and another place at the second
    xy = torch.tensor([[[[10.5, 8.5], [10.5, 8.5]], [[20.5, 0.5], [21.5, 1.5]], [[10.5, 11.5], [60.0, 0.0]]]])
    out = forecast_occupancy_along(xy, occupancy, 1.0)
    assert out.shape == (1, 3, 2, 1)
    # mode 0 is there at t0 but not at t1 (the place is free then); mode 1 meets the second at t1 (1 px away,
    # inside the 1.5 m window); mode 2: 3 px from the first is outside the window, and 60 m is off the grid
    np.testing.assert_allclose(out[0, :, :, 0], [[0.9, 0.0], [0.0, 0.7], [0.0, 0.0]], atol=1e-6)


def _train_step(agent, features, targets):
    optimizer = agent.get_optimizers()
    out = agent(features)
    terms = agent.compute_loss_terms(features, targets, out)
    terms["loss"].backward()
    optimizer.step()
    return out, terms


def test_demo_with_motion_perception_trains_and_its_score_heads_read_the_forecast():
    torch.manual_seed(0)
    encoder = {**RASTER, "occupancy_forecast": True}
    planner = {**CONFIG["planner"], "perception_features": True, "perception_occupancy": True}
    agent = build_agent("demo_e2e", {**CONFIG, "encoder": encoder, "planner": planner,
                                     "loss": {**CONFIG["loss"], "occupancy_weight": 2.0}})
    assert agent._planner.hybrid[0].perception_embedding[0].in_features == 9
    features, targets = _batch()
    features["lidar_feature"] = torch.rand(2, 2, 64, 64)
    targets["bev_occupancy"] = torch.rand(2, 8, 32, 64) > 0.9
    read = {}
    agent._transfuser_model._occupancy_head.register_forward_hook(lambda m, i, o: read.update(rows=i[0].shape[2]))
    out, terms = _train_step(agent, features, targets)
    assert out["bev_occupancy"].shape == (2, 8, 32, 64) and torch.isfinite(terms["loss"])
    # the head reads the feature rows ahead of the ego (x >= 0) whatever the semantic head's layout (NAVSIM's here)
    assert agent.config["encoder"]["bev_semantic_layout"] == "navsim"
    assert 2 * read["rows"] == agent._transfuser_model(features)["bev_feature_map"].shape[2]
    head = agent._transfuser_model._occupancy_head[2].weight
    assert head.grad is not None and head.grad.abs().sum() > 0
    assert terms["occupancy"] > 0
    with torch.no_grad():
        encoded = agent._transfuser_model(features)
        seen = agent._planner(encoded, features["status_feature"])["selection_scores"]
        encoded["bev_occupancy"] = torch.full_like(encoded["bev_occupancy"], -20.0)
        free = agent._planner(encoded, features["status_feature"])["selection_scores"]
        assert not torch.allclose(seen, free)  # the same encoding; only the forecast the heads read differs
        del encoded["bev_occupancy"]
        with pytest.raises(KeyError, match="occupancy_forecast"):
            agent._planner(encoded, features["status_feature"])


def test_transfuser_trains_the_occupancy_forecast_with_its_weight():
    torch.manual_seed(0)
    agent = build_agent("transfuser", {**ENCODER, "occupancy_forecast": True, "occupancy_weight": 3.0})
    features, targets = _batch()
    targets["bev_occupancy"] = torch.zeros(2, 8, 32, 64, dtype=torch.bool)
    out = agent(features)
    assert out["bev_occupancy"].shape == (2, 8, 32, 64)
    loss = agent.compute_loss(features, targets, out)
    plain = transfuser_loss(targets, out, build_agent("transfuser", ENCODER).config)["loss"]
    occupancy = occupancy_forecast_loss(targets, out)
    assert occupancy > 0 and loss.item() == pytest.approx(plain.item() + 3.0 * occupancy.item(), rel=1e-5)


def test_occupancy_forecast_needs_a_target_covering_the_area_ahead():
    with pytest.raises(ValueError, match="occupancy_forecast .* needs the BEV target to cover"):
        transfuser_config({**ENCODER, "occupancy_forecast": True, "bev_pixel_height": 16})


def test_perception_occupancy_needs_the_encoders_forecast():
    with pytest.raises(ValueError, match="perception_features"):
        resolve_planner_config({"perception_occupancy": True})
    planner = {**CONFIG["planner"], "perception_features": True, "perception_occupancy": True}
    with pytest.raises(ValueError, match="encoder.occupancy_forecast"):
        build_agent("demo_e2e", {**CONFIG, "planner": planner})
