"""Agents: NAVSIM's `AbstractAgent` interface, the TransFuser / Latent TransFuser and ego-status MLP baselines, and the
registry every tool builds agents from (`build_agent(name, config)`).

The interface mirrors NAVSIM's method for method (docs/data_format.md) so that a NAVSIM agent ports in minutes,
and the baselines keep NAVSIM's parameter names so that its published Lightning checkpoints (`agent.<param>` keys)
load through `initialize()` unchanged.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import nn

from e2e.encoder import TransfuserEncoder, transfuser_config
from e2e.features import (AbstractFeatureBuilder, AbstractTargetBuilder, EgoStatusFeatureBuilder,
                          TrajectoryTargetBuilder, TransfuserFeatureBuilder, TransfuserTargetBuilder)
from e2e.losses import transfuser_loss
from e2e.training import load_weights
from navsim_io.config import ConfigError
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
    problem with the file (missing, truncated, unsafe, mismatching) raises e2e.training.CheckpointError naming it.
    """
    if checkpoint_path:
        load_weights(agent, checkpoint_path, strict=True, key="checkpoint_path",
                     strict_hint="the checkpoint must be of this agent with the same model config")


def _split_common(config: dict) -> tuple[str | None, dict]:
    rest = dict(config)
    rest.pop("agent", None)
    return rest.pop("checkpoint_path", None), rest


class TransfuserAgent(AbstractAgent):
    """NAVSIM's TransFuser; with `latent=True` the Latent TransFuser (LTF: no LiDAR, a learned BEV latent)."""

    def __init__(self, config: dict | None = None):
        self._checkpoint_path, model_config = _split_common(config or {})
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
        current = [3]  # NAVSIM [main]: the three front cameras (+ LiDAR unless latent) of history frame 3
        return SensorConfig(cam_f0=current, cam_l0=current, cam_l1=False, cam_l2=False, cam_r0=current,
                            cam_r1=False, cam_r2=False, cam_b0=False,
                            lidar_pc=False if self._config["latent"] else current)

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


EGO_MLP_DEFAULTS: dict[str, Any] = {"hidden_layer_dim": 512, "lr": 1e-4, "num_poses": 8}


class EgoStatusMLPAgent(AbstractAgent):
    """NAVSIM's ego-status MLP: [v, a, cmd] of the current frame -> 8 poses, no sensors."""

    def __init__(self, config: dict | None = None):
        self._checkpoint_path, rest = _split_common(config or {})
        unknown = sorted(set(rest) - set(EGO_MLP_DEFAULTS))
        if unknown:
            raise KeyError(f"unknown ego_mlp config key(s) {unknown} (known: {sorted(EGO_MLP_DEFAULTS)})")
        self._config = {**EGO_MLP_DEFAULTS, **rest}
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


# ------------------------------------------------------------------------------------------------------- registry
AGENT_REGISTRY: dict[str, Callable[[dict], AbstractAgent]] = {}
# Modules that register agents of their own (they import this module, so they are imported on first use of the
# registry, not here).
AGENT_MODULES = ("e2e.demo_agent",)
# The training tool's section of an agent YAML (configs/*.yaml), not part of the agent's config.
TOOL_SECTIONS = ("train",)


def load_agent_modules() -> None:
    """Import every module in AGENT_MODULES, so that each agent name is registered whatever the caller imported."""
    for module in AGENT_MODULES:
        importlib.import_module(module)


def register_agent(name: str, factory: Callable[[dict], AbstractAgent]) -> None:
    """Make `build_agent(name, config)` construct an agent with `factory(config)`; a name is registered once."""
    if name in AGENT_REGISTRY and AGENT_REGISTRY[name] is not factory:
        raise ValueError(f"agent name '{name}' is already registered")
    AGENT_REGISTRY[name] = factory


def build_agent(name: str, config: dict | None = None) -> AbstractAgent:
    """The agent called `name`, from its config dict (the agent YAML: `agent`, `checkpoint_path`, model keys)."""
    config = dict(config or {})
    if config.get("agent") not in (None, name):
        raise ValueError(f"build_agent('{name}'): the config is for agent '{config['agent']}'")
    load_agent_modules()
    if name not in AGENT_REGISTRY:
        raise KeyError(f"unknown agent '{name}' (known: {', '.join(sorted(AGENT_REGISTRY))})")
    return AGENT_REGISTRY[name](config)


def agent_section(loaded: dict, source: str = "config") -> dict:
    """The agent config in a YAML: the `agent:` mapping of a run's saved config.yaml, or an agent YAML
    (configs/*.yaml: `agent: <name>` + model keys) without the training tool's `train:` section."""
    if isinstance(loaded.get("agent"), dict):
        return dict(loaded["agent"])
    if isinstance(loaded.get("agent"), str):
        return {k: v for k, v in loaded.items() if k not in TOOL_SECTIONS}
    raise ConfigError(f"{source}: needs a top-level 'agent' (an agent name, as in configs/*.yaml, or the agent "
                     f"section of a saved config.yaml)")


def _ltf(config: dict) -> TransfuserAgent:
    if config.get("latent") is False:
        raise ValueError("agent 'ltf' is TransFuser with latent=True; the config says latent=false")
    return TransfuserAgent({**config, "latent": True})


register_agent("transfuser", TransfuserAgent)
register_agent("ltf", _ltf)
register_agent("ego_mlp", EgoStatusMLPAgent)
