"""Deformable BEV attention against a direct bilinear computation, and the ego-frame -> BEV-pixel orientation."""

import math

import pytest
import torch

from e2e.layers.deform_attn import DeformableBEVAttention, ego_xy_to_grid


def _identity_projections(attn):
    with torch.no_grad():
        for proj in (attn.value_proj, attn.output_proj):
            proj.weight.copy_(torch.eye(proj.weight.shape[0]))
            proj.bias.zero_()


def _bilinear(value, row, col):
    """value (C, H, W) at continuous pixel coords (row, col) of pixel centres, zeros outside (grid_sample's
    'zeros' padding with align_corners=False)."""
    height, width = value.shape[1:]
    r0, c0 = math.floor(row), math.floor(col)
    out = torch.zeros(value.shape[0], dtype=value.dtype)
    for r, wr in ((r0, 1 - (row - r0)), (r0 + 1, row - r0)):
        for c, wc in ((c0, 1 - (col - c0)), (c0 + 1, col - c0)):
            if 0 <= r < height and 0 <= c < width:
                out += wr * wc * value[:, r, c]
    return out


def test_reference_point_samples_the_right_bev_cell():
    # BEV rows follow ego x (row 0 at x = -32 m), columns follow ego y (col 0 at y = -32 m): 1 m pixels here.
    attn = DeformableBEVAttention(4, n_heads=1, n_points=1, bev_range=32.0)
    _identity_projections(attn)
    with torch.no_grad():
        attn.sampling_offsets.bias.zero_()
    bev = torch.zeros(1, 4, 64, 64)
    bev[0, 2, 40, 10] = 1.0  # cell centre x = -32 + 40.5 = 8.5 m (ahead), y = -32 + 10.5 = -21.5 m (right)
    refs = torch.tensor([[[8.5, -21.5], [-21.5, 8.5], [9.0, -21.5]]])
    out = attn(torch.zeros(1, 3, 4), refs, bev)
    torch.testing.assert_close(out[0, 0], torch.tensor([0.0, 0.0, 1.0, 0.0]))
    torch.testing.assert_close(out[0, 1], torch.zeros(4))  # swapped axes miss the cell
    torch.testing.assert_close(out[0, 2], torch.tensor([0.0, 0.0, 0.5, 0.0]))  # half-way to the next row


def test_grid_mapping_puts_range_limits_on_pixel_edges():
    grid = ego_xy_to_grid(torch.tensor([[32.0, -32.0], [0.0, 16.0]]), 32.0)
    torch.testing.assert_close(grid, torch.tensor([[-1.0, 1.0], [0.5, 0.0]]))


@torch.no_grad()
def test_matches_direct_bilinear_computation():
    torch.manual_seed(0)
    heads, points, channels, height, width, bev_range = 2, 3, 8, 12, 10, 20.0
    attn = DeformableBEVAttention(channels, heads, points, bev_range).double()
    for p in attn.parameters():
        p.normal_(0.0, 0.5)
    query = torch.randn(2, 5, channels, dtype=torch.float64)
    refs = (torch.rand(2, 5, 2, dtype=torch.float64) * 2 - 1) * bev_range * 1.1  # a few fall outside the map
    bev = torch.randn(2, channels, height, width, dtype=torch.float64)
    out = attn(query, refs, bev)

    head_dim = channels // heads
    value = (bev.permute(0, 2, 3, 1) @ attn.value_proj.weight.T + attn.value_proj.bias).permute(0, 3, 1, 2)
    offsets = (query @ attn.sampling_offsets.weight.T + attn.sampling_offsets.bias).view(2, 5, heads, points, 2)
    logits = (query @ attn.attention_weights.weight.T + attn.attention_weights.bias).view(2, 5, heads, points)
    expected = torch.zeros(2, 5, channels, dtype=torch.float64)
    for b in range(2):
        for q in range(5):
            for h in range(heads):
                w = torch.softmax(logits[b, q, h], 0)
                for p in range(points):
                    x = refs[b, q, 0] + offsets[b, q, h, p, 0] * (2 * bev_range / height)
                    y = refs[b, q, 1] + offsets[b, q, h, p, 1] * (2 * bev_range / width)
                    row = float((x + bev_range) / (2 * bev_range) * height - 0.5)
                    col = float((y + bev_range) / (2 * bev_range) * width - 0.5)
                    sl = slice(h * head_dim, (h + 1) * head_dim)
                    expected[b, q, sl] += w[p] * _bilinear(value[b, sl], row, col)
    expected = expected @ attn.output_proj.weight.T + attn.output_proj.bias
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)


def test_init_is_deformable_detr_pattern_and_references_are_detached():
    attn = DeformableBEVAttention(16, n_heads=4, n_points=2)
    refs = torch.zeros(1, 1, 2, requires_grad=True)
    points, weights = attn.sampling_locations(torch.randn(1, 1, 16), refs, (64, 64))
    # Head h looks along angle 2*pi*h/4 (ego x, then y, -x, -y), 1 and 2 pixels (1 m each here) away.
    expected = torch.tensor([[[1, 0], [2, 0]], [[0, 1], [0, 2]], [[-1, 0], [-2, 0]], [[0, -1], [0, -2]]],
                            dtype=torch.float32)
    torch.testing.assert_close(points[0, 0], expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(weights, torch.full((1, 1, 4, 2), 0.5))
    out = attn(torch.randn(1, 1, 16, requires_grad=True), refs, torch.randn(1, 16, 64, 64))
    out.sum().backward()
    assert refs.grad is None


def test_rejects_heads_that_do_not_divide_width():
    with pytest.raises(ValueError, match="not divisible"):
        DeformableBEVAttention(10, n_heads=4)
