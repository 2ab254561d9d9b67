"""Summarise an agent's model: parameters per top-level module, every stage's tensor shapes in one forward pass at the
configured resolution, and CPU latency at batch 1.

    python tools/model_summary.py                                   # configs/transfuser.yaml (paper setting)
    python tools/model_summary.py config=configs/transfuser_cpu.yaml
    python tools/model_summary.py config=configs/ltf.yaml threads=2 runs=5 camera_width=512

The last line is `total parameters: <N>`.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

from e2e.agents import build_agent
from e2e.features import lidar_resolution
from navsim_io.config import ConfigError, parse_tool_args, read_yaml

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "transfuser.yaml"
TOOL_DEFAULTS = {"threads": 1, "runs": 3, "batch": 1}


def agent_and_tool_options(argv: list[str], tool_defaults: dict) -> tuple[dict, dict]:
    """`config=<agent yaml>` picks the agent config; other key=value set tool options or override agent keys."""
    paths = [a.split("=", 1)[1] for a in argv if a.startswith("config=")]
    path = paths[-1] if paths else str(DEFAULT_CONFIG)
    agent_config = read_yaml(path)
    clash = sorted(set(agent_config) & set(tool_defaults))
    if clash:
        raise ConfigError(f"{path}: keys {clash} clash with this tool's options")
    merged = parse_tool_args([a for a in argv if not a.startswith("config=")], {**tool_defaults, **agent_config},
                             __doc__)
    return ({k: v for k, v in merged.items() if k not in tool_defaults},
            {**{k: merged[k] for k in tool_defaults}, "config": path})


def dummy_features(agent, batch: int) -> dict[str, torch.Tensor]:
    """Random inputs with the shapes the agent's feature builders produce."""
    config = agent.config
    if "camera_width" not in config:  # ego-status MLP
        return {"ego_status": torch.rand(batch, 8)}
    nx, ny = lidar_resolution(config)
    features = {"camera_feature": torch.rand(batch, 3, config["camera_height"], config["camera_width"]),
                "status_feature": torch.rand(batch, 8)}
    if not config["latent"]:
        features["lidar_feature"] = torch.rand(batch, 2 if config["use_ground_plane"] else 1, nx, ny)
    return features


def _shape(value) -> str:
    if isinstance(value, torch.Tensor):
        return "x".join(str(s) for s in value.shape)
    if isinstance(value, (tuple, list)):
        return ", ".join(_shape(v) for v in value)
    if isinstance(value, dict):
        return ", ".join(f"{k}: {_shape(v)}" for k, v in value.items())
    return type(value).__name__


def stage_shapes(agent: nn.Module, features: dict) -> list[tuple[str, str]]:
    """(module name, output shape) of every module down to depth 4, in call order, from one forward pass."""
    rows, hooks = [], []
    for name, module in agent.named_modules():
        if name and name.count(".") <= 3 and not isinstance(module, (nn.ModuleList, nn.Identity)):
            hooks.append(module.register_forward_hook(lambda m, i, o, n=name: rows.append((n, _shape(o)))))
    try:
        with torch.no_grad():
            out = agent(features)
    finally:
        for hook in hooks:
            hook.remove()
    rows += [(f"output[{k!r}]", _shape(v)) for k, v in out.items()]
    return rows


def fusion_table(rows: list[tuple[str, str]]) -> list[str]:
    """NAVSIM's shape table (navsim_format.md §4.4): each ResNet level of both branches and the GPT width."""
    shapes = dict(rows)
    lines = [f"  {'stage':<20s} {'image branch':<16s} {'LiDAR branch':<16s} GPT n_embd"]
    for level, (label, gpt) in enumerate([("stem", None), ("layer1 + fusion 0", 0), ("layer2 + fusion 1", 1),
                                          ("layer3 + fusion 2", 2), ("layer4 + fusion 3", 3)]):
        module = "act1" if level == 0 else f"layer{level}"
        image = next((v for k, v in shapes.items() if k.endswith(f"image_encoder.{module}")), "-")
        lidar = next((v for k, v in shapes.items() if k.endswith(f"lidar_encoder.{module}")), "-")
        width = "-"
        if gpt is not None:
            fused = next((v for k, v in shapes.items() if k.endswith(f"transformers.{gpt}")), None)
            width = fused.split(",")[0].split("x")[1] if fused else "-"
        lines.append(f"  {label:<20s} {image.split('x', 1)[-1]:<16s} {lidar.split('x', 1)[-1]:<16s} {width}")
    return lines


def main(argv=None) -> None:
    config, options = agent_and_tool_options(list(sys.argv[1:] if argv is None else argv), TOOL_DEFAULTS)
    torch.set_num_threads(int(options["threads"]))
    torch.manual_seed(0)
    agent = build_agent(config["agent"], config).eval()
    print(f"config: {options['config']}  agent: {agent.name()}")
    print("\nparameters per top-level module:")
    for prefix, module in agent.named_children():
        for name, child in module.named_children() if len(list(module.children())) > 1 else [(prefix, module)]:
            label = name if name == prefix else f"{prefix}.{name}"
            print(f"  {label:<45s} {sum(p.numel() for p in child.parameters()):>12,d}")
    features = dummy_features(agent, int(options["batch"]))
    print("\ninputs: " + ", ".join(f"{k} {_shape(v)}" for k, v in features.items()))
    print("\nforward pass shapes:")
    stage_rows = stage_shapes(agent, features)
    for name, shape in stage_rows:
        print(f"  {name:<60s} {shape}")
    if any("image_encoder" in name for name, _ in stage_rows):
        print("\nTransFuser stages (channels x height x width):")
        print("\n".join(fusion_table(stage_rows)))
    times = []
    with torch.no_grad():
        agent(features)  # warm-up
        for _ in range(int(options["runs"])):
            start = time.perf_counter()
            agent(features)
            times.append(time.perf_counter() - start)
    print(f"\nCPU latency (batch {options['batch']}, {options['threads']} threads, median of {options['runs']}): "
          f"{1000 * statistics.median(times):.1f} ms")
    print(f"total parameters: {sum(p.numel() for p in agent.parameters())}")


if __name__ == "__main__":
    main(sys.argv[1:])
