"""Deformable attention over the dense ego-frame BEV map, pure PyTorch (``grid_sample``).

Each query samples ``n_points`` locations per head around its own reference point, a waypoint (x, y) in metres in
the ego frame, with learned offsets and softmax weights (Deformable-DETR, one level).  BEV layout as TransFuser's
LiDAR raster: feature rows (H) follow ego x from -bev_range (row 0, behind) to +bev_range, columns (W) follow
ego y from -bev_range (right) to +bev_range (left), pixel edges at the range limits.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def ego_xy_to_grid(xy: torch.Tensor, bev_range: float) -> torch.Tensor:
    """Ego (x, y) in metres -> ``grid_sample`` coordinates (u, v) = (y, x) / bev_range (u indexes W, v indexes H)."""
    return torch.stack([xy[..., 1], xy[..., 0]], dim=-1) / bev_range


class DeformableBEVAttention(nn.Module):
    """Multi-head, multi-point deformable attention of (B, Q, C) queries on a (B, C, H, W) BEV map.

    Offsets are predicted in BEV pixels along (ego x, ego y); the reference points are detached so gradients do not
    flow through the waypoints that placed them.  Returns (B, Q, C) without residual.
    """

    def __init__(self, d_model: int, n_heads: int = 8, n_points: int = 4, bev_range: float = 32.0):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} is not divisible by n_heads {n_heads}")
        self.n_heads, self.n_points, self.bev_range = n_heads, n_points, bev_range
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        """Deformable-DETR init: zero offset weights, bias = head h's direction on the unit square times 1..P
        pixels; uniform attention; xavier value/output projections."""
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.n_heads, dtype=torch.float32) * (2.0 * math.pi / self.n_heads)
        direction = torch.stack([theta.cos(), theta.sin()], dim=-1)
        direction = direction / direction.abs().max(dim=-1, keepdim=True).values
        scale = torch.arange(1, self.n_points + 1, dtype=torch.float32)[None, :, None]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_((direction[:, None, :] * scale).flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for proj in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(proj.weight)
            nn.init.zeros_(proj.bias)

    def sampling_locations(self, query: torch.Tensor, ref_xy: torch.Tensor, bev_hw: tuple[int, int]):
        """Sampling points (B, Q, heads, points, 2) in ego metres and their weights (B, Q, heads, points)."""
        batch, n_query, _ = query.shape
        height, width = bev_hw
        pixel_m = query.new_tensor([2.0 * self.bev_range / height, 2.0 * self.bev_range / width])
        offsets = self.sampling_offsets(query).view(batch, n_query, self.n_heads, self.n_points, 2)
        points = ref_xy.detach()[:, :, None, None, :] + offsets * pixel_m
        weights = self.attention_weights(query).view(batch, n_query, self.n_heads, self.n_points).softmax(-1)
        return points, weights

    def forward(self, query: torch.Tensor, ref_xy: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
        """Deformable-DETR's value_proj -> sample -> weight, computed as sample -> weight -> value_proj.

        Bilinear sampling and the weighted sum are linear, so projecting the few aggregated samples equals sampling
        the projected map, at a fraction of the cost (the map has H*W pixels, the queries only Q*heads vectors).
        A sampled all-ones map carries each sample's in-bounds mass, so the value bias is scaled exactly as
        zero padding of the projected map would scale it.
        """
        batch, n_query, channels = query.shape
        height, width = bev.shape[-2:]
        heads, head_dim = self.n_heads, channels // self.n_heads
        points, weights = self.sampling_locations(query, ref_xy, (height, width))
        grid = ego_xy_to_grid(points, self.bev_range).reshape(batch, n_query, heads * self.n_points, 2)
        sample = lambda image: F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros",  # noqa: E731
                                             align_corners=False).view(batch, -1, n_query, heads, self.n_points)
        pooled = torch.einsum("bcqhp,bqhp->bqhc", sample(bev), weights)  # (B, Q, heads, C)
        mass = torch.einsum("bcqhp,bqhp->bqhc", sample(bev.new_ones(batch, 1, height, width)), weights)
        w = self.value_proj.weight.view(heads, head_dim, channels)
        value = torch.einsum("bqhc,hdc->bqhd", pooled, w) + mass * self.value_proj.bias.view(heads, head_dim)
        return self.output_proj(value.reshape(batch, n_query, channels))
