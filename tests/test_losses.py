"""TransFuser loss: Hungarian matching against brute force, hand-computed box/class terms, LTF mask, weighting."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F
from test_encoder import one_torch_thread  # noqa: F401 (autouse fixture)

from e2e.agents.transfuser.loss import (_stable_bce_cost, agent_detection_loss, hungarian_match, latent_valid_mask,
                                        transfuser_loss)
from e2e.agents.transfuser.model import transfuser_config


def test_stable_bce_cost_equals_bce_with_logits_even_for_huge_logits():
    logits = torch.tensor([[-200.0, -3.0, 0.0, 2.5, 150.0]])
    valid = torch.tensor([[True, False, True, False, True]])
    cost = _stable_bce_cost(valid, logits)  # (1, pred, gt)
    assert torch.isfinite(cost).all()
    for p in range(5):
        for g in range(5):
            expected = F.binary_cross_entropy_with_logits(logits[0, p], valid[0, g].float())
            assert cost[0, p, g] == pytest.approx(float(expected), rel=1e-6, abs=1e-6)


def test_hungarian_matching_is_the_minimum_cost_permutation():
    torch.manual_seed(3)
    n = 5
    pred_states, gt_states = torch.randn(2, n, 5) * 5, torch.randn(2, n, 5) * 5
    pred_logits = torch.randn(2, n)
    gt_valid = torch.tensor([[True, True, False, True, False], [False] * 5])
    matched = hungarian_match(pred_states, pred_logits, gt_states, gt_valid, 10.0, 1.0)
    for b in range(2):
        cost = (10 * _stable_bce_cost(gt_valid, pred_logits)
                + gt_valid[:, None, :] * (pred_states[:, :, None, :2] - gt_states[:, None, :, :2]).abs().sum(-1))[b]
        best = min(sum(float(cost[p, perm[p]]) for p in range(n)) for perm in itertools.permutations(range(n)))
        assert sum(float(cost[p, matched[b, p]]) for p in range(n)) == pytest.approx(best, rel=1e-6)
        assert sorted(matched[b].tolist()) == list(range(n))  # every GT slot, padded ones included, is used once


def test_agent_loss_hand_computed():
    config = transfuser_config({"num_bounding_boxes": 2})
    # GT: slot 0 valid at (10, 0), slot 1 padded. Prediction 1 sits on the GT box, prediction 0 is far away.
    gt_states = torch.tensor([[[10.0, 0.0, 0.5, 4.0, 2.0], [0.0, 0.0, 0.0, 0.0, 0.0]]])
    gt_valid = torch.tensor([[True, False]])
    pred_states = torch.tensor([[[-20.0, 5.0, 0.0, 1.0, 1.0], [10.0, 1.0, 0.0, 4.0, 3.0]]])
    pred_logits = torch.tensor([[0.0, 2.0]])
    cls, box = agent_detection_loss({"agent_states": gt_states, "agent_labels": gt_valid},
                                    {"agent_states": pred_states, "agent_labels": pred_logits}, config)
    # matched: pred 1 -> GT 0 (L1 = 0 + 1 + 0.5 + 0 + 1 = 2.5), pred 0 -> padded slot (no box loss)
    assert float(box) == pytest.approx(2.5)
    expected_cls = (math.log(1 + math.exp(-2.0)) + math.log(2.0)) / 2  # BCE(2, 1) and BCE(0, 0), mean over 2
    assert float(cls) == pytest.approx(expected_cls, rel=1e-6)


def test_latent_mask_keeps_only_boxes_within_80_degrees_ahead():
    states = torch.tensor([[[10.0, 0.0], [1.0, 5.0], [-5.0, 0.1], [0.0, 0.0]]])
    states = torch.cat([states, torch.zeros(1, 4, 3)], dim=-1)
    valid = torch.tensor([[True, True, True, False]])
    # atan2: 0 (kept), 78.7 deg (kept), ~179 deg (dropped), padded stays invalid
    assert latent_valid_mask(states, valid, 4 * math.pi / 9).tolist() == [[True, True, False, False]]


def test_total_is_the_weighted_sum_and_weights_come_from_the_config():
    torch.manual_seed(0)
    targets = {"trajectory": torch.randn(2, 8, 3), "agent_states": torch.randn(2, 30, 5),
               "agent_labels": torch.rand(2, 30) > 0.7, "bev_semantic_map": torch.randint(0, 7, (2, 16, 32))}
    predictions = {"trajectory": torch.randn(2, 8, 3), "agent_states": torch.randn(2, 30, 5),
                   "agent_labels": torch.randn(2, 30), "bev_semantic_map": torch.randn(2, 7, 16, 32)}
    config = transfuser_config()
    terms = transfuser_loss(targets, predictions, config)
    assert float(terms["trajectory"]) == pytest.approx(float((predictions["trajectory"] - targets["trajectory"])
                                                             .abs().mean()))
    assert float(terms["bev_semantic"]) == pytest.approx(float(F.cross_entropy(predictions["bev_semantic_map"],
                                                                               targets["bev_semantic_map"])))
    expected = 10 * terms["trajectory"] + 10 * terms["agent_class"] + terms["agent_box"] + 10 * terms["bev_semantic"]
    assert float(terms["loss"]) == pytest.approx(float(expected), rel=1e-6)
    only_traj = transfuser_loss(targets, predictions, {**config, "agent_class_weight": 0.0, "agent_box_weight": 0.0,
                                                       "bev_semantic_weight": 0.0, "trajectory_weight": 2.0})
    assert float(only_traj["loss"]) == pytest.approx(2 * float(terms["trajectory"]), rel=1e-6)
