"""TransFuser's training loss (docs/data_format.md): trajectory L1, Hungarian-matched agent boxes, BEV CE.

The pieces are separate functions so that other agents (the DeMo planner) reuse the same detection and BEV terms.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from e2e.agents.transfuser.detection import dense_detection_loss


def _stable_bce_cost(gt_valid: torch.Tensor, pred_logits: torch.Tensor) -> torch.Tensor:
    """(B, n_pred, n_gt) BCE-with-logits of every prediction against every GT slot's validity, overflow-free."""
    gt = gt_valid[:, None, :].float()          # (B, 1, n_gt)
    logits = pred_logits[:, :, None]           # (B, n_pred, 1)
    max_val = torch.relu(-logits)
    log_term = max_val + torch.log(torch.exp(-max_val) + torch.exp(-logits - max_val))
    return (1.0 - gt) * logits + log_term


def _xy_l1_cost(gt_states: torch.Tensor, pred_states: torch.Tensor, gt_valid: torch.Tensor) -> torch.Tensor:
    """(B, n_pred, n_gt) L1 distance in (x, y), zero for padded GT slots."""
    diff = (pred_states[:, :, None, :2] - gt_states[:, None, :, :2]).abs().sum(-1)
    return diff * gt_valid[:, None, :].float()


def latent_valid_mask(gt_states: torch.Tensor, gt_valid: torch.Tensor, rad_thresh: float) -> torch.Tensor:
    """LTF counts only boxes within +-rad_thresh of straight ahead as positives."""
    angle = torch.atan2(gt_states[..., 1], gt_states[..., 0])
    return gt_valid & (angle >= -rad_thresh) & (angle <= rad_thresh)


def hungarian_match(pred_states: torch.Tensor, pred_logits: torch.Tensor, gt_states: torch.Tensor,
                    gt_valid: torch.Tensor, class_weight: float, box_weight: float) -> torch.Tensor:
    """(B, n_pred) index of the GT slot matched to each prediction (all slots matched, padded ones included)."""
    with torch.no_grad():
        cost = (class_weight * _stable_bce_cost(gt_valid, pred_logits.float())
                + box_weight * _xy_l1_cost(gt_states.float(), pred_states.float(), gt_valid))
    cost = cost.cpu().numpy()
    matched = torch.empty(pred_logits.shape, dtype=torch.long)
    for b in range(cost.shape[0]):
        rows, cols = linear_sum_assignment(cost[b])
        matched[b, torch.as_tensor(rows)] = torch.as_tensor(cols)
    return matched.to(pred_logits.device)


def agent_detection_loss(targets: dict, predictions: dict, config: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_cls, L_box): BCE over all matched slots (mean over B x 30); box L1 summed over valid GT / #valid GT."""
    gt_states, gt_valid = targets["agent_states"], targets["agent_labels"].bool()
    pred_states, pred_logits = predictions["agent_states"], predictions["agent_labels"]
    if config["latent"]:
        gt_valid = latent_valid_mask(gt_states, gt_valid, config["latent_rad_thresh"])
    if pred_states.shape[1] != gt_states.shape[1]:
        raise ValueError(f"agent loss: {pred_states.shape[1]} predictions but {gt_states.shape[1]} GT slots")
    matched = hungarian_match(pred_states, pred_logits, gt_states, gt_valid, config["agent_class_weight"],
                              config["agent_box_weight"])
    gt_states_m = torch.gather(gt_states, 1, matched[..., None].expand(-1, -1, gt_states.shape[-1]))
    gt_valid_m = torch.gather(gt_valid, 1, matched).float()
    n_valid = gt_valid.sum().clamp(min=1)
    box = (F.l1_loss(pred_states, gt_states_m.to(pred_states.dtype), reduction="none").sum(-1) * gt_valid_m).sum()
    cls = F.binary_cross_entropy_with_logits(pred_logits, gt_valid_m, reduction="none").mean()
    return cls, box / n_valid


def bev_semantic_loss(targets: dict, predictions: dict) -> torch.Tensor:
    return F.cross_entropy(predictions["bev_semantic_map"], targets["bev_semantic_map"].long())


def occupancy_forecast_loss(targets: dict, predictions: dict) -> torch.Tensor:
    """Mean BCE of the predicted occupancy logits (B, T, H, W) against the future footprints (occupancy_forecast)."""
    logits = predictions["bev_occupancy"]
    return F.binary_cross_entropy_with_logits(logits, targets["bev_occupancy"].to(logits.dtype))


def trajectory_l1_loss(targets: dict, predictions: dict) -> torch.Tensor:
    return F.l1_loss(predictions["trajectory"], targets["trajectory"].to(predictions["trajectory"].dtype))


def transfuser_loss(targets: dict, predictions: dict, config: dict) -> dict[str, torch.Tensor]:
    """{"loss": weighted total, "trajectory", "agent_class", "agent_box", "bev_semantic" (and "occupancy" with
    occupancy_forecast, "detection_heatmap" and "detection_box" with dense_detection): unweighted terms}."""
    terms = {"trajectory": trajectory_l1_loss(targets, predictions)}
    terms["agent_class"], terms["agent_box"] = agent_detection_loss(targets, predictions, config)
    terms["bev_semantic"] = bev_semantic_loss(targets, predictions)
    terms["loss"] = (config["trajectory_weight"] * terms["trajectory"]
                     + config["agent_class_weight"] * terms["agent_class"]
                     + config["agent_box_weight"] * terms["agent_box"]
                     + config["bev_semantic_weight"] * terms["bev_semantic"])
    if config["occupancy_forecast"]:
        terms["occupancy"] = occupancy_forecast_loss(targets, predictions)
        terms["loss"] = terms["loss"] + config["occupancy_weight"] * terms["occupancy"]
    if config["dense_detection"]:
        terms["detection_heatmap"], terms["detection_box"] = dense_detection_loss(targets, predictions, config)
        terms["loss"] = terms["loss"] + config["dense_detection_weight"] * (terms["detection_heatmap"]
                                                                           + terms["detection_box"])
    return terms
