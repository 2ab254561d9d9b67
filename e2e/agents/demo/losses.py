"""DeMo planner losses (docs/model.md, 'Losses'): L_ts on the state-consistency trajectory, winner-take-all L_m on the
mode-localization modes and L_final on every hybrid cascade layer.

Winner-take-all: only the mode nearest the ground truth (mean xy distance over the poses) is regressed, so the
other modes stay free to cover other manoeuvres; the scores learn to pick that mode with cross-entropy.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from navsim_io.config import merge

LOSS_DEFAULTS: dict = {
    "ts_weight": 1.0,  # L_ts
    "mode_weight": 1.0,  # L_m
    "final_weight": 1.0,  # L_final (averaged over the cascade layers)
    "score_weight": 1.0,  # weight of the score cross-entropy inside L_m and L_final
    "score_label_smoothing": 0.0,
    # 0 = the scores' target is the nearest mode alone (the paper); > 0 (metres) = soft targets
    # softmax(-distance / temperature) over the modes: when several modes lie about as near the GT, the hard
    # winner flips between them from step to step, a label the scores cannot learn, while the soft target
    # still ranks the modes that are far off below them.
    "score_temperature": 0.0,
}


def resolve_loss_config(config: dict | None) -> dict:
    """Defaults overlaid with ``config``; an unknown key is an error that names it."""
    return merge(LOSS_DEFAULTS, config or {}, strict=True, source="planner loss config")


def mode_distances(mode_trajectories: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, K) mean L2 over T between the xy of each mode (B, K, T, >=2) and the target (B, T, >=2)."""
    return torch.linalg.vector_norm(mode_trajectories[..., :2] - target[:, None, :, :2], dim=-1).mean(-1)


def nearest_mode(mode_trajectories: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Index (B,) of the mode (B, K, T, >=2) whose xy is nearest the target (B, T, >=2) by mean L2 over T."""
    return mode_distances(mode_trajectories, target).argmin(dim=1)


def winner_take_all_loss(mode_trajectories: torch.Tensor, mode_scores: torch.Tensor, target: torch.Tensor,
                         label_smoothing: float = 0.0, temperature: float = 0.0) -> dict:
    """SmoothL1 on (x, y, heading) of the nearest mode + cross-entropy of the score logits (B, K) on its index,
    or, with ``temperature`` > 0, on the soft target softmax(-distance / temperature)."""
    target = target.to(mode_trajectories.dtype)
    distance = mode_distances(mode_trajectories.detach(), target)
    best = distance.argmin(dim=1)
    winner = mode_trajectories[torch.arange(best.shape[0], device=best.device), best]
    labels = torch.softmax(-distance / temperature, dim=1) if temperature > 0 else best
    return {
        "reg": F.smooth_l1_loss(winner, target),
        "cls": F.cross_entropy(mode_scores, labels, label_smoothing=label_smoothing),
        "best": best,
    }


def planner_loss(outputs: dict, target_trajectory: torch.Tensor, config: dict | None = None) -> dict:
    """Weighted L_ts + L_m + L_final from a ``DeMoPlanner`` output dict and the GT trajectory (B, T, 3).

    Returns the scalar ``loss`` and its parts (``ts``, ``mode_reg``, ``mode_cls``, ``final_reg``, ``final_cls``)
    for logging.
    """
    cfg = resolve_loss_config(config)
    target = target_trajectory.to(outputs["ts_trajectory"].dtype)
    score_args = (cfg["score_label_smoothing"], cfg["score_temperature"])
    ts = F.smooth_l1_loss(outputs["ts_trajectory"], target)
    mode = winner_take_all_loss(outputs["m_trajectories"], outputs["m_scores"], target, *score_args)
    layers = [winner_take_all_loss(traj, scores, target, *score_args)
              for traj, scores in zip(outputs["layer_trajectories"], outputs["layer_scores"])]
    final_reg = torch.stack([layer["reg"] for layer in layers]).mean()
    final_cls = torch.stack([layer["cls"] for layer in layers]).mean()
    loss = (cfg["ts_weight"] * ts
            + cfg["mode_weight"] * (mode["reg"] + cfg["score_weight"] * mode["cls"])
            + cfg["final_weight"] * (final_reg + cfg["score_weight"] * final_cls))
    return {"loss": loss, "ts": ts.detach(), "mode_reg": mode["reg"].detach(), "mode_cls": mode["cls"].detach(),
            "final_reg": final_reg.detach(), "final_cls": final_cls.detach()}
