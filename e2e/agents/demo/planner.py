"""DeMo-E2E++ decoupled planner (docs/model.md): state-consistency queries, mode-localization queries and their
hybrid coupling, refined in cascade with deformable attention over the dense TransFuser BEV.

Consumes the TransFuser encoder's output dict (``bev_tokens`` (B, 64, C), ``bev_feature_map`` (B, 64, 64, 64),
``agent_queries`` (B, 30, C), ``trajectory_query`` (B, C)) and the ego status vector (B, 8).  Context tokens:
F_bev = the BEV tokens, F_agent = the agent queries, F_ego = MLP(ego status) + the encoder's decoded ego query
(``use_ego_query``: the ego query has already attended to the BEV in the TransFuser decoder).  All sizes come from
the config, so the same code runs the paper setting (K 20, T 8, C 256) and a small CPU setting.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from e2e.layers.attention import AttentionBlock, feed_forward
from e2e.layers.deform_attn import DeformableBEVAttention
from e2e.layers.mamba import MambaStack
from navsim_io.config import merge
from navsim_io.pdm.score_parts import weighted_score
from navsim_io.pdm.vocabulary import VOCABULARY_COLUMNS

PLANNER_DEFAULTS: dict = {
    "d_model": 256,  # C; must equal the encoder's d_model
    "num_modes": 20,  # K
    "num_poses": 8,  # T: one state query per output pose
    "time_step": 0.5,  # seconds between poses, fed to the state-query time embedding
    "num_heads": 8,
    "ffn_dim": 1024,
    "dropout": 0.1,
    "norm_first": True,  # pre-norm attention blocks (DeMo); False = post-norm (TransFuser)
    "state_cross_layers": 2,
    "state_mamba_layers": 2,
    "mode_cross_layers": 3,
    "mode_self_layers": 3,
    "hybrid_layers": 3,  # cascade depth; each layer refines the waypoints of the previous one
    "deform_heads": 8,
    "deform_points": 4,
    "d_state": 16,
    "d_conv": 4,
    "expand": 2,
    "mamba_scan": "auto",  # auto | fused | parallel | reference (see e2e.layers.mamba)
    "bev_range": 32.0,  # metres from the ego to the BEV map edge
    "bev_channels": 64,  # channels of the encoder's bev_feature_map
    "status_dim": 8,
    "use_ego_query": True,  # add the encoder's decoded trajectory_query to F_ego
    "ego_norm": False,  # LayerNorm on F_ego: the raw status (m/s, m/s^2, one-hot) and the ego query differ in scale
    "ego_state_queries": False,  # add F_ego to the state queries too (the mode queries always get it)
    # Output parametrisation: "none" = waypoints regressed directly (the paper); "constant_velocity" = the heads
    # predict offsets from the constant-velocity rollout of the current ego velocity (an anchor prior, as
    # DiffusionDrive's anchors), so the network learns only the manoeuvre, not the speed it is told.
    "motion_prior": "none",
    # Anchored modes: the K modes start from a k-means vocabulary of the training split's ground-truth trajectories
    # (e2e.anchors; fitted by the training job, a buffer saved with the checkpoint): mode queries are built from
    # the anchors, trajectories are offsets from them, and the winner-take-all label is the nearest anchor,
    # shared by every cascade layer.
    "mode_anchors": False,
    # PDM-aware mode scoring (Hydra-MDP's idea): "off", or the metric ("v1.1" | "v2") whose sub-scores of every
    # mode each cascade layer learns to predict (targets from the project's scorer); the driven mode maximises
    # log(predicted score) + selection_imitation_weight * log softmax(imitation scores).
    "pdm_scoring": "off",
    # What the PDM heads learn the scores of: "modes" = the layer's own predicted modes, scored at every training
    # step (what is driven); "anchors" = the fixed anchors, scored once per scene (needs mode_anchors).
    "pdm_targets": "modes",
    "selection_imitation_weight": 1.0,
    # A second training stage (e2e.pdm_head_refit): after training, the last cascade layer's PDM head (the one the
    # driven mode is chosen by) is trained for this many more epochs on the scored final modes of the training
    # scenes, everything else frozen; 0 = off. Needs pdm_scoring and pdm_targets: modes.
    "pdm_refit_epochs": 0,
    # The score heads (imitation and PDM) also read the encoder's own perception outputs along each mode's
    # trajectory: the predicted BEV semantic class probabilities at every waypoint and the distance from every
    # waypoint to the nearest detected agent (both detached): what drivable-area and collision scores hinge on,
    # handed to the heads explicitly instead of being rediscovered in the pooled features. With the encoder's
    # dense detection (encoder.dense_detection) the agents are its detections, moved at their detected velocity to
    # each waypoint's time; otherwise the query head's boxes, where they are now.
    "perception_features": False,
    # With perception_features: also the current LiDAR sweep's above-ground occupancy near every waypoint (the
    # encoder's input raster, not a prediction): a short CPU training does not teach the agent head to detect
    # (recall ~3 % within 2 m after 10 epochs), so the collision heads get the obstacles from the sensor itself.
    "perception_lidar": False,
    # With perception_features: also the encoder's forecast occupancy (encoder.occupancy_forecast) of each
    # waypoint's own future time near that waypoint: whether the place will be taken when the ego gets there.
    "perception_occupancy": False,
    # Ablation switches of the paper's components (docs/model.md, 'Ablations').
    "state_queries": True,  # False: no state-consistency branch; hybrid queries = mode queries + time embedding
    "mode_queries": True,  # False: no mode-localization branch; hybrid queries = state queries + mode embeddings
    "temporal_mixer": "mamba",  # mamba | attention (bidirectional self-attention over T instead of Mamba)
    "deformable_attention": True,  # False: the cascade does not sample the dense BEV map
}
MOTION_PRIORS = ("none", "constant_velocity")
TEMPORAL_MIXERS = ("mamba", "attention")
PDM_TARGETS = ("modes", "anchors")
STATUS_VELOCITY = slice(4, 6)  # status_feature = driving_command(4) + velocity(2) + acceleration(2), ego frame


def resolve_planner_config(config: dict | None) -> dict:
    """Defaults overlaid with ``config``; an unknown key is an error that names it."""
    resolved = merge(PLANNER_DEFAULTS, config or {}, strict=True, source="planner config")
    if resolved["pdm_scoring"] is False:  # YAML and key=value overrides read a bare `off` as false
        resolved["pdm_scoring"] = "off"
    if resolved["motion_prior"] not in MOTION_PRIORS:
        raise ValueError(f"planner config 'motion_prior' = {resolved['motion_prior']!r}; known: {MOTION_PRIORS}")
    if resolved["hybrid_layers"] < 1:
        raise ValueError("planner config 'hybrid_layers' must be >= 1: the cascade produces the final modes")
    if resolved["temporal_mixer"] not in TEMPORAL_MIXERS:
        raise ValueError(f"planner config 'temporal_mixer' = {resolved['temporal_mixer']!r}; known: {TEMPORAL_MIXERS}")
    if resolved["pdm_scoring"] not in ("off", *VOCABULARY_COLUMNS):
        raise ValueError(f"planner config 'pdm_scoring' = {resolved['pdm_scoring']!r}; known: "
                         f"{('off', *VOCABULARY_COLUMNS)}")
    if resolved["pdm_targets"] not in PDM_TARGETS:
        raise ValueError(f"planner config 'pdm_targets' = {resolved['pdm_targets']!r}; known: {PDM_TARGETS}")
    if resolved["pdm_scoring"] != "off" and resolved["pdm_targets"] == "anchors" and not resolved["mode_anchors"]:
        raise ValueError("planner config 'pdm_targets: anchors' needs 'mode_anchors': true (the heads learn the "
                         "scores of the anchors)")
    if resolved["pdm_refit_epochs"] and (resolved["pdm_scoring"] == "off" or resolved["pdm_targets"] != "modes"):
        raise ValueError("planner config 'pdm_refit_epochs' refits the PDM head on the scored final modes: it needs "
                         "'pdm_scoring' (v1.1 or v2) and 'pdm_targets: modes'")
    for key in ("perception_lidar", "perception_occupancy"):
        if resolved[key] and not resolved["perception_features"]:
            raise ValueError(f"planner config '{key}: true' needs 'perception_features: true'")
    if not (resolved["state_queries"] or resolved["mode_queries"]):
        raise ValueError("planner config: 'state_queries' and 'mode_queries' cannot both be false")
    return resolved


def pdm_columns(metric: str) -> tuple[str, ...]:
    """The sub-scores a PDM-aware head predicts (every column the score combines; not the score itself)."""
    return tuple(c for c in VOCABULARY_COLUMNS[metric] if c != "score")


PERCEPTION_CHANNELS = 7 + 1  # BEV semantic class probabilities + distance to the nearest detected agent
AGENT_DISTANCE_SCALE = 20.0  # metres; distances are clipped there
OBSTACLE_RADIUS = 1.5  # metres: LiDAR occupancy counts within this square half-width of a waypoint (~ a half car)


def perception_along(xy: torch.Tensor, perception: dict) -> torch.Tensor:
    """(B, K, T, 8 [+ 1 + 1]) perception at the waypoints xy (B, K, T, 2), ego frame: the semantic probabilities
    ``semantic`` (B, 7, H, W), rows along x from 0, columns along y centred, ``pixel_size`` m, bilinear, zero
    outside the map; and min over agents of (distance to the agent's centre + 20 m x (1 - its detection
    probability)), clipped at 20 m and scaled to 0..1 (``agents`` (B, N, >=2) xy, ``agent_probs`` (B, N); with
    ``agent_velocities`` (B, N, 2) the agents are first moved to each waypoint's time ``times`` (T,)); then the
    LiDAR occupancy (``lidar``) and the forecast occupancy (``occupancy``) when given."""
    semantic, size = perception["semantic"], perception["pixel_size"]
    grid = _semantic_grid(xy, semantic.shape[-2:], size).flatten(1, 2)[:, :, None]  # (B, K*T, 1, 2)
    sampled = F.grid_sample(semantic, grid.to(semantic.dtype), align_corners=False).squeeze(-1)  # (B, 7, K*T)
    sampled = sampled.transpose(1, 2).reshape(*xy.shape[:-1], semantic.shape[1])
    agents = perception["agents"][..., :2].to(xy.dtype)  # (B, N, 2)
    if "agent_velocities" in perception:  # where each agent will be at each waypoint's time, constant velocity
        times = perception["times"].to(xy.dtype).reshape(1, -1, 1, 1)
        agents = agents[:, None] + times * perception["agent_velocities"].to(xy.dtype)[:, None]  # (B, T, N, 2)
        gap = (xy[:, :, :, None] - agents[:, None]).norm(dim=-1)  # (B, K, T, N)
    else:
        gap = torch.cdist(xy.flatten(1, 2), agents).view(*xy.shape[:-1], -1)
    gap = gap + AGENT_DISTANCE_SCALE * (1.0 - perception["agent_probs"].to(xy.dtype))[:, None, None]
    nearest = gap.min(dim=-1).values.clamp(max=AGENT_DISTANCE_SCALE) / AGENT_DISTANCE_SCALE
    channels = [sampled, nearest[..., None]]
    if "lidar" in perception:
        channels.append(lidar_occupancy_along(xy, perception["lidar"], perception["lidar_range"]))
    if "occupancy" in perception:
        channels.append(forecast_occupancy_along(xy, perception["occupancy"], size))
    return torch.cat(channels, dim=-1)


def _semantic_grid(xy: torch.Tensor, hw: tuple[int, int], size: float) -> torch.Tensor:
    """grid_sample coordinates (..., 2) of ego-frame points xy (..., 2) on the BEV semantic grid: rows along x
    from 0, columns along y centred, `size` metres per pixel."""
    h, w = hw
    u = 2.0 * (xy[..., 1] / size + w / 2) / w - 1.0  # grid_sample x indexes columns (ego y)
    v = 2.0 * (xy[..., 0] / size) / h - 1.0
    return torch.stack([u, v], dim=-1)


def forecast_occupancy_along(xy: torch.Tensor, occupancy: torch.Tensor, size: float) -> torch.Tensor:
    """(B, K, T, 1) the largest forecast occupancy within OBSTACLE_RADIUS of waypoint t of each mode, read from
    the forecast of that waypoint's own time: ``occupancy`` (B, T, H, W) probabilities on the semantic grid."""
    b, t = occupancy.shape[:2]
    radius = round(OBSTACLE_RADIUS / size)
    pooled = occupancy.to(xy.dtype).flatten(0, 1)[:, None]  # (B*T, 1, H, W)
    if radius > 0:
        pooled = F.max_pool2d(pooled, 2 * radius + 1, stride=1, padding=radius)
    grid = _semantic_grid(xy, occupancy.shape[-2:], size).transpose(1, 2).flatten(0, 1)[:, :, None]  # (B*T, K, 1, 2)
    sampled = F.grid_sample(pooled, grid, align_corners=False).view(b, t, -1)  # (B, T, K)
    return sampled.transpose(1, 2)[..., None]


def lidar_occupancy_along(xy: torch.Tensor, lidar: torch.Tensor, lidar_range: float) -> torch.Tensor:
    """(B, K, T, 1) the largest above-ground LiDAR occupancy within OBSTACLE_RADIUS of each waypoint xy (B, K, T,
    2), bilinear between pixels, zero off the raster. ``lidar`` (B, C, nx, ny) is TransFuser's LiDAR feature: rows
    along x, columns along y, both over [-lidar_range, lidar_range], the last channel above ground."""
    above = lidar[:, -1:].to(xy.dtype)
    radius = round(OBSTACLE_RADIUS * above.shape[-2] / (2.0 * lidar_range))
    if radius > 0:
        above = F.max_pool2d(above, 2 * radius + 1, stride=1, padding=radius)
    grid = torch.stack([xy[..., 1], xy[..., 0]], dim=-1).flatten(1, 2)[:, :, None] / lidar_range
    sampled = F.grid_sample(above, grid, align_corners=False)  # (B, 1, K*T, 1)
    return sampled.view(*xy.shape[:-1], 1)


def temporal_mixer(cfg: dict, n_layers: int) -> nn.Module:
    """Bidirectional mixing along T: DeMo's Mamba stack, or (ablation) as many self-attention blocks."""
    c = cfg["d_model"]
    if cfg["temporal_mixer"] == "mamba":
        return MambaStack(c, n_layers, bidirectional=True, scan=cfg["mamba_scan"], d_state=cfg["d_state"],
                          d_conv=cfg["d_conv"], expand=cfg["expand"])
    return nn.Sequential(*(AttentionBlock(c, cfg["num_heads"], 0, cfg["dropout"], cfg["norm_first"])
                           for _ in range(n_layers)))


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


def _pose(raw: torch.Tensor) -> torch.Tensor:
    """(..., 3) head output -> (x, y, heading) with heading = tanh * pi, as TransFuser's trajectory head."""
    return torch.cat([raw[..., :2], torch.tanh(raw[..., 2:3]) * math.pi], dim=-1)


class HybridCouplingLayer(nn.Module):
    """One cascade layer over hybrid queries (B, K, T, C), each told its current waypoint: cross-attention to
    [F_agent, F_ego], self-attention over all K*T tokens, mode self-attention at each t, bidirectional Mamba over T
    per mode, deformable BEV attention around each query's waypoint, one FFN (a DETR-style decoder layer: over K*T
    tokens, an FFN after every attention would dominate the cost), then heads that refine the waypoints (offsets
    from the detached reference) and score the modes (max over T)."""

    def __init__(self, cfg: dict):
        super().__init__()
        c, heads, ffn, drop, pre = (cfg["d_model"], cfg["num_heads"], cfg["ffn_dim"], cfg["dropout"],
                                    cfg["norm_first"])
        self.norm_first, self.bev_range = pre, cfg["bev_range"]
        # Tells each query where its waypoint currently is, so the layer can refine it (DETR-style query position).
        self.waypoint_embedding = _mlp(2, c, c)
        self.interaction_cross = AttentionBlock(c, heads, 0, drop, pre, cross=True)
        self.hybrid_self = AttentionBlock(c, heads, 0, drop, pre)
        self.mode_self = AttentionBlock(c, heads, 0, drop, pre)
        self.temporal_name = f"temporal_{cfg['temporal_mixer']}"  # temporal_mamba (the paper) | temporal_attention
        setattr(self, self.temporal_name, temporal_mixer(cfg, 1))
        if cfg["deformable_attention"]:
            self.deform = DeformableBEVAttention(c, cfg["deform_heads"], cfg["deform_points"], cfg["bev_range"])
            self.norm_deform = nn.LayerNorm(c)
        self.ffn = feed_forward(c, ffn, drop)
        self.norm_ffn = nn.LayerNorm(c)
        self.dropout = nn.Dropout(drop)
        self.traj_head = _mlp(c, c, 3)
        self.score_head = _mlp(c, c, 1)
        if cfg["pdm_scoring"] != "off":
            self.pdm_head = _mlp(c, c, len(pdm_columns(cfg["pdm_scoring"])))
        if cfg["perception_features"]:
            extra = int(cfg["perception_lidar"]) + int(cfg["perception_occupancy"])
            self.perception_embedding = _mlp(PERCEPTION_CHANNELS + extra, c, c)

    def _residual(self, x: torch.Tensor, fn, norm: nn.LayerNorm) -> torch.Tensor:
        if self.norm_first:
            return x + self.dropout(fn(norm(x)))
        return norm(x + self.dropout(fn(x)))

    def forward(self, q: torch.Tensor, interaction: torch.Tensor, dense_bev: torch.Tensor | None,
                ref_xy: torch.Tensor, perception: dict | None = None):
        """Returns the refined queries, trajectories (B, K, T, 3), imitation scores (B, K) and the PDM sub-score
        logits (B, K, M) (None without PDM-aware scoring)."""
        b, k, t, c = q.shape
        q = q + self.waypoint_embedding(ref_xy.detach() / self.bev_range)
        x = self.interaction_cross(q.reshape(b, k * t, c), interaction)
        x = self.hybrid_self(x)
        x = x.view(b, k, t, c).transpose(1, 2).reshape(b * t, k, c)
        x = self.mode_self(x)
        x = x.view(b, t, k, c).transpose(1, 2).reshape(b * k, t, c)
        x = getattr(self, self.temporal_name)(x).view(b, k * t, c)
        if dense_bev is not None:
            ref = ref_xy.detach().reshape(b, k * t, 2)
            x = self._residual(x, lambda y: self.deform(y, ref, dense_bev), self.norm_deform)
        x = self._residual(x, self.ffn, self.norm_ffn).view(b, k, t, c)
        raw = self.traj_head(x)
        trajectory = _pose(torch.cat([ref_xy.detach() + raw[..., :2], raw[..., 2:3]], dim=-1))
        scored = x
        if perception is not None:
            scored = x + self.perception_embedding(perception_along(trajectory[..., :2].detach(), perception))
        pooled = scored.max(dim=2).values
        pdm_logits = self.pdm_head(pooled) if hasattr(self, "pdm_head") else None
        return x, trajectory, self.score_head(pooled).squeeze(-1), pdm_logits


class DeMoPlanner(nn.Module):
    """Decoupled multi-mode planner; see the module docstring.  ``forward`` returns

    ``trajectory`` (B, T, 3) the selected mode, ``mode_trajectories`` (B, K, T, 3) and ``mode_scores`` (B, K)
    imitation logits of the last cascade layer, ``selection_scores`` (B, K) what the selection maximised,
    ``layer_trajectories`` (L, B, K, T, 3) / ``layer_scores`` (L, B, K) of every cascade layer, the auxiliary
    ``ts_trajectory`` (B, T, 3) (with state queries), ``m_trajectories`` (B, K, T, 3) and ``m_scores`` (B, K)
    (with mode queries), and with PDM-aware scoring ``layer_pdm_logits`` (L, B, K, M) and ``pdm_predicted`` (B, K).
    """

    def __init__(self, config: dict | None = None, bev_pixel_size: float = 0.25):
        """``bev_pixel_size``: metres per pixel of the encoder's BEV semantic map (perception_features only)."""
        super().__init__()
        cfg = resolve_planner_config(config)
        self.config, self.bev_pixel_size = cfg, bev_pixel_size
        c, heads, ffn, drop, pre = (cfg["d_model"], cfg["num_heads"], cfg["ffn_dim"], cfg["dropout"],
                                    cfg["norm_first"])
        k, t = cfg["num_modes"], cfg["num_poses"]
        self.num_modes, self.num_poses = k, t

        # Context tokens (the encoder's bev_tokens already carry its learned position embedding).
        self.ego_mlp = _mlp(cfg["status_dim"], c, c)
        self.ego_norm = nn.LayerNorm(c) if cfg["ego_norm"] else nn.Identity()
        if cfg["deformable_attention"]:
            # Per-pixel Linear(C + bev_channels -> C) on [upsampled tokens, FPN map], split in its two column
            # blocks: the token block commutes with bilinear upsampling, so it runs on the 64 tokens, not 64x64 pixels.
            self.bev_token_proj = nn.Linear(c, c)
            self.bev_fpn_proj = nn.Linear(cfg["bev_channels"], c, bias=False)
            self.bev_norm = nn.LayerNorm(c)

        # State consistency: time-embedded queries -> cross-attention -> bidirectional Mamba over T.
        self.register_buffer("times", cfg["time_step"] * torch.arange(1, t + 1, dtype=torch.float32)[:, None],
                             persistent=False)
        self.time_mlp = nn.Sequential(nn.Linear(1, c // 2), nn.GELU(), nn.Linear(c // 2, c))
        if cfg["state_queries"]:
            self.state_cross = nn.ModuleList(AttentionBlock(c, heads, ffn, drop, pre, cross=True)
                                             for _ in range(cfg["state_cross_layers"]))
            self.state_temporal_name = f"state_{cfg['temporal_mixer']}"  # state_mamba (the paper) | state_attention
            setattr(self, self.state_temporal_name, temporal_mixer(cfg, cfg["state_mamba_layers"]))
            self.state_head = _mlp(c, c, 3)

        # Mode localization: learned mode embeddings (+ the anchors' encoding) + F_ego -> cross-attention -> mode
        # self-attention.
        self.mode_embedding = nn.Embedding(k, c)
        if cfg["mode_anchors"]:
            # Filled by the training job (e2e.anchors.fit_anchors); persistent, so a checkpoint carries them.
            self.register_buffer("anchors", torch.zeros(k, t, 3))
            self.anchor_encoder = _mlp(2 * t, c, c)
        if cfg["mode_queries"]:
            self.mode_cross = nn.ModuleList(AttentionBlock(c, heads, ffn, drop, pre, cross=True)
                                            for _ in range(cfg["mode_cross_layers"]))
            self.mode_self = nn.ModuleList(AttentionBlock(c, heads, ffn, drop, pre)
                                           for _ in range(cfg["mode_self_layers"]))
            self.mode_head = _mlp(c, 2 * c, t * 3)
            self.mode_score_head = _mlp(c, c, 1)

        # Hybrid coupling, refined in cascade.
        self.hybrid = nn.ModuleList(HybridCouplingLayer(cfg) for _ in range(cfg["hybrid_layers"]))

    def set_anchors(self, anchors: torch.Tensor) -> None:
        """Install the (K, T, 3) vocabulary the modes start from (mode_anchors only)."""
        if not self.config["mode_anchors"]:
            raise ValueError("DeMoPlanner: set_anchors needs planner config 'mode_anchors': true")
        anchors = torch.as_tensor(anchors, dtype=self.anchors.dtype)
        if anchors.shape != self.anchors.shape:
            raise ValueError(f"DeMoPlanner: anchors of shape {tuple(anchors.shape)}, expected "
                             f"{tuple(self.anchors.shape)} (num_modes, num_poses, 3)")
        self.anchors.copy_(anchors)

    def _check_inputs(self, encoder_out: dict, status_feature: torch.Tensor) -> None:
        c = self.config["d_model"]
        expected = {"bev_tokens": (None, c), "agent_queries": (None, c),
                    "bev_feature_map": (self.config["bev_channels"], None, None)}
        if self.config["perception_features"]:
            expected.update({"bev_semantic_map": (PERCEPTION_CHANNELS - 1, None, None), "agent_states": (None, None),
                             "agent_labels": (None,)})
        if self.config["use_ego_query"]:
            expected["trajectory_query"] = (c,)
        for key, shape in expected.items():
            if key not in encoder_out:
                raise KeyError(f"DeMoPlanner: encoder output lacks {key!r} (has {sorted(encoder_out)})")
            got = tuple(encoder_out[key].shape[1:])
            if len(got) != len(shape) or any(e is not None and e != s for e, s in zip(shape, got)):
                raise ValueError(f"DeMoPlanner: encoder output {key!r} has shape {tuple(encoder_out[key].shape)}, "
                                 f"expected (B, {', '.join('*' if e is None else str(e) for e in shape)})")
        n_tokens = encoder_out["bev_tokens"].shape[1]
        if math.isqrt(n_tokens) ** 2 != n_tokens:
            raise ValueError(f"DeMoPlanner: {n_tokens} bev_tokens do not form a square BEV grid")
        if status_feature.shape[1:] != (self.config["status_dim"],):
            raise ValueError(f"DeMoPlanner: status_feature has shape {tuple(status_feature.shape)}, "
                             f"expected (B, {self.config['status_dim']})")

    def dense_bev(self, f_bev: torch.Tensor, bev_feature_map: torch.Tensor) -> torch.Tensor:
        """BEV tokens upsampled to the FPN resolution, concatenated with the FPN map, projected per pixel to C
        (Linear, ReLU, LayerNorm as DiffusionDrive), returned as (B, C, H, W)."""
        b, n, c = f_bev.shape
        g = math.isqrt(n)  # row-major square grid, rows along ego x
        tokens = self.bev_token_proj(f_bev).transpose(1, 2).reshape(b, c, g, g)
        up = F.interpolate(tokens, size=bev_feature_map.shape[-2:], mode="bilinear", align_corners=False)
        dense = up.permute(0, 2, 3, 1) + self.bev_fpn_proj(bev_feature_map.to(up.dtype).permute(0, 2, 3, 1))
        return self.bev_norm(F.relu(dense)).permute(0, 3, 1, 2).contiguous()  # once here, not per grid_sample

    def motion_prior(self, status_feature: torch.Tensor) -> torch.Tensor:
        """(B, T, 3) prior the heads' outputs are offsets from: zeros, or the constant-velocity rollout of the ego
        velocity (x, y = v * t in the ego frame, heading 0)."""
        b, t = status_feature.shape[0], self.num_poses
        prior = status_feature.new_zeros(b, t, 3)
        if self.config["motion_prior"] == "constant_velocity":
            prior[..., :2] = status_feature[:, None, STATUS_VELOCITY] * self.times.to(prior.dtype)
        return prior

    def forward(self, encoder_out: dict, status_feature: torch.Tensor,
                lidar_feature: torch.Tensor | None = None) -> dict:
        """``lidar_feature``: TransFuser's LiDAR raster, read with ``perception_lidar`` only."""
        self._check_inputs(encoder_out, status_feature)
        f_bev = encoder_out["bev_tokens"]
        f_agent = encoder_out["agent_queries"]
        f_ego = self.ego_mlp(status_feature.to(f_bev.dtype))
        if self.config["use_ego_query"]:
            f_ego = f_ego + encoder_out["trajectory_query"]
        f_ego = self.ego_norm(f_ego)[:, None]
        context = torch.cat([f_bev, f_agent, f_ego], dim=1)
        interaction = torch.cat([f_agent, f_ego], dim=1)
        dense_bev = self.dense_bev(f_bev, encoder_out["bev_feature_map"]) \
            if self.config["deformable_attention"] else None
        b, k, t = f_bev.shape[0], self.num_modes, self.num_poses
        out: dict = {}

        q_s = self.time_mlp(self.times.to(f_bev.dtype))[None].expand(b, -1, -1)
        prior = self.motion_prior(status_feature.to(f_bev.dtype))
        if self.config["state_queries"]:
            if self.config["ego_state_queries"]:
                q_s = q_s + f_ego
            for block in self.state_cross:
                q_s = block(q_s, context)
            q_s = getattr(self, self.state_temporal_name)(q_s)
            out["ts_trajectory"] = _pose(self.state_head(q_s) + prior)

        q_m = self.mode_embedding.weight[None] + f_ego
        if self.config["mode_anchors"]:
            anchors = self.anchors.to(f_bev.dtype)
            q_m = q_m + self.anchor_encoder(anchors[..., :2].flatten(1) / self.config["bev_range"])[None]
            start = anchors[None].expand(b, -1, -1, -1)
        else:
            start = out.get("ts_trajectory", prior)
            start = start[:, None].expand(-1, k, -1, -1)
        if self.config["mode_queries"]:
            for block in self.mode_cross:
                q_m = block(q_m, context)
            for block in self.mode_self:
                q_m = block(q_m)
            base = anchors[None] if self.config["mode_anchors"] else prior[:, None]
            out["m_trajectories"] = _pose(self.mode_head(q_m).view(b, k, t, 3) + base)
            out["m_scores"] = self.mode_score_head(q_m).squeeze(-1)
            start = out["m_trajectories"]

        q_h = q_m[:, :, None] + q_s[:, None]
        ref_xy = start[..., :2]
        perception = None
        if self.config["perception_features"]:
            perception = {"semantic": encoder_out["bev_semantic_map"].detach().softmax(dim=1),
                          "pixel_size": self.bev_pixel_size}
            if "detected_agents" in encoder_out:  # the dense detection head's boxes, with their velocities
                detected = encoder_out["detected_agents"].detach()
                perception.update(agents=detected[..., :2], agent_velocities=detected[..., 5:7], times=self.times,
                                  agent_probs=encoder_out["detected_agent_probs"].detach())
            else:
                perception.update(agents=encoder_out["agent_states"].detach(),
                                  agent_probs=encoder_out["agent_labels"].detach().sigmoid())
            if self.config["perception_lidar"]:
                if lidar_feature is None:
                    raise KeyError("DeMoPlanner: 'perception_lidar' needs the LiDAR feature (a LiDAR encoder, not "
                                   "the latent TransFuser)")
                perception.update(lidar=lidar_feature, lidar_range=self.config["bev_range"])
            if self.config["perception_occupancy"]:
                if "bev_occupancy" not in encoder_out:
                    raise KeyError("DeMoPlanner: 'perception_occupancy' needs the encoder's occupancy forecast "
                                   "(encoder.occupancy_forecast: true)")
                perception["occupancy"] = encoder_out["bev_occupancy"].detach().sigmoid()
        layer_trajectories, layer_scores, layer_pdm = [], [], []
        for layer in self.hybrid:
            q_h, trajectories, scores, pdm_logits = layer(q_h, interaction, dense_bev, ref_xy, perception)
            ref_xy = trajectories[..., :2]
            layer_trajectories.append(trajectories)
            layer_scores.append(scores)
            layer_pdm.append(pdm_logits)
        mode_trajectories, mode_scores = layer_trajectories[-1], layer_scores[-1]
        selection = mode_scores
        if self.config["pdm_scoring"] != "off":
            out["layer_pdm_logits"] = torch.stack(layer_pdm)
            out["pdm_predicted"] = self.predicted_score(layer_pdm[-1])
            selection = (out["pdm_predicted"].clamp_min(1e-6).log()
                         + self.config["selection_imitation_weight"] * mode_scores.log_softmax(dim=1))
        best = selection.argmax(dim=1)
        out.update({
            "trajectory": mode_trajectories[torch.arange(b, device=best.device), best],
            "mode_trajectories": mode_trajectories,
            "mode_scores": mode_scores,
            "selection_scores": selection,
            "layer_trajectories": torch.stack(layer_trajectories),
            "layer_scores": torch.stack(layer_scores),
        })
        return out

    def predicted_score(self, pdm_logits: torch.Tensor) -> torch.Tensor:
        """(B, K) PDM score of each mode from its predicted sub-scores (B, K, M), combined by the metric's own
        formula (navsim_io.pdm.score_parts.weighted_score)."""
        metric = self.config["pdm_scoring"]
        probabilities = torch.sigmoid(pdm_logits.float())
        sub = {name: probabilities[..., i] for i, name in enumerate(pdm_columns(metric))}
        return weighted_score(sub, metric)
