"""DeMoPlanner on random tensors with the encoder contract's shapes (docs/model.md, 'Encoder outputs'), tiny sizes."""

import math

import pytest
import torch

from e2e.agents.demo.losses import planner_loss
from e2e.agents.demo.planner import DeMoPlanner
from test_encoder import one_torch_thread  # noqa: F401 (autouse fixture)
from navsim_io.config import ConfigError

TINY = {"d_model": 32, "num_modes": 4, "num_poses": 8, "num_heads": 4, "ffn_dim": 64, "dropout": 0.0,
        "state_cross_layers": 1, "state_mamba_layers": 1, "mode_cross_layers": 1, "mode_self_layers": 1,
        "hybrid_layers": 2, "deform_heads": 4, "deform_points": 2, "d_state": 4}


def encoder_out(batch, c=32, bev=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"bev_tokens": torch.randn(batch, 64, c, generator=g), "status_token": torch.randn(batch, c, generator=g),
            "bev_feature_map": torch.randn(batch, 64, bev, bev, generator=g),
            "agent_queries": torch.randn(batch, 30, c, generator=g),
            "trajectory_query": torch.randn(batch, c, generator=g)}


@pytest.mark.parametrize("norm_first", [True, False])
def test_output_shapes_and_best_mode_selection(norm_first):
    torch.manual_seed(0)
    planner = DeMoPlanner({**TINY, "norm_first": norm_first}).eval()
    out = planner(encoder_out(3), torch.randn(3, 8))
    shapes = {"trajectory": (3, 8, 3), "mode_trajectories": (3, 4, 8, 3), "mode_scores": (3, 4),
              "layer_trajectories": (2, 3, 4, 8, 3), "layer_scores": (2, 3, 4), "ts_trajectory": (3, 8, 3),
              "m_trajectories": (3, 4, 8, 3), "m_scores": (3, 4), "selection_scores": (3, 4)}
    assert {k: tuple(v.shape) for k, v in out.items()} == shapes
    best = out["mode_scores"].argmax(1)
    torch.testing.assert_close(out["trajectory"], out["mode_trajectories"][torch.arange(3), best])
    torch.testing.assert_close(out["mode_trajectories"], out["layer_trajectories"][-1])
    for key in ("trajectory", "ts_trajectory", "m_trajectories"):
        assert out[key][..., 2].abs().max() <= math.pi


def test_samples_in_a_batch_do_not_mix():
    torch.manual_seed(0)
    planner = DeMoPlanner(TINY).eval()
    enc, status = encoder_out(3), torch.randn(3, 8)
    with torch.no_grad():
        batched = planner(enc, status)
        single = planner({k: v[1:2] for k, v in enc.items()}, status[1:2])
    for key in single:
        torch.testing.assert_close(batched[key][:, 1:2] if key.startswith("layer_") else batched[key][1:2],
                                   single[key], rtol=1e-4, atol=1e-5)


def test_dense_bev_equals_per_pixel_projection_of_the_concatenation():
    torch.manual_seed(0)
    planner = DeMoPlanner(TINY)
    enc = encoder_out(2)
    c = TINY["d_model"]
    tokens = enc["bev_tokens"].transpose(1, 2).reshape(2, c, 8, 8)
    up = torch.nn.functional.interpolate(tokens, size=(16, 16), mode="bilinear", align_corners=False)
    concat = torch.cat([up, enc["bev_feature_map"]], dim=1).permute(0, 2, 3, 1)  # (B, H, W, C + 64)
    weight = torch.cat([planner.bev_token_proj.weight, planner.bev_fpn_proj.weight], dim=1)
    direct = planner.bev_norm(torch.relu(concat @ weight.T + planner.bev_token_proj.bias)).permute(0, 3, 1, 2)
    torch.testing.assert_close(planner.dense_bev(enc["bev_tokens"], enc["bev_feature_map"]), direct,
                               rtol=1e-4, atol=1e-5)


def test_dense_bev_is_read_around_the_waypoints():
    torch.manual_seed(0)
    planner = DeMoPlanner(TINY).eval()
    enc, status = encoder_out(1), torch.randn(1, 8)
    with torch.no_grad():
        base = planner(enc, status)["mode_trajectories"]
        far = dict(enc)
        far["bev_feature_map"] = enc["bev_feature_map"].clone()
        # Waypoints start near the ego: a change confined to the far rear-right corner (x, y < -24 m) is never sampled.
        far["bev_feature_map"][..., :2, :2] += 5.0
        near = dict(enc)
        near["bev_feature_map"] = enc["bev_feature_map"] * 2.0
        assert base[..., :2].abs().max() < 20
        torch.testing.assert_close(planner(far, status)["mode_trajectories"], base)
        assert not torch.allclose(planner(near, status)["mode_trajectories"], base)


def test_config_and_input_errors_name_the_problem():
    with pytest.raises(ConfigError, match="planner config: unknown config key 'num_mode'"):
        DeMoPlanner({"num_mode": 3})
    planner = DeMoPlanner(TINY)
    bad = encoder_out(2)
    bad["agent_queries"] = torch.randn(2, 30, 16)
    with pytest.raises(ValueError, match="'agent_queries' has shape \\(2, 30, 16\\)"):
        planner(bad, torch.randn(2, 8))
    missing = encoder_out(2)
    del missing["trajectory_query"]
    with pytest.raises(KeyError, match="trajectory_query"):
        planner(missing, torch.randn(2, 8))


def _zero_last_layers(planner):
    """Heads output 0, so every trajectory is the motion prior (the cascade adds offsets to the previous layer)."""
    for head in [planner.state_head, planner.mode_head] + [layer.traj_head for layer in planner.hybrid]:
        torch.nn.init.zeros_(head[-1].weight)
        torch.nn.init.zeros_(head[-1].bias)


@pytest.mark.parametrize("prior", ["none", "constant_velocity"])
def test_heads_predict_offsets_from_the_motion_prior(prior):
    torch.manual_seed(0)
    planner = DeMoPlanner({**TINY, "motion_prior": prior, "ego_norm": True}).eval()
    _zero_last_layers(planner)
    status = torch.zeros(2, 8)
    status[:, 4:6] = torch.tensor([[10.0, 0.0], [4.0, -1.0]])  # ego-frame velocity (vx, vy)
    status[:, 6:8] = 3.0  # acceleration is not part of the constant-velocity prior
    with torch.no_grad():
        out = planner(encoder_out(2), status)
    t = 0.5 * torch.arange(1, 9, dtype=torch.float32)
    expected = torch.zeros(2, 8, 3)
    if prior == "constant_velocity":
        expected[0, :, 0] = 10.0 * t
        expected[1, :, 0], expected[1, :, 1] = 4.0 * t, -1.0 * t
    torch.testing.assert_close(out["ts_trajectory"], expected)
    for key in ("m_trajectories", "mode_trajectories"):
        torch.testing.assert_close(out[key], expected[:, None].expand(-1, 4, -1, -1))
    with pytest.raises(ValueError, match="'motion_prior' = 'cv'"):
        DeMoPlanner({**TINY, "motion_prior": "cv"})


def test_ego_state_queries_condition_the_state_branch_on_the_status():
    """Without context attention the state branch cannot see the status; with ego_state_queries it does."""
    torch.manual_seed(0)
    cfg = {**TINY, "state_cross_layers": 0}
    enc, status = encoder_out(1), torch.zeros(1, 8)
    moved = status.clone()
    moved[0, 4] = 5.0
    with torch.no_grad():
        plain = DeMoPlanner(cfg).eval()
        assert torch.equal(plain(enc, status)["ts_trajectory"], plain(enc, moved)["ts_trajectory"])
        torch.manual_seed(0)
        conditioned = DeMoPlanner({**cfg, "ego_state_queries": True}).eval()
        assert not torch.allclose(conditioned(enc, status)["ts_trajectory"], conditioned(enc, moved)["ts_trajectory"])


def test_overfits_a_fixed_batch():
    torch.manual_seed(0)
    planner = DeMoPlanner(TINY)
    enc, status = encoder_out(4, seed=1), torch.randn(4, 8)
    t = torch.arange(1, 9, dtype=torch.float32)
    target = torch.stack([torch.stack([t * v, t * t * c, torch.full_like(t, c)], -1)
                          for v, c in ((1.0, 0.0), (2.0, 0.1), (0.5, -0.1), (1.5, 0.05))])
    optimizer = torch.optim.AdamW(planner.parameters(), lr=2e-3)
    history = []
    for _ in range(60):
        terms = planner_loss(planner(enc, status), target)
        optimizer.zero_grad()
        terms["loss"].backward()
        optimizer.step()
        history.append({k: v.item() for k, v in terms.items()})
    # The score cross-entropy jumps when the winning mode changes, so judge the last steps on average.
    assert sum(h["loss"] for h in history[-5:]) / 5 < 0.3 * history[0]["loss"], (history[0], history[-1])
    assert history[-1]["final_reg"] < 0.1 * history[0]["final_reg"], (history[0], history[-1])
    planner.eval()
    with torch.no_grad():
        modes = planner(enc, status)["mode_trajectories"][..., :2]
    min_ade = (modes - target[:, None, :, :2]).norm(dim=-1).mean(-1).min(-1).values.mean()
    assert min_ade < 1.0, min_ade
