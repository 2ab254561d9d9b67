"""DeMo planner losses (docs/model.md, 'Losses'): L_ts on the state-consistency trajectory, winner-take-all L_m on the
mode-localization modes and L_final on every hybrid cascade layer; with anchored modes an anchor term and with
PDM-aware scoring L_pdm.

Winner-take-all: only the mode nearest the ground truth (mean xy distance over the poses) is regressed, so the
other modes stay free to cover other manoeuvres; the scores learn to pick that mode with cross-entropy. With
anchors the winner is the mode whose anchor is nearest, the same in every layer, and the other modes are held
near their anchors (so that what the PDM heads learned about an anchor describes the mode that is driven).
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
    "anchor_weight": 0.1,  # anchored modes: SmoothL1 of the non-winning modes' xy to their anchors
    "pdm_weight": 1.0,  # PDM-aware scoring: BCE of the predicted sub-scores on the anchors' scores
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
                         label_smoothing: float = 0.0, temperature: float = 0.0,
                         anchors: torch.Tensor | None = None) -> dict:
    """SmoothL1 on (x, y, heading) of the winning mode + cross-entropy of the score logits (B, K) on its index,
    or, with ``temperature`` > 0, on the soft target softmax(-distance / temperature).

    The winner is the mode nearest the target, or with ``anchors`` (K, T, 3) the mode of the nearest anchor; then
    ``anchor`` is the SmoothL1 of the other modes' xy to their anchors."""
    target = target.to(mode_trajectories.dtype)
    reference = mode_trajectories.detach() if anchors is None else anchors.to(target.dtype)[None]
    distance = mode_distances(reference.expand_as(mode_trajectories), target)
    best = distance.argmin(dim=1)
    rows = torch.arange(best.shape[0], device=best.device)
    labels = torch.softmax(-distance / temperature, dim=1) if temperature > 0 else best
    out = {
        "reg": F.smooth_l1_loss(mode_trajectories[rows, best], target),
        "cls": F.cross_entropy(mode_scores, labels, label_smoothing=label_smoothing),
        "best": best,
    }
    if anchors is not None:
        others = torch.ones(mode_scores.shape, dtype=torch.bool, device=best.device)
        others[rows, best] = False
        gap = F.smooth_l1_loss(mode_trajectories[..., :2], reference[..., :2].expand_as(mode_trajectories[..., :2]),
                               reduction="none").mean(dim=(-1, -2))
        out["anchor"] = (gap * others).sum() / others.sum().clamp_min(1)
    return out


def pdm_score_loss(layer_pdm_logits: torch.Tensor, pdm_targets: torch.Tensor) -> torch.Tensor:
    """BCE of every layer's sub-score logits (L, B, K, M) on PDM sub-scores: the anchors' (B, K, >= M), the same
    for every layer, or each layer's own modes' (L, B, K, >= M) (the vocabulary's columns in order; extra trailing
    columns, the total score, are not predicted)."""
    targets = pdm_targets[..., :layer_pdm_logits.shape[-1]].to(layer_pdm_logits.dtype)
    if targets.ndim == 3:
        targets = targets[None]
    return F.binary_cross_entropy_with_logits(layer_pdm_logits, targets.expand_as(layer_pdm_logits))


def planner_loss(outputs: dict, target_trajectory: torch.Tensor, config: dict | None = None,
                 anchors: torch.Tensor | None = None, pdm_targets: torch.Tensor | None = None) -> dict:
    """Weighted L_ts + L_m + L_final (+ anchor term, + L_pdm) from a ``DeMoPlanner`` output dict and the GT
    trajectory (B, T, 3); ``anchors`` (K, T, 3) for anchored modes, ``pdm_targets`` (B, K, M) or (L, B, K, M)
    for PDM-aware scoring (see `pdm_score_loss`). Terms of branches the planner does not have (no state / mode queries) are left out.

    Returns the scalar ``loss`` and its parts for logging.
    """
    cfg = resolve_loss_config(config)
    target = target_trajectory.to(outputs["layer_trajectories"].dtype)
    score_args = (cfg["score_label_smoothing"], cfg["score_temperature"], anchors)
    loss = target.new_zeros(())
    parts: dict = {}
    if "ts_trajectory" in outputs:
        parts["ts"] = F.smooth_l1_loss(outputs["ts_trajectory"], target)
        loss = loss + cfg["ts_weight"] * parts["ts"]
    layers = [winner_take_all_loss(traj, scores, target, *score_args)
              for traj, scores in zip(outputs["layer_trajectories"], outputs["layer_scores"])]
    parts["final_reg"] = torch.stack([layer["reg"] for layer in layers]).mean()
    parts["final_cls"] = torch.stack([layer["cls"] for layer in layers]).mean()
    loss = loss + cfg["final_weight"] * (parts["final_reg"] + cfg["score_weight"] * parts["final_cls"])
    anchor_terms = [layer["anchor"] for layer in layers if "anchor" in layer]
    if "m_trajectories" in outputs:
        mode = winner_take_all_loss(outputs["m_trajectories"], outputs["m_scores"], target, *score_args)
        parts["mode_reg"], parts["mode_cls"] = mode["reg"], mode["cls"]
        loss = loss + cfg["mode_weight"] * (mode["reg"] + cfg["score_weight"] * mode["cls"])
        anchor_terms += [mode["anchor"]] if "anchor" in mode else []
    if anchor_terms:
        parts["anchor"] = torch.stack(anchor_terms).mean()
        loss = loss + cfg["anchor_weight"] * parts["anchor"]
    if "layer_pdm_logits" in outputs:
        if pdm_targets is None:
            raise KeyError("planner_loss: PDM-aware scoring needs PDM targets (the anchors' 'anchor_scores' or the "
                           "modes' scores, from e2e.pdm_targets)")
        parts["pdm"] = pdm_score_loss(outputs["layer_pdm_logits"], pdm_targets)
        loss = loss + cfg["pdm_weight"] * parts["pdm"]
    return {"loss": loss, **{k: v.detach() for k, v in parts.items()}}
