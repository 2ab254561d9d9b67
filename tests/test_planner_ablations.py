"""The ablation switches of the DeMo planner and the aligned BEV semantic layout: each switch builds, trains one
step and changes the module list as its name says."""

import pytest
import torch

from e2e.agents import build_agent
from e2e.agents.demo.planner import lidar_occupancy_along, perception_along, resolve_planner_config
from e2e.agents.transfuser.model import semantic_head_input, transfuser_config
from test_demo_agent import CONFIG, ENCODER, _batch


def _modules(agent) -> set[str]:
    return {name for name, _ in agent._planner.named_modules()}


def _train_one_step(planner_overrides: dict, encoder_overrides: dict | None = None):
    torch.manual_seed(0)
    config = {**CONFIG, "planner": {**CONFIG["planner"], **planner_overrides},
              "encoder": {**ENCODER, **(encoder_overrides or {})}}
    agent = build_agent("demo_e2e", config)
    if config["planner"].get("mode_anchors"):
        agent.set_anchors(torch.randn(3, 8, 3))
    features, targets = _batch()
    if config["planner"].get("pdm_scoring", "off") != "off":
        targets["anchor_scores"] = torch.rand(2, 3, 7)
    optimizer = agent.get_optimizers()
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    out = agent(features)
    terms = agent.compute_loss_terms(features, targets, out)
    terms["loss"].backward()
    optimizer.step()
    assert torch.isfinite(terms["loss"])
    assert any(not torch.equal(before[k], v) for k, v in agent.state_dict().items())
    return agent, out, terms


PAPER = _modules(_train_one_step({})[0])


@pytest.mark.parametrize("overrides, gone, added", [
    ({"state_queries": False}, {"state_cross", "state_mamba", "state_head"}, set()),
    ({"mode_queries": False}, {"mode_cross", "mode_self", "mode_head", "mode_score_head"}, set()),
    ({"temporal_mixer": "attention"}, {"state_mamba", "hybrid.0.temporal_mamba"},
     {"state_attention", "hybrid.0.temporal_attention"}),
    ({"deformable_attention": False}, {"hybrid.0.deform", "bev_token_proj", "bev_fpn_proj", "bev_norm"}, set()),
    ({"hybrid_layers": 1}, {"hybrid.1"}, set()),
    ({"mode_anchors": True}, set(), {"anchor_encoder"}),
    ({"mode_anchors": True, "pdm_scoring": "v1.1", "pdm_targets": "anchors"}, set(),
     {"anchor_encoder", "hybrid.0.pdm_head"}),
    ({"perception_features": True}, set(), {"hybrid.0.perception_embedding", "hybrid.1.perception_embedding"}),
])
def test_each_switch_trains_and_changes_the_modules_it_names(overrides, gone, added):
    agent, out, terms = _train_one_step(overrides)
    modules = _modules(agent)
    assert gone <= PAPER and not gone & modules
    assert added <= modules and not added & PAPER
    assert out["trajectory"].shape == (2, 8, 3)
    if overrides.get("state_queries") is False:
        assert "ts_trajectory" not in out and "ts" not in terms
    if overrides.get("mode_queries") is False:
        assert "m_trajectories" not in out and "mode_reg" not in terms


def test_state_and_mode_queries_cannot_both_be_off():
    with pytest.raises(ValueError, match="cannot both be false"):
        build_agent("demo_e2e", {**CONFIG, "planner": {**CONFIG["planner"], "state_queries": False,
                                                        "mode_queries": False}})


def test_unknown_temporal_mixer_is_named():
    with pytest.raises(ValueError, match="temporal_mixer"):
        build_agent("demo_e2e", {**CONFIG, "planner": {**CONFIG["planner"], "temporal_mixer": "lstm"}})


def test_aligned_semantic_head_reads_the_rows_ahead_of_the_ego():
    config = transfuser_config({**ENCODER, "bev_semantic_layout": "aligned"})  # LiDAR +-32 m, target 32 x 64 m
    feature_map = torch.arange(64.0).view(1, 1, 64, 1).expand(1, 2, 64, 3)  # row i holds i
    ahead = semantic_head_input(feature_map, config)
    assert ahead.shape == (1, 2, 32, 3) and ahead[0, 0, 0, 0].item() == 32.0  # first row: x = 0 m
    assert semantic_head_input(feature_map, transfuser_config(ENCODER)) is feature_map  # NAVSIM: the whole map
    _train_one_step({}, {"bev_semantic_layout": "aligned"})


def test_aligned_layout_needs_a_target_covering_the_area_ahead():
    with pytest.raises(ValueError, match="aligned"):
        transfuser_config({**ENCODER, "bev_semantic_layout": "aligned", "bev_pixel_height": 16})
    with pytest.raises(ValueError, match="bev_semantic_layout"):
        transfuser_config({**ENCODER, "bev_semantic_layout": "rotated"})


def test_perception_along_the_waypoints_reads_the_semantic_map_and_the_nearest_detection():
    semantic = torch.zeros(1, 7, 32, 64)
    semantic[0, 3, 10, 40] = 1.0  # 1 m pixels: row 10 = x in [10, 11), column 40 = y in [8, 9)
    xy = torch.tensor([[[[10.5, 8.5], [10.5, -8.5], [40.0, 0.0]]]])  # (B=1, K=1, T=3, 2)
    agents = torch.tensor([[[13.5, 12.5, 0.0, 4.0, 2.0], [10.5, -8.5, 0.0, 4.0, 2.0]]])
    probs = torch.tensor([[1.0, 0.25]])  # the second detection sits on waypoint 1 but is unlikely
    out = perception_along(xy, {"semantic": semantic, "pixel_size": 1.0, "agents": agents, "agent_probs": probs})
    assert out.shape == (1, 1, 3, 8)
    assert out[0, 0, :, 3].tolist() == pytest.approx([1.0, 0.0, 0.0])  # the class at its pixel; 40 m: off the map
    assert out[0, 0, :, :7].sum(-1)[1:].tolist() == pytest.approx([0.0, 0.0])
    # distance to the nearest agent + 20 m x (1 - p), clipped at 20 m, / 20
    assert (out[0, 0, :, 7] * 20).tolist() == pytest.approx([5.0, 15.0, 20.0])


def test_lidar_occupancy_along_the_waypoints_reads_the_raster_where_they_are():
    lidar = torch.zeros(1, 1, 64, 64)  # +-32 m at 1 m per pixel: row 42 = x in [10, 11), column 27 = y in [-5, -4)
    lidar[0, 0, 42, 27] = 0.6
    xy = torch.tensor([[[[10.5, -4.5], [12.5, -4.5], [13.5, -4.5], [10.5, 4.5], [40.0, 0.0]]]])
    out = lidar_occupancy_along(xy, lidar, 32.0)
    assert out.shape == (1, 1, 5, 1)
    # the pixel itself, 2 pixels away (inside the 1.5 m -> 2 px window), 3 away, the mirror side, off the raster
    assert out[0, 0, :, 0].tolist() == pytest.approx([0.6, 0.6, 0.0, 0.0, 0.0])
    ground_plane = torch.cat([torch.ones(1, 1, 64, 64), lidar], dim=1)  # [below, above]: the last channel counts
    assert lidar_occupancy_along(xy, ground_plane, 32.0)[0, 0, :, 0].tolist() == pytest.approx(out[0, 0, :, 0].tolist())


def test_lidar_perception_widens_the_score_heads_input_and_trains():
    agent, out, _ = _train_one_step({"perception_features": True, "perception_lidar": True})
    assert agent._planner.hybrid[0].perception_embedding[0].in_features == 9
    features, _ = _batch()
    with torch.no_grad():
        encoded = agent._transfuser_model(features)
        seen = agent._planner(encoded, features["status_feature"], features["lidar_feature"])["selection_scores"]
        empty = agent._planner(encoded, features["status_feature"],
                               torch.zeros_like(features["lidar_feature"]))["selection_scores"]
    assert not torch.allclose(seen, empty)  # the same encoding, only the raster the heads read differs
    with pytest.raises(KeyError, match="perception_lidar"):
        agent._planner(encoded, features["status_feature"])
    with pytest.raises(ValueError, match="perception_features"):
        resolve_planner_config({"perception_lidar": True})
    with pytest.raises(ValueError, match="square"):
        build_agent("demo_e2e", {**CONFIG, "planner": {**CONFIG["planner"], "perception_features": True,
                                                        "perception_lidar": True},
                                 "encoder": {**ENCODER, "lidar_min_x": 0.0}})


def test_pdm_scoring_off_may_come_as_yaml_false():
    assert resolve_planner_config({"pdm_scoring": False})["pdm_scoring"] == "off"  # `pdm_scoring=off` on the CLI
    with pytest.raises(ValueError, match="pdm_scoring"):
        resolve_planner_config({"pdm_scoring": True})
