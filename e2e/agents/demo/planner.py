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
}
MOTION_PRIORS = ("none", "constant_velocity")
STATUS_VELOCITY = slice(4, 6)  # status_feature = driving_command(4) + velocity(2) + acceleration(2), ego frame


def resolve_planner_config(config: dict | None) -> dict:
    """Defaults overlaid with ``config``; an unknown key is an error that names it."""
    resolved = merge(PLANNER_DEFAULTS, config or {}, strict=True, source="planner config")
    if resolved["motion_prior"] not in MOTION_PRIORS:
        raise ValueError(f"planner config 'motion_prior' = {resolved['motion_prior']!r}; known: {MOTION_PRIORS}")
    if resolved["hybrid_layers"] < 1:
        raise ValueError("planner config 'hybrid_layers' must be >= 1: the cascade produces the final modes")
    return resolved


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
        self.temporal_mamba = MambaStack(c, 1, bidirectional=True, scan=cfg["mamba_scan"], d_state=cfg["d_state"],
                                         d_conv=cfg["d_conv"], expand=cfg["expand"])
        self.deform = DeformableBEVAttention(c, cfg["deform_heads"], cfg["deform_points"], cfg["bev_range"])
        self.norm_deform = nn.LayerNorm(c)
        self.ffn = feed_forward(c, ffn, drop)
        self.norm_ffn = nn.LayerNorm(c)
        self.dropout = nn.Dropout(drop)
        self.traj_head = _mlp(c, c, 3)
        self.score_head = _mlp(c, c, 1)

    def _residual(self, x: torch.Tensor, fn, norm: nn.LayerNorm) -> torch.Tensor:
        if self.norm_first:
            return x + self.dropout(fn(norm(x)))
        return norm(x + self.dropout(fn(x)))

    def forward(self, q: torch.Tensor, interaction: torch.Tensor, dense_bev: torch.Tensor, ref_xy: torch.Tensor):
        b, k, t, c = q.shape
        q = q + self.waypoint_embedding(ref_xy.detach() / self.bev_range)
        x = self.interaction_cross(q.reshape(b, k * t, c), interaction)
        x = self.hybrid_self(x)
        x = x.view(b, k, t, c).transpose(1, 2).reshape(b * t, k, c)
        x = self.mode_self(x)
        x = x.view(b, t, k, c).transpose(1, 2).reshape(b * k, t, c)
        x = self.temporal_mamba(x).view(b, k * t, c)
        ref = ref_xy.detach().reshape(b, k * t, 2)
        x = self._residual(x, lambda y: self.deform(y, ref, dense_bev), self.norm_deform)
        x = self._residual(x, self.ffn, self.norm_ffn).view(b, k, t, c)
        raw = self.traj_head(x)
        trajectory = _pose(torch.cat([ref_xy.detach() + raw[..., :2], raw[..., 2:3]], dim=-1))
        scores = self.score_head(x.max(dim=2).values).squeeze(-1)
        return x, trajectory, scores


class DeMoPlanner(nn.Module):
    """Decoupled multi-mode planner; see the module docstring.  ``forward`` returns

    ``trajectory`` (B, T, 3) top-scoring mode, ``mode_trajectories`` (B, K, T, 3) and ``mode_scores`` (B, K) logits
    of the last cascade layer, ``layer_trajectories`` (L, B, K, T, 3) / ``layer_scores`` (L, B, K) of every cascade
    layer, and the auxiliary ``ts_trajectory`` (B, T, 3), ``m_trajectories`` (B, K, T, 3), ``m_scores`` (B, K).
    """

    def __init__(self, config: dict | None = None):
        super().__init__()
        cfg = resolve_planner_config(config)
        self.config = cfg
        c, heads, ffn, drop, pre = (cfg["d_model"], cfg["num_heads"], cfg["ffn_dim"], cfg["dropout"],
                                    cfg["norm_first"])
        k, t = cfg["num_modes"], cfg["num_poses"]
        self.num_modes, self.num_poses = k, t

        # Context tokens (the encoder's bev_tokens already carry its learned position embedding).
        self.ego_mlp = _mlp(cfg["status_dim"], c, c)
        self.ego_norm = nn.LayerNorm(c) if cfg["ego_norm"] else nn.Identity()
        # Per-pixel Linear(C + bev_channels -> C) on [upsampled tokens, FPN map], split in its two column blocks:
        # the token block commutes with bilinear upsampling, so it runs on the 64 tokens instead of 64x64 pixels.
        self.bev_token_proj = nn.Linear(c, c)
        self.bev_fpn_proj = nn.Linear(cfg["bev_channels"], c, bias=False)
        self.bev_norm = nn.LayerNorm(c)

        # State consistency: time-embedded queries -> cross-attention -> bidirectional Mamba over T.
        self.register_buffer("times", cfg["time_step"] * torch.arange(1, t + 1, dtype=torch.float32)[:, None],
                             persistent=False)
        self.time_mlp = nn.Sequential(nn.Linear(1, c // 2), nn.GELU(), nn.Linear(c // 2, c))
        self.state_cross = nn.ModuleList(AttentionBlock(c, heads, ffn, drop, pre, cross=True)
                                         for _ in range(cfg["state_cross_layers"]))
        self.state_mamba = MambaStack(c, cfg["state_mamba_layers"], bidirectional=True, scan=cfg["mamba_scan"],
                                      d_state=cfg["d_state"], d_conv=cfg["d_conv"], expand=cfg["expand"])
        self.state_head = _mlp(c, c, 3)

        # Mode localization: learned mode embeddings + F_ego -> cross-attention -> mode self-attention.
        self.mode_embedding = nn.Embedding(k, c)
        self.mode_cross = nn.ModuleList(AttentionBlock(c, heads, ffn, drop, pre, cross=True)
                                        for _ in range(cfg["mode_cross_layers"]))
        self.mode_self = nn.ModuleList(AttentionBlock(c, heads, ffn, drop, pre)
                                       for _ in range(cfg["mode_self_layers"]))
        self.mode_head = _mlp(c, 2 * c, t * 3)
        self.mode_score_head = _mlp(c, c, 1)

        # Hybrid coupling, refined in cascade.
        self.hybrid = nn.ModuleList(HybridCouplingLayer(cfg) for _ in range(cfg["hybrid_layers"]))

    def _check_inputs(self, encoder_out: dict, status_feature: torch.Tensor) -> None:
        c = self.config["d_model"]
        expected = {"bev_tokens": (None, c), "agent_queries": (None, c),
                    "bev_feature_map": (self.config["bev_channels"], None, None)}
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

    def forward(self, encoder_out: dict, status_feature: torch.Tensor) -> dict:
        self._check_inputs(encoder_out, status_feature)
        f_bev = encoder_out["bev_tokens"]
        f_agent = encoder_out["agent_queries"]
        f_ego = self.ego_mlp(status_feature.to(f_bev.dtype))
        if self.config["use_ego_query"]:
            f_ego = f_ego + encoder_out["trajectory_query"]
        f_ego = self.ego_norm(f_ego)[:, None]
        context = torch.cat([f_bev, f_agent, f_ego], dim=1)
        interaction = torch.cat([f_agent, f_ego], dim=1)
        dense_bev = self.dense_bev(f_bev, encoder_out["bev_feature_map"])
        b, k, t = f_bev.shape[0], self.num_modes, self.num_poses

        q_s = self.time_mlp(self.times.to(f_bev.dtype))[None].expand(b, -1, -1)
        if self.config["ego_state_queries"]:
            q_s = q_s + f_ego
        for block in self.state_cross:
            q_s = block(q_s, context)
        q_s = self.state_mamba(q_s)
        prior = self.motion_prior(status_feature.to(f_bev.dtype))
        ts_trajectory = _pose(self.state_head(q_s) + prior)

        q_m = self.mode_embedding.weight[None] + f_ego
        for block in self.mode_cross:
            q_m = block(q_m, context)
        for block in self.mode_self:
            q_m = block(q_m)
        m_trajectories = _pose(self.mode_head(q_m).view(b, k, t, 3) + prior[:, None])
        m_scores = self.mode_score_head(q_m).squeeze(-1)

        q_h = q_m[:, :, None] + q_s[:, None]
        ref_xy = m_trajectories[..., :2]
        layer_trajectories, layer_scores = [], []
        for layer in self.hybrid:
            q_h, trajectories, scores = layer(q_h, interaction, dense_bev, ref_xy)
            ref_xy = trajectories[..., :2]
            layer_trajectories.append(trajectories)
            layer_scores.append(scores)
        mode_trajectories, mode_scores = layer_trajectories[-1], layer_scores[-1]
        best = mode_scores.argmax(dim=1)
        return {
            "trajectory": mode_trajectories[torch.arange(b, device=best.device), best],
            "mode_trajectories": mode_trajectories,
            "mode_scores": mode_scores,
            "layer_trajectories": torch.stack(layer_trajectories),
            "layer_scores": torch.stack(layer_scores),
            "ts_trajectory": ts_trajectory,
            "m_trajectories": m_trajectories,
            "m_scores": m_scores,
        }
