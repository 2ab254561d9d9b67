"""NAVSIM's ego-status MLP baseline, registered as "ego_mlp": [v, a, cmd] of the current frame -> 8 poses."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from e2e.agents.base import AbstractAgent, load_if_given, split_common
from e2e.agents.registry import register_agent
from e2e.features import AbstractFeatureBuilder, AbstractTargetBuilder, EgoStatusFeatureBuilder, TrajectoryTargetBuilder
from navsim_io.config import merge
from navsim_io.scene import SensorConfig, TrajectorySampling

EGO_MLP_DEFAULTS: dict[str, Any] = {"hidden_layer_dim": 512, "lr": 1e-4, "num_poses": 8}


@register_agent("ego_mlp")
class EgoStatusMLPAgent(AbstractAgent):
    """NAVSIM's ego-status MLP: [v, a, cmd] of the current frame -> 8 poses, no sensors."""

    def __init__(self, config: dict | None = None):
        self._checkpoint_path, rest = split_common(config or {})
        self._config = merge(EGO_MLP_DEFAULTS, rest, strict=True, source="ego_mlp config")
        super().__init__(TrajectorySampling(num_poses=self._config["num_poses"], interval_length=0.5))
        h = self._config["hidden_layer_dim"]
        self._mlp = nn.Sequential(nn.Linear(8, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(),
                                  nn.Linear(h, self._config["num_poses"] * 3))

    @property
    def config(self) -> dict:
        return self._config

    def name(self) -> str:
        return "ego_mlp"

    def initialize(self) -> None:
        load_if_given(self, self._checkpoint_path)

    def get_sensor_config(self) -> SensorConfig:
        return SensorConfig.build_no_sensors()

    def get_feature_builders(self) -> list[AbstractFeatureBuilder]:
        return [EgoStatusFeatureBuilder()]

    def get_target_builders(self) -> list[AbstractTargetBuilder]:
        return [TrajectoryTargetBuilder(self._config["num_poses"])]

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        poses = self._mlp(features["ego_status"].float())
        return {"trajectory": poses.reshape(-1, self._config["num_poses"], 3)}

    def compute_loss(self, features, targets, predictions) -> torch.Tensor:
        return F.l1_loss(predictions["trajectory"], targets["trajectory"].to(predictions["trajectory"].dtype))

    def get_optimizers(self):
        return torch.optim.Adam(self._mlp.parameters(), lr=self._config["lr"])
