"""Model summary of an agent config: parameters per module, forward-pass shapes and batch-1 CPU latency.

`summarize(config)` builds the agent of a resolved agent config (see `load_agent_config`), runs one forward pass on
random inputs shaped like its feature builders' output, and times it. For the DeMo-E2E++ agent it also reports the
planner's share of the parameters and the latency of the planner alone next to that of the TransFuser encoder it
sits on (docs/model.md, "Model summary"). `tools/model_summary.py` prints `format_summary(summarize(...))`.

The random batches (`dummy_features`, `dummy_batch`), the training step (`training_step`) and the timing
(`median_seconds`) are also what the benchmarks (tools/bench_planner.py, tools/bench_gpu.py) measure with, so that
every tool times the same thing.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from e2e.agents import build_agent, resolved_agent_config
from e2e.agents.demo.planner import pdm_columns
from e2e.agents.transfuser.features import lidar_resolution
from e2e.runtime import to_device
from navsim_io.config import apply_overrides, read_yaml


def load_agent_config(path: str | Path, overrides: list[str] | None = None) -> dict:
    """The resolved agent config of an agent YAML (configs/*.yaml) with dotted `key=value` overrides applied; any
    model key can be overridden (e.g. `camera_width=512`, `encoder.camera_width=512`), an unknown key is an error."""
    return apply_overrides(resolved_agent_config(read_yaml(path)), list(overrides or []))


def feature_config(agent: nn.Module) -> dict | None:
    """The TransFuser feature settings of an agent (its own config, or the DeMo agent's `encoder` section);
    None for an agent without camera/LiDAR features (the ego-status MLP)."""
    config = agent.config
    config = config.get("encoder", config) if isinstance(config.get("encoder"), dict) else config
    return config if "camera_width" in config else None


def dummy_features(agent: nn.Module, batch: int = 1) -> dict[str, torch.Tensor]:
    """Random inputs with the shapes the agent's feature builders produce."""
    config = feature_config(agent)
    if config is None:
        return {"ego_status": torch.rand(batch, 8)}
    nx, ny = lidar_resolution(config)
    features = {"camera_feature": torch.rand(batch, 3, config["camera_height"], config["camera_width"]),
                "status_feature": torch.rand(batch, 8)}
    if not config["latent"]:
        features["lidar_feature"] = torch.rand(batch, 2 if config["use_ground_plane"] else 1, nx, ny)
    return features


def dummy_targets(config: dict, batch: int) -> dict[str, torch.Tensor]:
    """Random targets with the shapes TransFuser's target builder produces for feature settings `config`: a
    forward-moving trajectory, five labelled agents, a BEV class map."""
    boxes = config["num_bounding_boxes"]
    labels = torch.zeros(batch, boxes, dtype=torch.bool)
    labels[:, :min(5, boxes)] = True
    return {"trajectory": torch.cumsum(torch.rand(batch, config["num_poses"], 3), dim=1),
            "agent_states": torch.rand(batch, boxes, 5) * 10,
            "agent_labels": labels,
            "bev_semantic_map": torch.randint(0, config["num_bev_classes"],
                                              (batch, config["bev_pixel_height"], config["bev_pixel_width"]))}


class RandomModeScorer:
    """Stands in for e2e.pdm_targets.ModeScorer (numpy on the CPU, needing a metric cache): random sub-scores of
    every mode, so that a benchmark times the model alone."""

    def __init__(self, metric: str):
        self.columns = len(pdm_columns(metric))

    def __call__(self, scene_index: torch.Tensor, trajectories: torch.Tensor) -> torch.Tensor:
        return torch.rand(*trajectories.shape[:3], self.columns, device=trajectories.device)


def dummy_batch(agent: nn.Module, batch: int, device: torch.device | str = "cpu") -> tuple[dict, dict]:
    """A random training batch on `device` that the agent's loss accepts: `dummy_features`, `dummy_targets`, and
    the PDM targets its `training_request` has the training job prepare (the anchors' sub-scores, or the scene
    index a mode scorer reads, with a `RandomModeScorer` installed in the agent). Anchors stay as built (zeros)."""
    features, targets = dummy_features(agent, batch), dummy_targets(feature_config(agent), batch)
    request = agent.training_request() or {}
    if request.get("pdm_targets") == "anchors":
        targets["anchor_scores"] = torch.rand(batch, request["num_anchors"], len(pdm_columns(request["pdm_metric"])))
    elif request.get("pdm_targets") == "modes":
        targets["scene_index"] = torch.arange(batch)
        agent.set_mode_scorer(RandomModeScorer(request["pdm_metric"]))
    return to_device(features, device), to_device(targets, device)


def training_step(agent: nn.Module, optimizer: torch.optim.Optimizer, features: dict, targets: dict,
                  dtype: torch.dtype | None = None, scaler: torch.amp.GradScaler | None = None) -> torch.Tensor:
    """One optimizer step as `e2e.training.fit` takes it: forward and loss under autocast to `dtype` (None = full
    precision), backward through `scaler` (fp16) when given. The gradients stay set for inspection."""
    device_type = next(agent.parameters()).device.type
    optimizer.zero_grad(set_to_none=True)
    with torch.autocast(device_type=device_type, dtype=dtype or torch.float32, enabled=dtype is not None):
        loss = agent.compute_loss(features, targets, agent(features))
    if scaler is None:
        loss.backward()
        optimizer.step()
    else:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    return loss.detach()


def sync(device: torch.device | str | None) -> None:
    """Wait for the kernels queued on a CUDA device (a no-op elsewhere), so that wall time covers them."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def median_seconds(fn, repeats: int, warmup: int = 1, device: torch.device | str | None = None) -> float:
    """Median wall time of `fn()` over `repeats` calls after `warmup` untimed ones, synchronising `device`."""
    times = []
    for i in range(int(warmup) + max(1, int(repeats))):
        sync(device)
        start = time.perf_counter()
        fn()
        sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def shape_text(value) -> str:
    """`1x3x256x1024` for a tensor; tuples, lists and dicts joined by commas."""
    if isinstance(value, torch.Tensor):
        return "x".join(str(s) for s in value.shape)
    if isinstance(value, (tuple, list)):
        return ", ".join(shape_text(v) for v in value)
    if isinstance(value, dict):
        return ", ".join(f"{k}: {shape_text(v)}" for k, v in value.items())
    return type(value).__name__


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def module_parameters(agent: nn.Module) -> list[tuple[str, int]]:
    """(name, parameter count) of each top-level module, or of its children when it has several."""
    rows = []
    for prefix, module in agent.named_children():
        children = list(module.named_children())
        for name, child in children if len(children) > 1 else [(prefix, module)]:
            rows.append((name if name == prefix else f"{prefix}.{name}", count_parameters(child)))
    return rows


def stage_shapes(agent: nn.Module, features: dict) -> list[tuple[str, str]]:
    """(module name, output shape) of every module down to depth 4, in call order, from one forward pass."""
    rows, hooks = [], []
    for name, module in agent.named_modules():
        if name and name.count(".") <= 3 and not isinstance(module, (nn.ModuleList, nn.Identity)):
            hooks.append(module.register_forward_hook(lambda m, i, o, n=name: rows.append((n, shape_text(o)))))
    try:
        with torch.no_grad():
            out = agent(features)
    finally:
        for hook in hooks:
            hook.remove()
    return rows + [(f"output[{k!r}]", shape_text(v)) for k, v in out.items()]


def fusion_table(rows: list[tuple[str, str]]) -> list[str]:
    """TransFuser's shape table (docs/data_format.md, 'TransFuser features and network shapes'): each ResNet
    level of both branches and the GPT width."""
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


def median_ms(fn, runs: int) -> float:
    """Median wall time of `fn()` in milliseconds over `runs` calls after one warm-up call, under no_grad."""
    with torch.no_grad():
        return 1000.0 * median_seconds(fn, runs)


@dataclass
class ModelSummary:
    agent_name: str
    agent: nn.Module
    total_parameters: int
    modules: list[tuple[str, int]]
    inputs: dict[str, str]
    stages: list[tuple[str, str]]
    latency_ms: float
    runs: int
    threads: int
    batch: int
    # DeMo-E2E++ only: the planner's parameters and the latencies of the encoder and the planner alone.
    planner_parameters: int | None = None
    encoder_latency_ms: float | None = None
    planner_latency_ms: float | None = None

    @property
    def planner_share(self) -> float | None:
        return None if self.planner_parameters is None else self.planner_parameters / self.total_parameters


def summarize(config: dict, runs: int = 3, threads: int = 1, batch: int = 1, seed: int = 0) -> ModelSummary:
    """Build the agent of a resolved agent config (`agent: <name>` + model keys), trace one forward pass and time
    `runs` of them at `batch` on the CPU with `threads` intra-op threads (restored afterwards)."""
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        torch.manual_seed(seed)
        agent = build_agent(config["agent"], config).eval()
        features = dummy_features(agent, int(batch))
        summary = ModelSummary(
            agent_name=agent.name(), agent=agent, total_parameters=count_parameters(agent),
            modules=module_parameters(agent), inputs={k: shape_text(v) for k, v in features.items()},
            stages=stage_shapes(agent, features), latency_ms=median_ms(lambda: agent(features), runs),
            runs=max(1, int(runs)), threads=int(threads), batch=int(batch))
        planner = getattr(agent, "_planner", None)
        if planner is not None:  # DeMo-E2E++: TransFuser encoder + planner
            encoder = agent._transfuser_model
            with torch.no_grad():
                encoded = encoder(features)
            summary.planner_parameters = count_parameters(planner)
            summary.encoder_latency_ms = median_ms(lambda: encoder(features), runs)
            summary.planner_latency_ms = median_ms(lambda: planner(encoded, features["status_feature"]), runs)
        return summary
    finally:
        torch.set_num_threads(previous_threads)


def format_summary(summary: ModelSummary, source: str = "") -> list[str]:
    """The printed report; the last line is `total parameters: <N>`."""
    lines = [f"config: {source}  agent: {summary.agent_name}" if source else f"agent: {summary.agent_name}",
             "", "parameters per top-level module:"]
    lines += [f"  {label:<45s} {count:>12,d}" for label, count in summary.modules]
    lines += ["", "inputs: " + ", ".join(f"{k} {v}" for k, v in summary.inputs.items()), "", "forward pass shapes:"]
    lines += [f"  {name:<60s} {shape}" for name, shape in summary.stages]
    if any("image_encoder" in name for name, _ in summary.stages):
        lines += ["", "TransFuser stages (channels x height x width):"] + fusion_table(summary.stages)
    threads = f"{summary.threads} thread" + ("" if summary.threads == 1 else "s")
    where = f"batch {summary.batch}, {threads}, median of {summary.runs}"
    lines += ["", f"CPU latency ({where}): {summary.latency_ms:.1f} ms"]
    if summary.planner_parameters is not None:
        added = 100.0 * summary.planner_latency_ms / summary.encoder_latency_ms
        share = 100.0 * summary.planner_share
        lines.append(f"DeMo planner parameters: {summary.planner_parameters:,d} ({share:.1f} % of the agent)")
        lines.append(f"CPU latency alone ({where}): TransFuser encoder {summary.encoder_latency_ms:.1f} ms, "
                     f"DeMo planner {summary.planner_latency_ms:.1f} ms (+{added:.1f} % of TransFuser)")
    lines.append(f"total parameters: {summary.total_parameters}")
    return lines
