"""A second training stage for DeMo-E2E++'s PDM-aware mode selection (planner option ``pdm_refit_epochs``).

During training the PDM heads learn the sub-scores of modes that change at every step, for as many epochs as the
whole model gets. The driven mode is chosen by the last cascade layer's head alone, so after training the model
is frozen, the final modes of every training scene are scored once with the PDM scorer, and that head is trained
on the features it reads for those modes, for many cheap epochs (the features are computed once). Nothing else
changes: the modes, and every other output, stay those of the trained model.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from e2e.data import predict_batches

REFIT_DEFAULTS = {"lr": 1e-3, "weight_decay": 1e-3, "batch_size": 64}


def final_mode_samples(agent, dataset, scorer, batch_size: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """What the selecting head reads for every mode of every scene of ``dataset`` (samples whose targets carry
    ``scene_index``), (N, K, C), and those modes' PDM sub-scores from ``scorer`` (e2e.pdm_targets.ModeScorer),
    (N, K, M), M the head's outputs."""
    head = agent.selection_pdm_head()
    captured: list[torch.Tensor] = []
    hook = head.register_forward_hook(lambda module, inputs, output: captured.append(inputs[0].detach()))
    try:
        scores = [scorer(targets["scene_index"], out["mode_trajectories"][None])[0]
                  for out, targets in predict_batches(agent, dataset, batch_size)]
    finally:
        hook.remove()
    outputs = head[-1].out_features
    return torch.cat(captured).float(), torch.cat(scores)[..., :outputs].float()


def refit_pdm_head(agent, dataset, scorer, epochs: int, seed: int, lr: float = REFIT_DEFAULTS["lr"],
                   weight_decay: float = REFIT_DEFAULTS["weight_decay"],
                   batch_size: int = REFIT_DEFAULTS["batch_size"]) -> dict:
    """Train the selecting PDM head (from its trained weights, AdamW, BCE) on the final modes of ``dataset`` for
    ``epochs`` epochs, in an order fixed by ``seed``; returns {scenes, epochs, loss_before, loss_after}."""
    features, targets = final_mode_samples(agent, dataset, scorer)
    head = agent.selection_pdm_head()
    device = next(head.parameters()).device
    features, targets = features.to(device), targets.to(device)

    def loss_of(idx=None) -> torch.Tensor:
        x, y = (features, targets) if idx is None else (features[idx], targets[idx])
        return F.binary_cross_entropy_with_logits(head(x), y)

    with torch.no_grad():
        before = loss_of().item()
    optimizer = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    generator = torch.Generator().manual_seed(seed)
    head.train()
    for _ in range(epochs):
        order = torch.randperm(len(features), generator=generator).to(device)
        for start in range(0, len(order), batch_size):
            optimizer.zero_grad(set_to_none=True)
            loss_of(order[start:start + batch_size]).backward()
            optimizer.step()
    agent.eval()
    with torch.no_grad():
        after = loss_of().item()
    return {"scenes": len(features), "epochs": epochs, "loss_before": before, "loss_after": after}
