"""Dense agent detection on the LiDAR branch (beyond NAVSIM; encoder option ``dense_detection``).

TransFuser detects agents with 30 learnt queries over a few BEV tokens, matched to the boxes by the Hungarian
algorithm: DETR-style set prediction, which learns slowly. In a 10-epoch CPU run it finds ~3 % of the agents,
so the planner's collision scores have nothing to read. This head is CenterNet / CenterPoint-style instead:
a heatmap of agent centres and, at every pixel, the box and the velocity of the agent centred there, all
supervised densely on a 1 m grid read from the LiDAR stem (stride 2, before the 32x down-sampling and fusion).
With stacked, ego-motion-compensated sweeps (``lidar_seq_len`` >= 2) the velocity is visible in the input.

Boxes are ego-frame (x, y, heading, length, width, vx, vy); the grid's rows run along ego x from lidar_min_x,
its columns along ego y from lidar_min_y, like the LiDAR raster.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

DETECTION_CLASSES = ("vehicle", "pedestrian", "bicycle")  # the agents a planner can collide with that move
REGRESSION_CHANNELS = 8  # row offset, column offset, log length, log width, sin, cos heading, vx, vy (scaled)
VELOCITY_SCALE = 5.0  # m/s per regression unit, so that velocities weigh like the other terms in the L1
HEATMAP_PRIOR = 0.01  # initial centre probability (CenterNet's bias init: the loss starts near its optimum)
MIN_SIGMA_PIXELS = 0.5


def detection_boxes(boxes: np.ndarray, names, velocities: np.ndarray, config: dict) -> tuple[np.ndarray, np.ndarray]:
    """The target: the `dense_detection_targets` nearest DETECTION_CLASSES boxes inside the LiDAR square as
    (K, 7) [x, y, heading, length, width, vx, vy] float32 and a (K,) validity mask.

    ``boxes`` (N, 7) [x, y, z, l, w, h, yaw] and ``velocities`` (N, >=2) are current-frame, ego-frame."""
    k = config["dense_detection_targets"]
    out = np.zeros((k, 7), dtype=np.float32)
    valid = np.zeros((k,), dtype=bool)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    velocities = np.asarray(velocities, dtype=np.float64).reshape(len(boxes), -1)
    names = np.asarray(list(names), dtype=object)
    if len(names) != len(boxes):
        raise ValueError(f"annotations: {len(boxes)} boxes but {len(names)} names")
    x, y = boxes[:, 0], boxes[:, 1]
    keep = (np.isin(names, DETECTION_CLASSES) & (x >= config["lidar_min_x"]) & (x < config["lidar_max_x"])
            & (y >= config["lidar_min_y"]) & (y < config["lidar_max_y"]))
    chosen = np.concatenate([boxes[keep][:, [0, 1, 6, 3, 4]], velocities[keep][:, :2]], axis=1)
    chosen = chosen[np.argsort(np.linalg.norm(chosen[:, :2], axis=-1), kind="stable")[:k]]
    out[: len(chosen)] = chosen
    valid[: len(chosen)] = True
    return out, valid


def detection_grid(config: dict, rows: int, cols: int) -> tuple[float, float, float, float]:
    """(min_x, cell_x, min_y, cell_y) in metres of a rows x cols grid over the LiDAR square."""
    cell_x = (config["lidar_max_x"] - config["lidar_min_x"]) / rows
    cell_y = (config["lidar_max_y"] - config["lidar_min_y"]) / cols
    return config["lidar_min_x"], cell_x, config["lidar_min_y"], cell_y


class DenseDetectionHead(nn.Module):
    """Centre heatmap logits (B, 1, H, W) and box regression (B, 8, H, W) from (B, C, H, W) features: a 1x1
    reduction, then three 3x3 convolutions dilated 1, 2, 4 (a ~15 m receptive field, for motion between sweeps)."""

    def __init__(self, in_channels: int, channels: int):
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(in_channels, channels, 1), nn.ReLU(inplace=True)]
        for dilation in (1, 2, 4):
            layers += [nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation), nn.ReLU(inplace=True)]
        self.trunk = nn.Sequential(*layers)
        self.heatmap = nn.Conv2d(channels, 1, 1)
        self.regression = nn.Conv2d(channels, REGRESSION_CHANNELS, 1)
        nn.init.constant_(self.heatmap.bias, math.log(HEATMAP_PRIOR / (1.0 - HEATMAP_PRIOR)))

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.trunk(features)
        return self.heatmap(x), self.regression(x)


def _centres(boxes: torch.Tensor, valid: torch.Tensor, config: dict, hw: tuple[int, int]):
    """Integer centre pixels (B, K) rows, cols, their fractional offsets, and which boxes fall on the grid."""
    min_x, cell_x, min_y, cell_y = detection_grid(config, *hw)
    fr = (boxes[..., 0] - min_x) / cell_x
    fc = (boxes[..., 1] - min_y) / cell_y
    r, c = fr.floor(), fc.floor()
    inside = valid & (r >= 0) & (r < hw[0]) & (c >= 0) & (c < hw[1])
    return r.long().clamp(0, hw[0] - 1), c.long().clamp(0, hw[1] - 1), fr - r, fc - c, inside


def target_heatmap(boxes: torch.Tensor, valid: torch.Tensor, config: dict, hw: tuple[int, int]) -> torch.Tensor:
    """(B, 1, H, W): per pixel the largest Gaussian exp(-d^2 / 2 sigma^2) of the box centres (1 at a centre
    pixel), sigma a quarter of the box's smaller side (at least half a pixel)."""
    r, c, _, _, inside = _centres(boxes, valid, config, hw)
    _, cell_x, _, cell_y = detection_grid(config, *hw)
    sigma = (boxes[..., 3:5].min(dim=-1).values / (4.0 * max(cell_x, cell_y))).clamp_min(MIN_SIGMA_PIXELS)
    rows = torch.arange(hw[0], device=boxes.device, dtype=boxes.dtype)
    cols = torch.arange(hw[1], device=boxes.device, dtype=boxes.dtype)
    d2 = ((rows[None, None, :, None] - r[..., None, None]) ** 2
          + (cols[None, None, None, :] - c[..., None, None]) ** 2)  # (B, K, H, W)
    gauss = torch.exp(-d2 / (2.0 * sigma[..., None, None] ** 2)) * inside[..., None, None]
    return gauss.amax(dim=1, keepdim=True) if boxes.shape[1] else gauss.new_zeros(boxes.shape[0], 1, *hw)


def regression_target(boxes: torch.Tensor, config: dict, hw: tuple[int, int]) -> torch.Tensor:
    """(B, K, 8) what the regression channels should hold at each box's centre pixel."""
    _, _, dr, dc, _ = _centres(boxes, torch.ones_like(boxes[..., 0], dtype=torch.bool), config, hw)
    size = boxes[..., 3:5].clamp_min(0.1).log()
    heading = boxes[..., 2]
    return torch.cat([dr[..., None], dc[..., None], size, heading.sin()[..., None], heading.cos()[..., None],
                      boxes[..., 5:7] / VELOCITY_SCALE], dim=-1)


def _at(maps: torch.Tensor, r: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """(B, K, C) values of maps (B, C, H, W) at pixels (B, K) rows r, cols c."""
    index = (r * maps.shape[-1] + c)[:, None].expand(-1, maps.shape[1], -1)
    return maps.flatten(2).gather(2, index).transpose(1, 2)


def dense_detection_loss(targets: dict, predictions: dict, config: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(L_heatmap, L_box): CenterNet's penalty-reduced focal loss over the heatmap (summed, per centre), and the L1
    of the regression channels at the centre pixels (per centre); both normalised by the number of centres."""
    logits, regression = predictions["detection_heatmap"], predictions["detection_regression"]
    hw = tuple(logits.shape[-2:])
    boxes = targets["detection_boxes"].to(logits.dtype)
    valid = targets["detection_valid"].bool()
    heat = target_heatmap(boxes, valid, config, hw)
    r, c, _, _, inside = _centres(boxes, valid, config, hw)
    n = inside.sum().clamp_min(1)
    p = logits.float().sigmoid().clamp(1e-4, 1 - 1e-4)
    centre = heat == 1.0
    pos = -(F.logsigmoid(logits.float()) * (1 - p) ** 2)[centre].sum()
    neg = -(F.logsigmoid(-logits.float()) * p ** 2 * (1 - heat) ** 4)[~centre].sum()
    box = (F.l1_loss(_at(regression, r, c), regression_target(boxes, config, hw), reduction="none").sum(-1)
           * inside).sum()
    return (pos + neg) / n, box / n


def decode_detections(heatmap_logits: torch.Tensor, regression: torch.Tensor, config: dict,
                      k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k strongest local maxima (3x3) of the heatmap as boxes (B, k, 7) [x, y, heading, length, width, vx, vy]
    and their centre probabilities (B, k)."""
    hw = tuple(heatmap_logits.shape[-2:])
    p = heatmap_logits.sigmoid()
    peaks = p * (p == F.max_pool2d(p, 3, stride=1, padding=1))
    probs, index = peaks.flatten(1).topk(min(k, hw[0] * hw[1]), dim=1)
    r, c = index // hw[1], index % hw[1]
    reg = _at(regression, r, c)
    min_x, cell_x, min_y, cell_y = detection_grid(config, *hw)
    x = min_x + (r + reg[..., 0]) * cell_x
    y = min_y + (c + reg[..., 1]) * cell_y
    size = reg[..., 2:4].clamp(max=4.0).exp()
    heading = torch.atan2(reg[..., 4], reg[..., 5])
    boxes = torch.stack([x, y, heading, size[..., 0], size[..., 1], reg[..., 6] * VELOCITY_SCALE,
                         reg[..., 7] * VELOCITY_SCALE], dim=-1)
    return boxes, probs
