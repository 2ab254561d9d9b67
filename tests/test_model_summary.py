"""e2e.summary (what tools/model_summary.py prints) on every agent config in configs/, at a tiny resolution."""

from pathlib import Path

import pytest

from e2e.agents import build_agent
from e2e.summary import format_summary, load_agent_config, resolved_agent_config, summarize
from navsim_io.config import read_yaml

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
# Small image and LiDAR raster (2 x 2 BEV tokens, an 8 x 8 FPN map) and BEV target: widths and depths stay as
# configured, only the resolution shrinks, so every config's architecture is exercised quickly.
TINY = {"camera_width": 64, "camera_height": 32, "pixels_per_meter": 1.0, "bev_pixel_width": 32,
        "bev_pixel_height": 16, "bev_pixel_size": 2.0}


def tiny_overrides(path: Path) -> list[str]:
    config = resolved_agent_config(read_yaml(path))
    if isinstance(config.get("encoder"), dict):
        return [f"encoder.{k}={v}" for k, v in TINY.items()]
    return [f"{k}={v}" for k, v in TINY.items()] if "camera_width" in config else []


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_summary_of_every_config(path):
    config = load_agent_config(path, tiny_overrides(path))
    summary = summarize(config, runs=1, threads=1)
    built = build_agent(config["agent"], config)  # built independently of the summary
    assert summary.total_parameters > 0
    assert summary.total_parameters == sum(p.numel() for p in built.parameters())
    assert summary.total_parameters == sum(p.numel() for p in summary.agent.parameters())
    assert sum(count for _, count in summary.modules) == summary.total_parameters
    assert summary.latency_ms > 0
    lines = format_summary(summary, str(path))
    assert lines[-1] == f"total parameters: {summary.total_parameters}"
    assert any(name == "output['trajectory']" for name, _ in summary.stages)
    if config["agent"] == "demo_e2e":
        assert 0 < summary.planner_parameters < summary.total_parameters
        assert summary.planner_share == summary.planner_parameters / summary.total_parameters
        assert summary.encoder_latency_ms > 0 and summary.planner_latency_ms > 0
        assert any(line.startswith("DeMo planner parameters:") for line in lines)
    else:
        assert summary.planner_parameters is None


def test_resnet34_ignores_backbone_stem_width():
    """Why configs/demo_e2e_cpu.yaml sets no encoder.backbone_stem_width: timm's resnet34 stem is 64 wide anyway."""
    path = Path(__file__).resolve().parents[1] / "configs" / "demo_e2e_cpu.yaml"
    config = load_agent_config(path, tiny_overrides(path))
    assert config["encoder"]["image_architecture"] == config["encoder"]["lidar_architecture"] == "resnet34"
    with_stem = load_agent_config(path, tiny_overrides(path) + ["encoder.backbone_stem_width=16"])
    count = sum(p.numel() for p in build_agent("demo_e2e", config).parameters())
    assert count == sum(p.numel() for p in build_agent("demo_e2e", with_stem).parameters())
