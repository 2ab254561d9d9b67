"""Winner-take-all and planner losses on hand-built trajectories."""

import math

import pytest
import torch
import torch.nn.functional as F

from e2e.agents.demo.losses import nearest_mode, planner_loss, winner_take_all_loss


def _line(dy=0.0, scale=1.0, heading=0.0):
    t = torch.arange(1, 9, dtype=torch.float32)
    return torch.stack([t * scale, torch.full_like(t, dy), torch.full_like(t, heading)], dim=-1)


def test_winner_is_the_mode_nearest_in_mean_xy_distance():
    gt = _line()[None]
    # mean xy distances: 3.0, 0.5 (heading is wrong but does not count), mean(t) = 4.5, 1.0
    modes = torch.stack([_line(dy=3.0), _line(dy=0.5, heading=2.0), _line(scale=2.0), _line(dy=-1.0)])[None]
    assert nearest_mode(modes, gt).tolist() == [1]
    # Mean (not final) distance: mode 0 ends on the GT but is far on average; mode 1 is 0.9 m off everywhere.
    bent = _line()
    bent[:7, 1] = 5.0
    assert nearest_mode(torch.stack([bent, _line(dy=0.9)])[None], gt).tolist() == [1]


def test_loss_values_match_hand_computation_and_only_the_winner_is_regressed():
    gt = _line()[None]
    modes = torch.stack([_line(dy=3.0), _line(dy=0.5, heading=2.0), _line(scale=2.0)])[None].requires_grad_()
    scores = torch.tensor([[0.3, -0.2, 1.0]], requires_grad=True)
    out = winner_take_all_loss(modes, scores, gt)
    # SmoothL1 (beta 1) of the winner: y errors 0.5 -> 0.125, heading errors 2.0 -> 1.5, x errors 0; mean of 24.
    assert out["reg"].item() == pytest.approx((8 * 0.125 + 8 * 1.5) / 24)
    log_softmax = [0.3, -0.2, 1.0][1] - math.log(sum(math.exp(s) for s in (0.3, -0.2, 1.0)))
    assert out["cls"].item() == pytest.approx(-log_softmax)
    out["reg"].backward()
    assert modes.grad[0, [0, 2]].abs().sum() == 0 and modes.grad[0, 1].abs().sum() > 0


def test_soft_score_targets_follow_the_mode_distances():
    gt = _line()[None]
    modes = torch.stack([_line(dy=3.0), _line(dy=0.5), _line(dy=1.0)])[None]  # mean distances 3.0, 0.5, 1.0
    scores = torch.tensor([[0.3, -0.2, 1.0]])
    soft = winner_take_all_loss(modes, scores, gt, temperature=0.5)
    target = torch.softmax(torch.tensor([-6.0, -1.0, -2.0]), dim=0)  # -distance / 0.5
    assert soft["cls"].item() == pytest.approx(-(target * torch.log_softmax(scores[0], 0)).sum().item())
    assert soft["best"].tolist() == [1]  # regression still on the nearest mode alone
    assert soft["reg"].item() == pytest.approx(winner_take_all_loss(modes, scores, gt)["reg"].item())
    # A tiny temperature is the hard winner-take-all target.
    hard = winner_take_all_loss(modes, scores, gt)
    assert winner_take_all_loss(modes, scores, gt, temperature=1e-4)["cls"].item() == pytest.approx(
        hard["cls"].item(), rel=1e-5)


def test_planner_loss_weights_each_term():
    torch.manual_seed(0)
    gt = _line()[None].repeat(2, 1, 1)
    outputs = {"ts_trajectory": torch.randn(2, 8, 3), "m_trajectories": torch.randn(2, 3, 8, 3),
               "m_scores": torch.randn(2, 3), "layer_trajectories": torch.randn(2, 2, 3, 8, 3),
               "layer_scores": torch.randn(2, 2, 3)}
    weights = {"ts_weight": 2.0, "mode_weight": 0.5, "final_weight": 3.0, "score_weight": 0.25}
    out = planner_loss(outputs, gt, weights)
    ts = F.smooth_l1_loss(outputs["ts_trajectory"], gt)
    mode = winner_take_all_loss(outputs["m_trajectories"], outputs["m_scores"], gt)
    layers = [winner_take_all_loss(t, s, gt) for t, s in zip(outputs["layer_trajectories"], outputs["layer_scores"])]
    final = sum(layer["reg"] + 0.25 * layer["cls"] for layer in layers) / 2
    expected = 2.0 * ts + 0.5 * (mode["reg"] + 0.25 * mode["cls"]) + 3.0 * final
    assert out["loss"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert out["ts"].item() == pytest.approx(ts.item())
    with pytest.raises(ValueError, match="'mode_wieght'"):
        planner_loss(outputs, gt, {"mode_wieght": 1.0})
