"""NAVSIM's TransFuser and Latent TransFuser agents, registered as "transfuser" and "ltf".

They keep NAVSIM's parameter names, so that its published Lightning checkpoints (`agent.<param>` keys) load
through `initialize()` unchanged.
"""

from __future__ import annotations

import torch

from e2e.agents.base import AbstractAgent, load_if_given, split_common
from e2e.agents.registry import register_agent
from e2e.agents.transfuser.features import TransfuserFeatureBuilder, TransfuserTargetBuilder
from e2e.agents.transfuser.loss import transfuser_loss
from e2e.agents.transfuser.model import TransfuserEncoder, transfuser_config
from e2e.features import AbstractFeatureBuilder, AbstractTargetBuilder
from navsim_io.scene import SensorConfig, TrajectorySampling


def transfuser_sensor_config(config: dict) -> SensorConfig:
    """NAVSIM [main]: the three front cameras of history frame 3, and its LiDAR unless latent; with
    ``lidar_seq_len`` L > 1 the LiDAR of the last L history frames."""
    current = [3]
    lidar = False if config["latent"] else list(range(4 - config["lidar_seq_len"], 4))
    return SensorConfig(cam_f0=current, cam_l0=current, cam_l1=False, cam_l2=False, cam_r0=current,
                        cam_r1=False, cam_r2=False, cam_b0=False, lidar_pc=lidar)


@register_agent("transfuser")
class TransfuserAgent(AbstractAgent):
    """NAVSIM's TransFuser; with `latent=True` the Latent TransFuser (LTF: no LiDAR, a learned BEV latent)."""

    def __init__(self, config: dict | None = None):
        self._checkpoint_path, model_config = split_common(config or {})
        self._config = transfuser_config(model_config)
        super().__init__(TrajectorySampling(num_poses=self._config["num_poses"], interval_length=0.5))
        self._transfuser_model = TransfuserEncoder(self._config)

    @property
    def config(self) -> dict:
        return self._config

    def name(self) -> str:
        return "ltf" if self._config["latent"] else "transfuser"

    def initialize(self) -> None:
        load_if_given(self, self._checkpoint_path)

    def get_sensor_config(self) -> SensorConfig:
        return transfuser_sensor_config(self._config)

    def get_feature_builders(self) -> list[AbstractFeatureBuilder]:
        return [TransfuserFeatureBuilder(self._config)]

    def get_target_builders(self) -> list[AbstractTargetBuilder]:
        return [TransfuserTargetBuilder(self._config)]

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self._transfuser_model(features)

    def compute_loss(self, features, targets, predictions) -> torch.Tensor:
        return transfuser_loss(targets, predictions, self._config)["loss"]

    def compute_loss_terms(self, features, targets, predictions) -> dict[str, torch.Tensor]:
        """The total and each unweighted term, for logging."""
        return transfuser_loss(targets, predictions, self._config)

    def get_optimizers(self):
        return torch.optim.Adam(self._transfuser_model.parameters(), lr=self._config["lr"])


@register_agent("ltf")
def _ltf(config: dict) -> TransfuserAgent:
    if config.get("latent") is False:
        raise ValueError("agent 'ltf' is TransFuser with latent=True; the config says latent=false")
    return TransfuserAgent({**config, "latent": True})
