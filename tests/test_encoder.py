"""TransFuser encoder: output shapes at tiny configs, the GPT attention, latent mode, config validation, gradients."""

from __future__ import annotations

import math
import re

import pytest
import torch
import torch.nn.functional as F

from e2e.agents.transfuser.loss import transfuser_loss
from e2e.agents.transfuser.model import TRANSFUSER_DEFAULTS, SelfAttention, TransfuserEncoder, transfuser_config
from navsim_io.config import ConfigError

# Narrow ResNets (one block per stage), small camera; LiDAR 64 x 64 (1 px/m) -> a 2 x 2 BEV token grid.
TINY = {"camera_width": 128, "camera_height": 32, "pixels_per_meter": 1.0, "backbone_channels": [8, 8, 16, 16],
        "backbone_depths": [1, 1, 1, 1], "n_head": 2, "d_model": 32, "tf_d_ffn": 64,
        "tf_num_head": 4, "tf_num_layers": 1, "bev_features_channels": 16, "bev_pixel_width": 64,
        "bev_pixel_height": 32, "bev_pixel_size": 1.0}
# The contract's token/map shapes (LiDAR 256 x 256 -> 64 BEV tokens, 64 x 64 x 64 FPN map) with narrow widths.
CONTRACT = {**TINY, "pixels_per_meter": 4.0, "bev_features_channels": 64, "bev_pixel_width": 256,
            "bev_pixel_height": 128, "bev_pixel_size": 0.25}


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny tensors on a shared machine: extra intra-op threads only add synchronisation (20x slower here)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _features(config: dict, batch: int = 2, lidar: bool = True) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    n = int((config["lidar_max_x"] - config["lidar_min_x"]) * config["pixels_per_meter"])
    out = {"camera_feature": torch.rand(batch, 3, config["camera_height"], config["camera_width"], generator=g),
           "status_feature": torch.rand(batch, 8, generator=g)}
    if lidar:
        out["lidar_feature"] = torch.rand(batch, 1, n, n, generator=g)
    return out


@pytest.mark.parametrize("overrides, tokens, fpn", [(TINY, 4, (16, 16, 16)), (CONTRACT, 64, (64, 64, 64))])
def test_forward_shapes(overrides, tokens, fpn):
    torch.manual_seed(0)
    model = TransfuserEncoder(overrides).eval()
    config = model.config
    with torch.no_grad():
        out = model(_features(config))
    d = config["d_model"]
    expected = {"trajectory": (2, 8, 3), "agent_states": (2, 30, 5), "agent_labels": (2, 30),
                "bev_semantic_map": (2, 7, config["bev_pixel_height"], config["bev_pixel_width"]),
                "bev_tokens": (2, tokens, d), "status_token": (2, d), "bev_feature_map": (2, *fpn),
                "agent_queries": (2, 30, d), "trajectory_query": (2, d)}
    assert {k: tuple(v.shape) for k, v in out.items()} == expected
    assert out["trajectory"][..., 2].abs().max() <= math.pi
    assert out["agent_states"][..., :2].abs().max() <= 32.0


def test_latent_transfuser_needs_no_lidar_and_learns_a_latent():
    model = TransfuserEncoder({**TINY, "latent": True}).eval()
    assert tuple(model._backbone.lidar_latent.shape) == (1, 1, 64, 64)
    with torch.no_grad():
        out = model(_features(model.config, lidar=False))
    assert out["trajectory"].shape == (2, 8, 3)
    with pytest.raises(ValueError, match="lidar_feature"):
        TransfuserEncoder(TINY)(_features(transfuser_config(TINY), lidar=False))


def test_gpt_attention_matches_scaled_dot_product_attention():
    torch.manual_seed(0)
    attn = SelfAttention(16, 4, 0.0, 0.0).eval()
    x = torch.randn(2, 7, 16)
    heads = [layer(x).view(2, 7, 4, 4).transpose(1, 2) for layer in (attn.query, attn.key, attn.value)]
    reference = F.scaled_dot_product_attention(*heads).transpose(1, 2).reshape(2, 7, 16)
    assert torch.allclose(attn(x), attn.proj(reference), atol=1e-6)


def test_every_parameter_gets_a_gradient_from_the_loss():
    torch.manual_seed(0)
    model = TransfuserEncoder(TINY)
    config = model.config
    out = model(_features(config))
    targets = {"trajectory": torch.randn(2, 8, 3), "agent_states": torch.randn(2, 30, 5),
               "agent_labels": torch.arange(30).repeat(2, 1) < 3,
               "bev_semantic_map": torch.randint(0, 7, (2, config["bev_pixel_height"], config["bev_pixel_width"]))}
    transfuser_loss(targets, out, config)["loss"].backward()
    assert [n for n, p in model.named_parameters() if p.grad is None] == []
    # timm zero-initialises each residual block's last BN (as in NAVSIM), so only the layers before it get exactly
    # zero gradient at initialisation; everything else (stems, GPTs, FPN, decoder, heads) must learn.
    zero = [n for n, p in model.named_parameters() if not p.grad.abs().sum() > 0]
    assert zero and all(re.search(r"_encoder\.layer\d\.\d+\.(conv1|bn1|conv2)\.", n) for n in zero)


def test_paper_setting_parameter_count_matches_navsim():
    with torch.device("meta"):
        model = TransfuserEncoder({})
    total = sum(p.numel() for p in model.parameters())
    assert total == 55_970_149  # NAVSIM's TransFuser: "about 56M"
    assert sum(p.numel() for p in model._backbone.image_encoder.parameters()) == 21_284_672  # timm resnet34 trunk


def test_pretrained_path_loads_a_local_timm_weights_file(tmp_path):
    import timm
    from safetensors.torch import save_file

    reference = timm.create_model("resnet34", channels=(8, 8, 16, 16), layers=(1, 1, 1, 1))
    save_file(reference.state_dict(), str(tmp_path / "resnet34.safetensors"))
    model = TransfuserEncoder({**TINY, "pretrained": True, "pretrained_path": str(tmp_path / "resnet34.safetensors")})
    image = model._backbone.image_encoder
    assert torch.equal(image.conv1.weight, reference.conv1.weight)
    assert torch.equal(image.layer4[0].bn2.running_var, reference.layer4[0].bn2.running_var)
    assert not torch.equal(model._backbone.lidar_encoder.layer1[0].conv1.weight, reference.layer1[0].conv1.weight)
    with pytest.raises(FileNotFoundError, match="pretrained_path"):
        TransfuserEncoder({**TINY, "pretrained": True, "pretrained_path": str(tmp_path / "missing.pth")})


def test_config_validation():
    with pytest.raises(ConfigError, match="TransFuser config: unknown config key 'camera_widht'"):
        transfuser_config({"camera_widht": 512})
    with pytest.raises(ValueError, match="camera_width = 500 must be a multiple of 32"):
        transfuser_config({"camera_width": 500})
    assert transfuser_config()["d_model"] == TRANSFUSER_DEFAULTS["d_model"] == 256
