"""DeMoE2EAgent: the TransFuser encoder (perception) + the DeMo-E2E++ decoupled planner, registered as "demo_e2e".

Config (the agent YAML, see configs/demo_e2e.yaml): ``agent``, ``checkpoint_path``, ``encoder`` (TransFuser keys,
e2e.agents.transfuser.model.TRANSFUSER_DEFAULTS), ``planner`` (e2e.agents.demo.planner.PLANNER_DEFAULTS), ``loss``
(``bev_weight``, ``agent_weight`` and e2e.agents.demo.losses.LOSS_DEFAULTS), ``lr``, ``weight_decay``.  Loss
(docs/model.md, 'Losses'):
L = w_bev L_bev + w_agent L_agent + w_ts L_ts + w_m L_m + w_final L_final, with TransFuser's BEV cross-entropy and
Hungarian-matched agent terms (L_agent = BCE + box L1) and the planner's winner-take-all terms.
"""

from __future__ import annotations

import torch

from e2e.agents.base import AbstractAgent, load_if_given
from e2e.agents.demo.losses import LOSS_DEFAULTS, mode_distances, planner_loss, resolve_loss_config
from e2e.agents.demo.planner import DeMoPlanner, resolve_planner_config
from e2e.agents.registry import register_agent
from e2e.agents.transfuser.agent import transfuser_sensor_config
from e2e.agents.transfuser.detection import dense_detection_loss
from e2e.agents.transfuser.features import TransfuserFeatureBuilder, TransfuserTargetBuilder
from e2e.agents.transfuser.loss import agent_detection_loss, bev_semantic_loss, occupancy_forecast_loss
from e2e.agents.transfuser.model import TransfuserEncoder, transfuser_config
from e2e.features import AbstractFeatureBuilder, AbstractTargetBuilder
from e2e.pdm_head_refit import refit_pdm_head
from navsim_io.config import merge
from navsim_io.scene import SensorConfig, TrajectorySampling

OPTIMIZER_DEFAULTS = {"lr": 1e-4, "weight_decay": 1e-4}
# The agent's config keys; the sections (None here) are completed by their own defaults. "train" is the training
# tool's section of the same YAML (the main job pops it); accepted here so that the YAML also works as an agent
# config elsewhere (tools/eval_navsim.py agent_config=...), and not used.
AGENT_DEFAULTS = {"agent": None, "checkpoint_path": None, "encoder": None, "planner": None, "loss": None,
                  **OPTIMIZER_DEFAULTS, "train": None}
PERCEPTION_LOSS_DEFAULTS = {"bev_weight": 1.0, "agent_weight": 1.0, "occupancy_weight": 1.0, "detection_weight": 1.0}


def planning_errors(trajectory: torch.Tensor, target: torch.Tensor,
                    mode_trajectories: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """ADE / FDE (m, xy) of the planned (top-scoring) trajectory: what the agent drives, unlike the winner-take-all
    terms that only see the nearest mode, so a planning metric that ``train.monitor`` can select checkpoints by.
    With the modes (B, K, T, >=2) also ``min_ade``, the ADE of the nearest mode: the gap between the two is what
    the scores lose by picking a worse mode."""
    target = target[..., :2].to(trajectory.dtype)
    error = torch.linalg.vector_norm(trajectory[..., :2] - target, dim=-1)
    errors = {"plan_ade": error.mean(), "plan_fde": error[:, -1].mean()}
    if mode_trajectories is not None:
        errors["min_ade"] = mode_distances(mode_trajectories, target).min(dim=1).values.mean()
    return errors


@register_agent("demo_e2e")
class DeMoE2EAgent(AbstractAgent):
    """TransFuser encoder + DeMoPlanner; forward returns the planner's outputs (``trajectory`` = best mode) and
    the encoder's perception outputs (``agent_states``, ``agent_labels``, ``bev_semantic_map``)."""

    def __init__(self, config: dict | None = None):
        config = merge(AGENT_DEFAULTS, config or {}, strict=True, source="demo_e2e config")
        self._checkpoint_path = config.get("checkpoint_path")
        encoder_cfg = transfuser_config(config.get("encoder"))
        planner_cfg = resolve_planner_config(config.get("planner"))
        loss_cfg = dict(config.get("loss") or {})
        perception_weights = {k: loss_cfg.pop(k, v) for k, v in PERCEPTION_LOSS_DEFAULTS.items()}
        loss_cfg = {**resolve_loss_config(loss_cfg), **perception_weights}
        for key, enc_key in (("d_model", "d_model"), ("num_poses", "num_poses"),
                             ("bev_channels", "bev_features_channels")):
            if planner_cfg[key] != encoder_cfg[enc_key]:
                raise ValueError(f"demo_e2e config: planner.{key} = {planner_cfg[key]} must equal "
                                 f"encoder.{enc_key} = {encoder_cfg[enc_key]}")
        radius = max(abs(encoder_cfg[k]) for k in ("lidar_min_x", "lidar_max_x", "lidar_min_y", "lidar_max_y"))
        if planner_cfg["bev_range"] != radius:
            raise ValueError(f"demo_e2e config: planner.bev_range = {planner_cfg['bev_range']} must equal the "
                             f"encoder's LiDAR range {radius}")
        if planner_cfg["perception_lidar"] and any(abs(encoder_cfg[k]) != radius for k in
                                                   ("lidar_min_x", "lidar_max_x", "lidar_min_y", "lidar_max_y")):
            raise ValueError("demo_e2e config: planner.perception_lidar reads the LiDAR raster as a square of "
                             f"+-{radius} m; the encoder's lidar_min/max_x/y must all be +-{radius}")
        if planner_cfg["perception_occupancy"] and not encoder_cfg["occupancy_forecast"]:
            raise ValueError("demo_e2e config: planner.perception_occupancy reads the encoder's occupancy forecast; "
                             "set encoder.occupancy_forecast: true")
        self._config = {"agent": "demo_e2e", "checkpoint_path": self._checkpoint_path, "encoder": encoder_cfg,
                        "planner": planner_cfg, "loss": loss_cfg,
                        **{k: config[k] for k in OPTIMIZER_DEFAULTS}}
        super().__init__(TrajectorySampling(num_poses=encoder_cfg["num_poses"], interval_length=0.5))
        # Same attribute name as TransfuserAgent, so NAVSIM / our TransFuser weights load into the encoder.
        self._transfuser_model = TransfuserEncoder(encoder_cfg)
        # TransFuser's own single-trajectory head is not used by DeMo: frozen, so neither AdamW nor DDP sees it.
        self._transfuser_model._trajectory_head.requires_grad_(False)
        self._planner = DeMoPlanner(planner_cfg, bev_pixel_size=encoder_cfg["bev_pixel_size"])
        self._mode_scorer = None  # training only: e2e.pdm_targets.ModeScorer (pdm_targets: modes)

    @property
    def config(self) -> dict:
        return self._config

    def name(self) -> str:
        return "demo_e2e"

    def initialize(self) -> None:
        load_if_given(self, self._checkpoint_path)

    def get_sensor_config(self) -> SensorConfig:
        return transfuser_sensor_config(self._config["encoder"])  # the encoder's inputs, as TransFuser

    def get_feature_builders(self) -> list[AbstractFeatureBuilder]:
        return [TransfuserFeatureBuilder(self._config["encoder"])]

    def get_target_builders(self) -> list[AbstractTargetBuilder]:
        return [TransfuserTargetBuilder(self._config["encoder"])]

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        encoded = self._transfuser_model(features)
        out = {k: encoded[k] for k in ("agent_states", "agent_labels", "bev_semantic_map", "bev_occupancy",
                                       "detection_heatmap", "detection_regression", "detected_agents",
                                       "detected_agent_probs") if k in encoded}
        out.update(self._planner(encoded, features["status_feature"], features.get("lidar_feature")))
        return out

    def compute_loss_terms(self, features, targets, predictions) -> dict[str, torch.Tensor]:
        """The weighted total ``loss`` and every term (perception terms unweighted), for the logs."""
        cfg = self._config["loss"]
        agent_class, agent_box = agent_detection_loss(targets, predictions, self._config["encoder"])
        bev = bev_semantic_loss(targets, predictions)
        planner_cfg = self._config["planner"]
        pdm_targets = targets.get("anchor_scores")
        if planner_cfg["pdm_scoring"] != "off" and planner_cfg["pdm_targets"] == "modes":
            if self._mode_scorer is None:
                raise RuntimeError("demo_e2e: PDM-aware scoring of the modes needs a scorer of the training "
                                   "scenes (set_mode_scorer; the training job installs one)")
            pdm_targets = self._mode_scorer(targets["scene_index"], predictions["layer_trajectories"])
        plan = planner_loss(predictions, targets["trajectory"], {k: cfg[k] for k in LOSS_DEFAULTS},
                            anchors=self._planner.anchors if planner_cfg["mode_anchors"] else None,
                            pdm_targets=pdm_targets)
        total = cfg["bev_weight"] * bev + cfg["agent_weight"] * (agent_class + agent_box) + plan.pop("loss")
        perception = {"bev_semantic": bev.detach(), "agent_class": agent_class.detach(),
                      "agent_box": agent_box.detach()}
        if self._config["encoder"]["occupancy_forecast"]:
            occupancy = occupancy_forecast_loss(targets, predictions)
            total = total + cfg["occupancy_weight"] * occupancy
            perception["occupancy"] = occupancy.detach()
        if self._config["encoder"]["dense_detection"]:
            heatmap, box = dense_detection_loss(targets, predictions, self._config["encoder"])
            total = total + cfg["detection_weight"] * (heatmap + box)
            perception.update(detection_heatmap=heatmap.detach(), detection_box=box.detach())
        return {"loss": total, **perception, **plan,
                **planning_errors(predictions["trajectory"].detach(), targets["trajectory"],
                                  predictions["mode_trajectories"].detach())}

    def compute_loss(self, features, targets, predictions) -> torch.Tensor:
        return self.compute_loss_terms(features, targets, predictions)["loss"]

    def training_request(self) -> dict | None:
        """What the training job must prepare (see AbstractAgent.training_request)."""
        planner = self._config["planner"]
        metric = None if planner["pdm_scoring"] == "off" else planner["pdm_scoring"]
        if not planner["mode_anchors"] and metric is None:
            return None
        return {"num_anchors": planner["num_modes"] if planner["mode_anchors"] else 0, "pdm_metric": metric,
                "pdm_targets": planner["pdm_targets"] if metric else None,
                "pdm_refit_epochs": planner["pdm_refit_epochs"]}

    def selection_pdm_head(self) -> torch.nn.Module:
        """The PDM head whose predicted score picks the driven mode: the last cascade layer's."""
        if self._config["planner"]["pdm_scoring"] == "off":
            raise ValueError("demo_e2e: no PDM head (planner pdm_scoring: off)")
        return self._planner.hybrid[-1].pdm_head

    def refit_selection(self, train_set, epochs: int, seed: int) -> dict:
        """The second training stage of planner option pdm_refit_epochs (e2e.pdm_head_refit) on ``train_set``
        (samples with ``scene_index``, scored by the installed mode scorer)."""
        if self._mode_scorer is None:
            raise RuntimeError("demo_e2e: the PDM-head refit scores the final modes with the mode scorer "
                               "(set_mode_scorer; the training job installs one)")
        return refit_pdm_head(self, train_set, self._mode_scorer, epochs, seed)

    def set_anchors(self, anchors: torch.Tensor) -> None:
        self._planner.set_anchors(anchors)

    def set_mode_scorer(self, scorer) -> None:
        self._mode_scorer = scorer

    def get_optimizers(self) -> torch.optim.Optimizer:
        """AdamW; no weight decay on 1-D parameters (biases, norms, Mamba D) and on Mamba's A_log."""
        decay, no_decay = [], []
        for name, param in self.named_parameters():
            if param.requires_grad:
                (no_decay if param.ndim <= 1 or name.endswith("A_log") else decay).append(param)
        groups = [{"params": decay, "weight_decay": self._config["weight_decay"]},
                  {"params": no_decay, "weight_decay": 0.0}]
        return torch.optim.AdamW(groups, lr=self._config["lr"])
