"""The dense (CenterNet-style) agent detection head of the TransFuser encoder: its targets, loss and decoding, and
the DeMo planner's collision features read from its detections moved to each waypoint's time."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from e2e.agents import build_agent
from e2e.agents.demo.planner import AGENT_DISTANCE_SCALE, perception_along
from e2e.agents.transfuser.detection import decode_detections, dense_detection_loss, detection_boxes, \
    regression_target, target_heatmap
from e2e.agents.transfuser.features import TransfuserTargetBuilder
from e2e.agents.transfuser.loss import transfuser_loss
from e2e.agents.transfuser.model import transfuser_config
from test_demo_agent import CONFIG, ENCODER, _batch

GRID = {"lidar_min_x": -32.0, "lidar_max_x": 32.0, "lidar_min_y": -32.0, "lidar_max_y": 32.0,
        "dense_detection_targets": 3}  # on a 64 x 64 grid: 1 m cells, row i = x in [i - 32, i - 31)
DETECTING = {**ENCODER, "lidar_seq_len": 2, "dense_detection": True}


def test_the_target_keeps_the_nearest_moving_agents_inside_the_lidar_square_with_their_velocity():
    boxes = np.array([[20.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.1],    # vehicle, 20 m
                      [3.0, 4.0, 0.0, 0.6, 0.6, 1.8, 0.0],     # pedestrian, 5 m
                      [1.0, 0.0, 0.0, 0.5, 0.5, 1.0, 0.0],     # cone: not an agent
                      [40.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],    # vehicle outside the square
                      [-8.0, 6.0, 0.0, 1.8, 0.6, 1.5, 1.0],    # bicycle, 10 m
                      [0.0, -30.0, 0.0, 4.0, 2.0, 1.5, 0.0]])  # vehicle, 30 m: the fourth, one too many
    velocities = np.array([[5.0, 0.0, 0], [0.0, -1.0, 0], [0, 0, 0], [9, 9, 0], [2.0, 2.0, 0], [1, 1, 0]])
    names = ["vehicle", "pedestrian", "traffic_cone", "vehicle", "bicycle", "vehicle"]
    out, valid = detection_boxes(boxes, names, velocities, GRID)
    assert out.shape == (3, 7) and valid.tolist() == [True, True, True]
    np.testing.assert_allclose(out, [[3.0, 4.0, 0.0, 0.6, 0.6, 0.0, -1.0], [-8.0, 6.0, 1.0, 1.8, 0.6, 2.0, 2.0],
                                     [20.0, 0.0, 0.1, 4.0, 2.0, 5.0, 0.0]])
    out, valid = detection_boxes(boxes[:1], names[:1], velocities[:1], GRID)
    assert valid.tolist() == [True, False, False] and not out[1:].any()
    with pytest.raises(ValueError, match="2 boxes but 1 names"):
        detection_boxes(boxes[:2], names[:1], velocities[:2], GRID)


def test_the_heatmap_peaks_at_each_centre_pixel_with_a_gaussian_of_the_box_size():
    boxes = torch.tensor([[[10.3, -5.2, 0.0, 4.5, 3.0, 0, 0], [0.5, 0.5, 0.0, 0.6, 0.6, 0, 0],
                           [50.0, 0.0, 0.0, 4.0, 2.0, 0, 0]]])
    valid = torch.tensor([[True, True, True]])
    heat = target_heatmap(boxes, valid, GRID, (64, 64))[0, 0]
    # the car: row 42 (x in [10, 11)), column 26 (y in [-6, -5)); sigma = 3 m / 4 = 0.75 px
    assert heat[42, 26] == 1.0 and heat[32, 32] == 1.0 and int((heat == 1.0).sum()) == 2  # off the grid: none
    assert heat[42, 27].item() == pytest.approx(math.exp(-1 / (2 * 0.75 ** 2)))
    assert heat[43, 27].item() == pytest.approx(math.exp(-2 / (2 * 0.75 ** 2)))
    assert heat[32, 33].item() == pytest.approx(math.exp(-1 / (2 * 0.5 ** 2)))  # the walker: sigma 0.5 px at least
    assert heat[20, 50] == 0.0
    walker_only = target_heatmap(boxes, torch.tensor([[False, True, False]]), GRID, (64, 64))[0, 0]
    assert (walker_only == 1.0).nonzero().tolist() == [[32, 32]] and walker_only[42, 26] == 0.0


def _perfect(boxes, valid, hw=(64, 64)):
    """The logits and regression maps a perfect head would output for the boxes."""
    logits = torch.logit(target_heatmap(boxes, valid, GRID, hw).clamp(1e-4, 1 - 1e-4))
    regression = torch.zeros(boxes.shape[0], 8, *hw)
    target = regression_target(boxes, GRID, hw)
    for b in range(boxes.shape[0]):
        for k in range(boxes.shape[1]):
            row, col = int((boxes[b, k, 0] + 32) // 1), int((boxes[b, k, 1] + 32) // 1)
            if valid[b, k] and 0 <= row < hw[0] and 0 <= col < hw[1]:
                regression[b, :, row, col] = target[b, k]
    return logits, regression


def test_decoding_a_perfect_prediction_recovers_the_boxes_and_velocities():
    boxes = torch.tensor([[[10.3, -5.2, 0.3, 4.5, 2.0, 3.0, 1.0], [-20.7, 14.1, -2.5, 0.6, 0.5, 0.0, -1.2]]])
    valid = torch.tensor([[True, True]])
    decoded, probs = decode_detections(*_perfect(boxes, valid), GRID, k=3)
    assert decoded.shape == (1, 3, 7) and probs.shape == (1, 3)
    assert probs[0, :2].min() > 0.99 and probs[0, 2] < 0.01  # the third strongest peak is nothing
    order = decoded[0, :2, 0].argsort(descending=True)
    torch.testing.assert_close(decoded[0, order], boxes[0], atol=1e-4, rtol=1e-4)


def test_the_loss_is_smallest_for_the_right_answer_and_counts_only_centres_on_the_grid():
    boxes = torch.tensor([[[10.3, -5.2, 0.3, 4.5, 2.0, 3.0, 1.0], [40.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0]]])
    valid = torch.tensor([[True, True]])
    targets = {"detection_boxes": boxes, "detection_valid": valid}
    logits, regression = _perfect(boxes, valid)
    heat, box = dense_detection_loss(targets, {"detection_heatmap": logits, "detection_regression": regression},
                                     GRID)
    assert box.item() == pytest.approx(0.0, abs=1e-6) and heat.item() < 0.01
    blank = {"detection_heatmap": torch.full_like(logits, -2.0), "detection_regression": torch.zeros_like(regression)}
    heat_blank, box_blank = dense_detection_loss(targets, blank, GRID)
    assert heat_blank > 1.0
    # one centre on the grid: the box L1 is the L1 of its eight regression targets (the other box is off-grid)
    expected = regression_target(boxes, GRID, (64, 64))[0, 0].abs().sum()
    assert box_blank.item() == pytest.approx(expected.item(), rel=1e-5)


def test_the_encoder_detects_on_the_lidar_stem_and_both_agents_train_the_head():
    config = transfuser_config(DETECTING)
    with pytest.raises(ValueError, match="latent TransFuser has none"):
        transfuser_config({**DETECTING, "latent": True})
    assert TransfuserTargetBuilder(config).cache_key()["dense_detection"] is True
    assert "dense_detection" not in TransfuserTargetBuilder(transfuser_config(ENCODER)).cache_key()
    features, targets = _batch()
    features["lidar_feature"] = torch.rand(2, 2, 64, 64)
    targets["detection_boxes"] = torch.tensor([[[10.3, -5.2, 0.3, 4.5, 2.0, 3.0, 1.0]] * 2] * 2)
    targets["detection_valid"] = torch.tensor([[True, False], [True, True]])
    torch.manual_seed(0)
    transfuser = build_agent("transfuser", {**DETECTING, "dense_detection_weight": 3.0})
    out = transfuser(features)
    assert out["detection_heatmap"].shape == (2, 1, 32, 32) and out["detection_regression"].shape == (2, 8, 32, 32)
    assert out["detected_agents"].shape == (2, 32, 7) and out["detected_agent_probs"].shape == (2, 32)
    terms = transfuser_loss(targets, out, transfuser.config)
    plain = transfuser_loss(targets, out, transfuser_config(ENCODER))["loss"]
    assert terms["loss"].item() == pytest.approx(
        plain.item() + 3.0 * (terms["detection_heatmap"] + terms["detection_box"]).item(), rel=1e-5)
    demo = build_agent("demo_e2e", {**CONFIG, "encoder": DETECTING, "loss": {**CONFIG["loss"], "detection_weight": 2.0}})
    out = demo(features)
    demo_terms = demo.compute_loss_terms(features, targets, out)
    demo_terms["loss"].backward()
    head = demo._transfuser_model._dense_detection_head.heatmap.weight
    assert head.grad is not None and head.grad.abs().sum() > 0 and demo_terms["detection_box"] > 0


def test_the_collision_feature_moves_each_detection_to_the_waypoints_time():
    semantic = torch.zeros(1, 7, 32, 64)
    # one waypoint per time: the ego waits at (10, 0); an agent at (20, 0) drives towards it at 5 m/s (-x)
    xy = torch.tensor([[[[10.0, 0.0], [10.0, 0.0]]]])
    agents = torch.tensor([[[20.0, 0.0], [0.0, 15.0]]])
    perception = {"semantic": semantic, "pixel_size": 1.0, "agents": agents, "agent_probs": torch.tensor([[1.0, 0.5]]),
                  "agent_velocities": torch.tensor([[[-5.0, 0.0], [0.0, 0.0]]]), "times": torch.tensor([[1.0], [2.0]])}
    gap = perception_along(xy, perception)[..., 7] * AGENT_DISTANCE_SCALE
    # t = 1 s: 5 m away; t = 2 s: at the waypoint. The second agent (15.8 m + 10 m for its 0.5 probability) is farther
    torch.testing.assert_close(gap[0, 0], torch.tensor([5.0, 0.0]))
    del perception["agent_velocities"]
    static = perception_along(xy, perception)[..., 7] * AGENT_DISTANCE_SCALE
    torch.testing.assert_close(static[0, 0], torch.tensor([10.0, 10.0]))  # where the agents are now


def test_demo_reads_the_dense_detections_when_the_encoder_makes_them():
    torch.manual_seed(0)
    planner = {**CONFIG["planner"], "perception_features": True}
    agent = build_agent("demo_e2e", {**CONFIG, "encoder": DETECTING, "planner": planner}).eval()
    features, _ = _batch()
    features["lidar_feature"] = torch.rand(2, 2, 64, 64)
    with torch.no_grad():
        encoded = agent._transfuser_model(features)
        encoded["detected_agent_probs"] = torch.ones_like(encoded["detected_agent_probs"])  # sure detections
        seen = agent._planner(encoded, features["status_feature"])["selection_scores"]
        encoded["detected_agents"] = encoded["detected_agents"] + torch.tensor([0, 0, 0, 0, 0, 30.0, 0])
        moved = agent._planner(encoded, features["status_feature"])["selection_scores"]
        encoded["agent_states"] = encoded["agent_states"] + 5.0  # the query head's boxes are not read
        assert torch.equal(agent._planner(encoded, features["status_feature"])["selection_scores"], moved)
    assert not torch.allclose(seen, moved)  # only the detections' velocities differ

