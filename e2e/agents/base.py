"""NAVSIM's `AbstractAgent` interface, method for method (docs/data_format.md), so that a NAVSIM agent ports in
minutes, with `predict` (every model output for one input) and the weight loading every learned agent's
`initialize` shares."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import nn

from e2e.checkpoints import load_weights
from e2e.features import AbstractFeatureBuilder, AbstractTargetBuilder
from navsim_io.scene import AgentInput, SensorConfig, Trajectory, TrajectorySampling


class AbstractAgent(nn.Module, ABC):
    """NAVSIM's agent: sensors it needs, builders of its features/targets, forward, loss, optimiser, inference."""

    def __init__(self, trajectory_sampling: TrajectorySampling | None = None, requires_scene: bool = False):
        super().__init__()
        self._trajectory_sampling = trajectory_sampling or TrajectorySampling(time_horizon=4, interval_length=0.5)
        self.requires_scene = requires_scene

    @abstractmethod
    def name(self) -> str:
        """Agent name, used in output file names."""

    @abstractmethod
    def initialize(self) -> None:
        """Called once per worker before inference (loads the checkpoint, if any)."""

    @abstractmethod
    def get_sensor_config(self) -> SensorConfig:
        """Which sensors of which history frames the agent reads."""

    def get_feature_builders(self) -> list[AbstractFeatureBuilder]:
        raise NotImplementedError(f"{type(self).__name__} has no feature builders (it is not a learned agent)")

    def get_target_builders(self) -> list[AbstractTargetBuilder]:
        raise NotImplementedError(f"{type(self).__name__} has no target builders (it is not a learned agent)")

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        raise NotImplementedError(f"{type(self).__name__} has no forward (it is not a learned agent)")

    def compute_loss(self, features: dict[str, torch.Tensor], targets: dict[str, torch.Tensor],
                     predictions: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} has no loss (it is not a learned agent)")

    def get_optimizers(self):
        raise NotImplementedError(f"{type(self).__name__} has no optimiser (it is not a learned agent)")

    def get_training_callbacks(self) -> list:
        return []

    def training_request(self) -> dict | None:
        """None, or what the training job prepares before `fit`: {"num_anchors": K, "pdm_metric": None | "v1.1"
        | "v2", "pdm_targets": None | "anchors" | "modes"}: K > 0 anchors fitted on the training split
        (e2e.anchors, installed with `set_anchors`); with a metric, the train split's metric cache and either every
        anchor's PDM sub-scores in every training scene (targets' ``anchor_scores``) or a scorer of the predicted
        modes (`set_mode_scorer`, targets' ``scene_index``) (e2e.pdm_targets); "pdm_refit_epochs": E > 0 asks for
        the second stage `refit_selection` on the training set after `fit` (e2e.pdm_head_refit)."""
        return None

    def refit_selection(self, train_set, epochs: int, seed: int) -> dict:
        raise NotImplementedError(f"{type(self).__name__} has no PDM-aware mode selection to refit")

    def set_anchors(self, anchors: torch.Tensor) -> None:
        raise NotImplementedError(f"{type(self).__name__} plans over no trajectory vocabulary")

    def set_mode_scorer(self, scorer) -> None:
        raise NotImplementedError(f"{type(self).__name__} has no PDM-aware mode scoring")

    def predict(self, agent_input: AgentInput) -> dict[str, torch.Tensor]:
        """Every model output for one input (eval mode, no_grad): builders -> batch of one -> forward, batch
        dimension removed, on the CPU, floats as float32. A multi-modal planner's modes and scores come along."""
        self.eval()
        features: dict[str, torch.Tensor] = {}
        for builder in self.get_feature_builders():
            features.update(builder.compute_features(agent_input))
        device = next(self.parameters()).device
        with torch.no_grad():
            out = self.forward({k: v.unsqueeze(0).to(device) for k, v in features.items()})
        return {k: (v[0].float() if v.is_floating_point() else v[0]).cpu() for k, v in out.items()
                if isinstance(v, torch.Tensor)}

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        """NAVSIM's default inference: the `trajectory` of `predict`."""
        return Trajectory(self.predict(agent_input)["trajectory"].numpy(), self._trajectory_sampling)


def load_if_given(agent: nn.Module, checkpoint_path: str | None) -> None:
    """An agent's `initialize`: strict load of `checkpoint_path` when one is set (shared with DeMoE2EAgent).

    Our checkpoints, NAVSIM's Lightning .ckpt ("agent." stripped) and bare state dicts; every key must match. Any
    problem with the file (missing, truncated, unsafe, mismatching) raises e2e.checkpoints.CheckpointError naming it.
    """
    if checkpoint_path:
        load_weights(agent, checkpoint_path, strict=True, key="checkpoint_path",
                     strict_hint="the checkpoint must be of this agent with the same model config")


def split_common(config: dict) -> tuple[str | None, dict]:
    """(checkpoint_path, the model keys) of an agent config: `agent` and `checkpoint_path` are the registry's."""
    rest = dict(config)
    rest.pop("agent", None)
    return rest.pop("checkpoint_path", None), rest
