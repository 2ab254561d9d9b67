"""TransFuser: image + LiDAR ResNet branches fused by four GPT blocks, a BEV FPN, and the perception decoder.

A re-implementation of NAVSIM's `transfuser_backbone.py` / `transfuser_model.py` (docs/data_format.md) with the
same module names, so that NAVSIM's published checkpoints load (see `e2e.agents.base.load_if_given`), and with
the resolution and widths taken from the config, so that a small CPU model is the same code. `TransfuserEncoder`
returns both TransFuser's own outputs (trajectory, agents, BEV map) and the tokens the DeMo planner consumes.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import timm
import torch
import torch.nn.functional as F
from torch import nn

from e2e.agents.transfuser.detection import DenseDetectionHead, decode_detections
from e2e.agents.transfuser.features import lidar_resolution
from navsim_io.config import merge

# NAVSIM's TransfuserConfig (paper setting). `d_model` is NAVSIM's tf_d_model. Resolution-dependent values
# (fusion anchors, LiDAR raster size, BEV token count) are derived from these rather than stored twice.
TRANSFUSER_DEFAULTS: dict[str, Any] = {
    "latent": False,
    "latent_rad_thresh": 4 * math.pi / 9,
    "image_architecture": "resnet34",
    "lidar_architecture": "resnet34",
    "pretrained": False,
    "pretrained_path": None,
    "backbone_channels": None,      # None: the architecture's own widths (64, 128, 256, 512 for resnet34)
    "backbone_stem_width": None,    # deep-stem architectures only (e.g. resnet34d); timm's 7x7 stem is always 64
    "backbone_depths": None,        # None: the architecture's own block counts ((3, 4, 6, 3) for resnet34)
    "max_height_lidar": 100.0,
    "pixels_per_meter": 4.0,
    "hist_max_per_pixel": 5,
    "lidar_min_x": -32.0,
    "lidar_max_x": 32.0,
    "lidar_min_y": -32.0,
    "lidar_max_y": 32.0,
    "lidar_split_height": 0.2,
    "use_ground_plane": False,
    "camera_width": 1024,
    "camera_height": 256,
    "block_exp": 4,
    "n_layer": 2,
    "n_head": 4,
    "embd_pdrop": 0.1,
    "resid_pdrop": 0.1,
    "attn_pdrop": 0.1,
    "d_model": 256,
    "tf_d_ffn": 1024,
    "tf_num_layers": 3,
    "tf_num_head": 8,
    "tf_dropout": 0.0,
    "num_bounding_boxes": 30,
    "num_poses": 8,
    "trajectory_weight": 10.0,
    "agent_class_weight": 10.0,
    "agent_box_weight": 1.0,
    "bev_semantic_weight": 10.0,
    "num_bev_classes": 7,
    "bev_pixel_width": 256,
    "bev_pixel_height": 128,
    "bev_pixel_size": 0.25,
    "bev_features_channels": 64,
    "bev_down_sample_factor": 4,
    "bev_upsample_factor": 2,
    # "navsim": the semantic head reads the whole +-range feature map and is stretched onto the front-half target
    # (NAVSIM's layout, needed to load its checkpoints); "aligned": it reads only the feature rows ahead of the ego
    # (x >= 0), so every feature pixel is supervised with the labels of the place it covers, as the deformable
    # attention that samples it at metric positions assumes.
    "bev_semantic_layout": "navsim",
    # Beyond NAVSIM, both off by default (NAVSIM's checkpoints load only without them):
    # lidar_seq_len: how many LiDAR sweeps (the current one and those of the history frames before it, moved into
    # the current ego frame) the LiDAR branch stacks, so that it can see what moves (NAVSIM reads 1 sweep);
    # occupancy_forecast: a head that predicts, on the BEV semantic grid, where the moving agents will be at each
    # of the num_poses future times (BCE, weight occupancy_weight), reading the feature rows ahead of the ego (as
    # the 'aligned' layout): dense, collision-relevant supervision instead of box detection from a few BEV tokens.
    # dense_detection: a CenterNet-style head on the LiDAR stem (e2e.agents.transfuser.detection) that finds the
    # moving agents with their boxes and velocities, supervised per pixel (weight dense_detection_weight); the
    # planner's collision scores read its decoded detections instead of the query head's boxes.
    "lidar_seq_len": 1,
    "occupancy_forecast": False,
    "occupancy_weight": 10.0,
    "dense_detection": False,
    "dense_detection_channels": 32,
    "dense_detection_targets": 64,   # the nearest boxes kept as the target
    "dense_detections": 32,          # the strongest heatmap peaks decoded as detections
    "dense_detection_weight": 1.0,
    "lr": 1e-4,
}
BEV_SEMANTIC_LAYOUTS = ("navsim", "aligned")


def transfuser_config(overrides: dict | None = None) -> dict:
    """TRANSFUSER_DEFAULTS updated with `overrides`; an unknown key is an error naming it."""
    config = merge(TRANSFUSER_DEFAULTS, overrides or {}, strict=True, source="TransFuser config")
    nx, ny = lidar_resolution(config)
    for name, size in (("camera_height", config["camera_height"]), ("camera_width", config["camera_width"]),
                       ("LiDAR raster x", nx), ("LiDAR raster y", ny)):
        if size % 32:
            raise ValueError(f"TransFuser config: {name} = {size} must be a multiple of 32 (the ResNet stride)")
    if not 1 <= config["lidar_seq_len"] <= 4:
        raise ValueError(f"TransFuser config: lidar_seq_len = {config['lidar_seq_len']} must be 1..4 (the history "
                         "frames of a NAVSIM scene)")
    if config["dense_detection"] and config["latent"]:
        raise ValueError("TransFuser config: dense_detection reads the LiDAR branch; the latent TransFuser has none")
    layout = config["bev_semantic_layout"]
    if layout not in BEV_SEMANTIC_LAYOUTS:
        raise ValueError(f"TransFuser config: bev_semantic_layout = {layout!r}; known: {BEV_SEMANTIC_LAYOUTS}")
    # both read the feature rows ahead of the ego, so the BEV target must cover exactly that area
    readers = [what for on, what in ((layout == "aligned", "bev_semantic_layout = 'aligned'"),
                                     (config["occupancy_forecast"], "occupancy_forecast (its head reads them)"))
               if on]
    ahead = (config["bev_pixel_height"] * config["bev_pixel_size"], config["lidar_max_x"])
    across = (config["bev_pixel_width"] * config["bev_pixel_size"], config["lidar_max_y"] - config["lidar_min_y"])
    if readers and (ahead[0] != ahead[1] or across[0] != across[1] or config["lidar_min_x"] >= 0):
        raise ValueError(f"TransFuser config: {' and '.join(readers)} needs the BEV target to cover the LiDAR area "
                         f"ahead of the ego: target {ahead[0]} x {across[0]} m vs LiDAR x 0..{ahead[1]}, "
                         f"y {across[1]} m wide")
    return config


def rows_ahead(bev_feature_map: torch.Tensor, config: dict) -> torch.Tensor:
    """The rows of a (B, C, H, W) BEV map with x >= 0 (rows run along ego x from lidar_min_x to lidar_max_x)."""
    rows = bev_feature_map.shape[2]
    first = round(rows * -config["lidar_min_x"] / (config["lidar_max_x"] - config["lidar_min_x"]))
    return bev_feature_map[:, :, first:]


def semantic_head_input(bev_feature_map: torch.Tensor, config: dict) -> torch.Tensor:
    """What the BEV semantic head reads: the whole (B, C, H, W) map (NAVSIM) or its rows ahead of the ego."""
    return bev_feature_map if config["bev_semantic_layout"] == "navsim" else rows_ahead(bev_feature_map, config)


def _resnet(config: dict, architecture: str, in_chans: int, pretrained: bool) -> nn.Module:
    kwargs: dict[str, Any] = {"features_only": True, "in_chans": in_chans}
    if config["backbone_channels"] is not None:
        kwargs["channels"] = tuple(config["backbone_channels"])
    if config["backbone_stem_width"] is not None:
        kwargs["stem_width"] = int(config["backbone_stem_width"])
    if config["backbone_depths"] is not None:
        kwargs["layers"] = tuple(config["backbone_depths"])
    if pretrained and config["pretrained_path"]:
        path = Path(config["pretrained_path"])
        if not path.is_file():
            raise FileNotFoundError(f"TransFuser config pretrained_path: {path} does not exist")
        kwargs["pretrained_cfg_overlay"] = {"file": str(path)}  # timm reads it with weights_only=True
    return timm.create_model(architecture, pretrained=pretrained, **kwargs)


class SelfAttention(nn.Module):
    """Multi-head self-attention with separate key/query/value projections (NAVSIM's GPT attention)."""

    def __init__(self, n_embd: int, n_head: int, attn_pdrop: float, resid_pdrop: float):
        super().__init__()
        if n_embd % n_head:
            raise ValueError(f"GPT width {n_embd} is not divisible by n_head {n_head}")
        self.key = nn.Linear(n_embd, n_embd)
        self.query = nn.Linear(n_embd, n_embd)
        self.value = nn.Linear(n_embd, n_embd)
        self.attn_drop = nn.Dropout(attn_pdrop)
        self.resid_drop = nn.Dropout(resid_pdrop)
        self.proj = nn.Linear(n_embd, n_embd)
        self.n_head = n_head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        h = self.n_head

        def heads(layer: nn.Linear) -> torch.Tensor:
            return layer(x).view(b, t, h, c // h).transpose(1, 2)

        q, k, v = heads(self.query), heads(self.key), heads(self.value)
        att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(c // h))
        att = self.attn_drop(torch.softmax(att, dim=-1))
        y = (att @ v).transpose(1, 2).contiguous().view(b, t, c)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    """Pre-LN transformer block: x + Attn(LN(x)), then x + MLP(LN(x))."""

    def __init__(self, n_embd: int, n_head: int, block_exp: int, attn_pdrop: float, resid_pdrop: float):
        super().__init__()
        self.ln1 = nn.LayerNorm(n_embd)
        self.ln2 = nn.LayerNorm(n_embd)
        self.attn = SelfAttention(n_embd, n_head, attn_pdrop, resid_pdrop)
        self.mlp = nn.Sequential(nn.Linear(n_embd, block_exp * n_embd), nn.ReLU(True),
                                 nn.Linear(block_exp * n_embd, n_embd), nn.Dropout(resid_pdrop))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class GPT(nn.Module):
    """Joint self-attention over the image grid tokens followed by the LiDAR grid tokens of one scale."""

    def __init__(self, n_embd: int, config: dict, img_grid: tuple[int, int], lidar_grid: tuple[int, int]):
        super().__init__()
        self.img_grid, self.lidar_grid = img_grid, lidar_grid
        n_tokens = img_grid[0] * img_grid[1] + lidar_grid[0] * lidar_grid[1]
        self.pos_emb = nn.Parameter(torch.zeros(1, n_tokens, n_embd))
        self.drop = nn.Dropout(config["embd_pdrop"])
        self.blocks = nn.Sequential(*[Block(n_embd, config["n_head"], config["block_exp"], config["attn_pdrop"],
                                            config["resid_pdrop"]) for _ in range(config["n_layer"])])
        self.ln_f = nn.LayerNorm(n_embd)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            module.weight.data.normal_(mean=0.0, std=0.02)
            if module.bias is not None:
                module.bias.data.zero_()
        elif isinstance(module, nn.LayerNorm):
            module.bias.data.zero_()
            module.weight.data.fill_(1.0)

    def forward(self, image: torch.Tensor, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c = image.shape[:2]
        tokens = torch.cat([image.permute(0, 2, 3, 1).reshape(b, -1, c), lidar.permute(0, 2, 3, 1).reshape(b, -1, c)],
                           dim=1)
        x = self.ln_f(self.blocks(self.drop(self.pos_emb + tokens)))
        n_img = self.img_grid[0] * self.img_grid[1]
        image_out = x[:, :n_img].reshape(b, *self.img_grid, c).permute(0, 3, 1, 2)
        lidar_out = x[:, n_img:].reshape(b, *self.lidar_grid, c).permute(0, 3, 1, 2)
        return image_out, lidar_out


def _stages(encoder: nn.Module) -> list[list[str]]:
    """Child-module names of a timm features_only ResNet grouped per returned level (stem, layer1..layer4)."""
    returned = encoder.feature_info.module_name()
    stages, current = [], []
    for name, _ in encoder.named_children():
        current.append(name)
        if name in returned:
            stages.append(current)
            current = []
    if len(stages) != 5:
        raise ValueError(f"expected a 5-level features_only ResNet, got levels {returned}")
    return stages


class TransfuserBackbone(nn.Module):
    """Image and LiDAR ResNets fused at 4 scales; returns (bev_feature_upscale, fused_features, lidar_stem): the
    last is the LiDAR stem's output (stride 2, before fusion), what the dense detection head reads."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = config
        in_chans = (2 if config["use_ground_plane"] else 1) * config["lidar_seq_len"]
        nx, ny = lidar_resolution(config)
        self.image_encoder = _resnet(config, config["image_architecture"], 3, bool(config["pretrained"]))
        self.lidar_encoder = _resnet(config, config["lidar_architecture"], in_chans, False)
        if config["latent"]:
            self.lidar_latent = nn.Parameter(torch.randn((1, in_chans, nx, ny)))
        self._image_stages = _stages(self.image_encoder)
        self._lidar_stages = _stages(self.lidar_encoder)
        img_chs = self.image_encoder.feature_info.channels()[1:]
        lidar_chs = self.lidar_encoder.feature_info.channels()[1:]
        img_grid = (config["camera_height"] // 32, config["camera_width"] // 32)
        lidar_grid = (nx // 32, ny // 32)
        self.avgpool_img = nn.AdaptiveAvgPool2d(img_grid)
        self.avgpool_lidar = nn.AdaptiveAvgPool2d(lidar_grid)
        self.transformers = nn.ModuleList([GPT(c, config, img_grid, lidar_grid) for c in img_chs])
        self.lidar_channel_to_img = nn.ModuleList([nn.Conv2d(lc, ic, 1) for lc, ic in zip(lidar_chs, img_chs)])
        self.img_channel_to_lidar = nn.ModuleList([nn.Conv2d(ic, lc, 1) for lc, ic in zip(lidar_chs, img_chs)])
        bev_ch = config["bev_features_channels"]
        self.relu = nn.ReLU(inplace=True)
        self.c5_conv = nn.Conv2d(lidar_chs[3], bev_ch, (1, 1))
        self.up_conv5 = nn.Conv2d(bev_ch, bev_ch, (3, 3), padding=1)
        self.up_conv4 = nn.Conv2d(bev_ch, bev_ch, (3, 3), padding=1)
        self.upsample = nn.Upsample(scale_factor=config["bev_upsample_factor"], mode="bilinear", align_corners=False)
        down = config["bev_down_sample_factor"]
        self.upsample2 = nn.Upsample(size=(nx // down, ny // down), mode="bilinear", align_corners=False)

    @staticmethod
    def _run(encoder: nn.Module, names: list[str], x: torch.Tensor) -> torch.Tensor:
        for name in names:
            x = getattr(encoder, name)(x)
        return x

    def _fuse(self, image: torch.Tensor, lidar: torch.Tensor, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        image_embd = self.avgpool_img(image)
        lidar_embd = self.lidar_channel_to_img[i](self.avgpool_lidar(lidar))
        image_out, lidar_out = self.transformers[i](image_embd, lidar_embd)
        lidar_out = self.img_channel_to_lidar[i](lidar_out)
        image_out = F.interpolate(image_out, size=image.shape[2:], mode="bilinear", align_corners=False)
        lidar_out = F.interpolate(lidar_out, size=lidar.shape[2:], mode="bilinear", align_corners=False)
        return image + image_out, lidar + lidar_out

    def top_down(self, x: torch.Tensor) -> torch.Tensor:
        p5 = self.relu(self.c5_conv(x))
        p4 = self.relu(self.up_conv5(self.upsample(p5)))
        return self.relu(self.up_conv4(self.upsample2(p4)))

    def forward(self, image: torch.Tensor,
                lidar: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self.config["latent"]:
            lidar = self.lidar_latent.repeat(image.shape[0], 1, 1, 1)
        elif lidar is None:
            raise ValueError("TransfuserBackbone: 'lidar_feature' is required unless latent=True")
        image = self._run(self.image_encoder, self._image_stages[0], image)
        lidar = stem = self._run(self.lidar_encoder, self._lidar_stages[0], lidar)
        for i in range(4):
            image = self._run(self.image_encoder, self._image_stages[i + 1], image)
            lidar = self._run(self.lidar_encoder, self._lidar_stages[i + 1], lidar)
            image, lidar = self._fuse(image, lidar, i)
        return self.top_down(lidar), lidar, stem


def bev_head(channels: int, outputs: int, config: dict) -> nn.Sequential:
    """NAVSIM's BEV semantic head: 3x3 conv, ReLU, 1x1 conv to `outputs` logits, upsampled to the BEV target grid
    (also the occupancy forecast's head, one logit per future pose time)."""
    return nn.Sequential(
        nn.Conv2d(channels, channels, kernel_size=(3, 3), padding=1, bias=True),
        nn.ReLU(inplace=True),
        nn.Conv2d(channels, outputs, kernel_size=(1, 1), bias=True),
        nn.Upsample(size=(config["bev_pixel_height"], config["bev_pixel_width"]), mode="bilinear",
                    align_corners=False),
    )


class AgentHead(nn.Module):
    """Boxes (x, y bounded to +-32 m by tanh, heading to +-pi) and a validity logit per agent query."""

    def __init__(self, d_model: int, d_ffn: int, radius: float):
        super().__init__()
        self._radius = radius
        self._mlp_states = nn.Sequential(nn.Linear(d_model, d_ffn), nn.ReLU(), nn.Linear(d_ffn, 5))
        self._mlp_label = nn.Sequential(nn.Linear(d_model, 1))

    def forward(self, queries: torch.Tensor) -> dict[str, torch.Tensor]:
        states = self._mlp_states(queries)
        xy = torch.tanh(states[..., :2]) * self._radius
        heading = torch.tanh(states[..., 2:3]) * math.pi
        return {"agent_states": torch.cat([xy, heading, states[..., 3:]], dim=-1),
                "agent_labels": self._mlp_label(queries).squeeze(-1)}


class TrajectoryHead(nn.Module):
    """(num_poses, 3) poses from the ego query; heading bounded by tanh * pi, x and y unbounded."""

    def __init__(self, num_poses: int, d_model: int, d_ffn: int):
        super().__init__()
        self._num_poses = num_poses
        self._mlp = nn.Sequential(nn.Linear(d_model, d_ffn), nn.ReLU(), nn.Linear(d_ffn, num_poses * 3))

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        poses = self._mlp(query).reshape(-1, self._num_poses, 3)
        return torch.cat([poses[..., :2], torch.tanh(poses[..., 2:]) * math.pi], dim=-1)


class TransfuserEncoder(nn.Module):
    """NAVSIM's TransfuserModel: backbone + perception decoder + heads, plus the planner-facing tokens.

    forward(features) -> {"trajectory", "agent_states", "agent_labels", "bev_semantic_map", "bev_tokens",
    "status_token", "bev_feature_map", "agent_queries", "trajectory_query"} (docs/model.md, 'Encoder outputs').
    """

    def __init__(self, config: dict):
        super().__init__()
        config = transfuser_config(config)
        self.config = config
        d, ffn = config["d_model"], config["tf_d_ffn"]
        nx, ny = lidar_resolution(config)
        n_bev_tokens = (nx // 32) * (ny // 32)
        self._query_splits = [1, config["num_bounding_boxes"]]
        self._backbone = TransfuserBackbone(config)
        self._keyval_embedding = nn.Embedding(n_bev_tokens + 1, d)
        self._query_embedding = nn.Embedding(sum(self._query_splits), d)
        lidar_out_chs = self._backbone.lidar_encoder.feature_info.channels()[-1]
        self._bev_downscale = nn.Conv2d(lidar_out_chs, d, kernel_size=1)
        self._status_encoding = nn.Linear(8, d)
        bev_ch = config["bev_features_channels"]
        self._bev_semantic_head = bev_head(bev_ch, config["num_bev_classes"], config)
        layer = nn.TransformerDecoderLayer(d_model=d, nhead=config["tf_num_head"], dim_feedforward=ffn,
                                           dropout=config["tf_dropout"], batch_first=True)
        self._tf_decoder = nn.TransformerDecoder(layer, config["tf_num_layers"])
        if config["occupancy_forecast"]:
            self._occupancy_head = bev_head(bev_ch, config["num_poses"], config)
        if config["dense_detection"]:
            stem_channels = self._backbone.lidar_encoder.feature_info.channels()[0]
            self._dense_detection_head = DenseDetectionHead(stem_channels, config["dense_detection_channels"])
        radius = max(abs(config[k]) for k in ("lidar_min_x", "lidar_max_x", "lidar_min_y", "lidar_max_y"))
        self._agent_head = AgentHead(d, ffn, radius)
        self._trajectory_head = TrajectoryHead(config["num_poses"], d, ffn)

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        camera = features["camera_feature"]
        status = features["status_feature"]
        bev_feature_upscale, fused, lidar_stem = self._backbone(camera, features.get("lidar_feature"))
        bev_tokens = self._bev_downscale(fused).flatten(-2, -1).permute(0, 2, 1)
        status_token = self._status_encoding(status)
        keyval = torch.cat([bev_tokens, status_token[:, None]], dim=1) + self._keyval_embedding.weight[None]
        query = self._query_embedding.weight[None].repeat(camera.shape[0], 1, 1)
        query_out = self._tf_decoder(query, keyval)
        trajectory_query, agent_queries = query_out.split(self._query_splits, dim=1)
        out = {
            "trajectory": self._trajectory_head(trajectory_query),
            "bev_semantic_map": self._bev_semantic_head(semantic_head_input(bev_feature_upscale, self.config)),
            "bev_tokens": keyval[:, :-1],
            "status_token": keyval[:, -1],
            "bev_feature_map": bev_feature_upscale,
            "agent_queries": agent_queries,
            "trajectory_query": trajectory_query[:, 0],
        }
        if self.config["occupancy_forecast"]:
            # agents are small: each forecast pixel is read from the features of the place it covers
            out["bev_occupancy"] = self._occupancy_head(rows_ahead(bev_feature_upscale, self.config))
        if self.config["dense_detection"]:
            heatmap, regression = self._dense_detection_head(lidar_stem)
            out["detection_heatmap"], out["detection_regression"] = heatmap, regression
            with torch.no_grad():
                out["detected_agents"], out["detected_agent_probs"] = decode_detections(
                    heatmap, regression, self.config, self.config["dense_detections"])
        out.update(self._agent_head(agent_queries))
        return out
