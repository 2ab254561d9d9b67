"""Benchmark the DeMo-E2E++ planner: its latency next to TransFuser's, the Mamba scan variants, the CPU training step.

  python tools/bench_planner.py                          # CPU, torch's default threads
  python tools/bench_planner.py threads=2 repeats=20
  python tools/bench_planner.py device=cuda batch=16

Figures (medians over `repeats` after `warmup` runs; random inputs of the configured shapes; eval mode, no_grad):
  1. parameters of the encoder and the planner at the paper and the CPU setting;
  2. per setting: TransFuser (encoder + its heads, i.e. NAVSIM's TransFuser agent), its trajectory head alone, the
     DeMo planner on the encoder's outputs, the whole DeMo agent; the planner's share relative to TransFuser (the
     target: DeMo adds <= 25 % to TransFuser at the paper resolution) and relative to the trajectory head it
     replaces. The runs are interleaved so that every variant sees the same machine load;
  3. the Mamba scan variants (reference loop, fused, parallel) forward and forward+backward at the shape of one
     hybrid-layer Mamba of the paper setting (scan_batch x K sequences of T steps, d_inner 2C, d_state 16);
  4. the training step of the whole DeMo agent at the CPU setting (forward, loss, backward, AdamW step) and the
     projected minutes for `train_scenes` scenes x the config's epochs.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch

from demo_cli import run_command
from e2e.agents.demo import DeMoE2EAgent
from e2e.layers.mamba import selective_scan
from e2e.runtime import to_device
from e2e.summary import count_parameters, dummy_batch, dummy_features, median_seconds, sync, training_step
from navsim_io.config import parse_tool_args, read_yaml

REPO = Path(__file__).resolve().parents[1]
DEFAULTS = {
    "paper_config": str(REPO / "configs" / "demo_e2e.yaml"),
    "cpu_config": str(REPO / "configs" / "demo_e2e_cpu.yaml"),
    "device": "cpu",
    "threads": 0,  # torch.set_num_threads; 0 = torch's default
    "batch": 1,
    "repeats": 10,
    "warmup": 2,
    "scan_batch": 4,  # scenes per scan timing: scan_batch * K sequences
    "scan_repeats": 5,
    "train_step": True,
    "train_steps": 5,
    "train_scenes": 2000,
    "seed": 0,
}


def _median_ms(times: list[float]) -> float:
    return 1e3 * statistics.median(times)


def build_agent(path: str) -> tuple[DeMoE2EAgent, dict]:
    """The DeMo agent of a config YAML (its `train:` section returned separately)."""
    config = read_yaml(path)
    train = config.pop("train", {}) or {}
    return DeMoE2EAgent(config), train


def latency(agent: DeMoE2EAgent, cfg: dict, device: torch.device) -> dict[str, float]:
    """Interleaved medians (ms) of TransFuser, its trajectory head, the DeMo planner and the DeMo agent."""
    agent.to(device).eval()
    features = to_device(dummy_features(agent, cfg["batch"]), device)
    encoder, planner = agent._transfuser_model, agent._planner
    with torch.no_grad():
        encoded = encoder(features)
        runs = {
            "transfuser": lambda: encoder(features),
            "trajectory_head": lambda: encoder._trajectory_head(encoded["trajectory_query"][:, None]),
            "planner": lambda: planner(encoded, features["status_feature"]),
            "demo_agent": lambda: agent(features),
        }
        times: dict[str, list[float]] = {k: [] for k in runs}
        for i in range(cfg["warmup"] + cfg["repeats"]):
            for name, run in runs.items():
                sync(device)
                start = time.perf_counter()
                run()
                sync(device)
                if i >= cfg["warmup"]:
                    times[name].append(time.perf_counter() - start)
    return {k: _median_ms(v) for k, v in times.items()}


def scan_timings(agent: DeMoE2EAgent, cfg: dict, device: torch.device) -> tuple[tuple, dict]:
    """Forward and forward+backward ms of each scan variant at one hybrid-layer Mamba's shape."""
    p = agent.config["planner"]
    seqs, length, dim, state = cfg["scan_batch"] * p["num_modes"], p["num_poses"], p["expand"] * p["d_model"], \
        p["d_state"]
    g = torch.Generator().manual_seed(cfg["seed"])
    inputs = [torch.randn(seqs, length, dim, generator=g), torch.rand(seqs, length, dim, generator=g) * 0.1,
              -torch.arange(1, state + 1, dtype=torch.float32).repeat(dim, 1),
              torch.randn(seqs, length, state, generator=g), torch.randn(seqs, length, state, generator=g)]
    inputs = [t.to(device).requires_grad_() for t in inputs]
    methods = ["reference", "fused", "parallel"] + (["auto"] if device.type == "cuda" else [])
    out = {}
    for method in methods:
        fwd, both = [], []
        for i in range(1 + cfg["scan_repeats"]):
            sync(device)
            start = time.perf_counter()
            with torch.no_grad():
                selective_scan(*inputs, method=method)
            sync(device)
            mid = time.perf_counter()
            selective_scan(*inputs, method=method).sum().backward()
            sync(device)
            if i:
                fwd.append(mid - start)
                both.append(time.perf_counter() - mid)
        out[method] = (_median_ms(fwd), _median_ms(both))
    return (seqs, length, dim, state), out


def train_step_seconds(agent: DeMoE2EAgent, batch: int, steps: int, device: torch.device) -> float:
    agent.to(device).train()
    features, targets = dummy_batch(agent, batch, device)
    optimizer = agent.get_optimizers()
    return median_seconds(lambda: training_step(agent, optimizer, features, targets), steps, device=device)


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: run(argv), on_interrupt="rerun the same command")


def run(argv: list[str] | None) -> int:
    cfg = parse_tool_args(argv, DEFAULTS, __doc__)
    if cfg["threads"]:
        torch.set_num_threads(int(cfg["threads"]))
    device = torch.device(cfg["device"])
    torch.manual_seed(cfg["seed"])
    print(f"device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}, batch {cfg['batch']}")
    agents = {}
    for setting in ("paper", "cpu"):
        agents[setting] = build_agent(cfg[f"{setting}_config"])
        agent = agents[setting][0]
        p = agent.config["planner"]
        print(f"\n[{setting}] {cfg[f'{setting}_config']}: K {p['num_modes']}, T {p['num_poses']}, C {p['d_model']}, "
              f"{p['hybrid_layers']} hybrid layers, {p['deform_heads']}x{p['deform_points']} deformable points")
        encoder, head = agent._transfuser_model, agent._transfuser_model._trajectory_head
        print(f"  parameters: encoder {count_parameters(encoder):,}, planner {count_parameters(agent._planner):,} "
              f"(TransFuser trajectory head, unused by DeMo: {count_parameters(head):,})")
        ms = latency(agent, cfg, device)
        print(f"  latency ms: TransFuser {ms['transfuser']:.1f}, its trajectory head {ms['trajectory_head']:.3f}, "
              f"DeMo planner {ms['planner']:.1f}, DeMo agent {ms['demo_agent']:.1f}")
        print(f"  DeMo planner / TransFuser = {100 * ms['planner'] / ms['transfuser']:.1f} % "
              f"(DeMo agent / TransFuser - 1 = {100 * (ms['demo_agent'] / ms['transfuser'] - 1):.1f} %); "
              f"DeMo planner / trajectory head = {ms['planner'] / ms['trajectory_head']:.0f}x")

    shape, scans = scan_timings(agents["paper"][0], cfg, device)
    print(f"\n[mamba scan] (sequences, T, d_inner, d_state) = {shape}: ms forward / forward+backward")
    for method, (fwd, both) in scans.items():
        print(f"  {method:<9} {fwd:8.2f} / {both:8.2f}   (x{scans['reference'][1] / both:.2f} vs reference fwd+bwd)")

    if cfg["train_step"]:
        agent, train = agents["cpu"]
        batch, epochs = int(train.get("batch_size", 16)), int(train.get("epochs", 1))
        seconds = train_step_seconds(agent, batch, cfg["train_steps"], device)
        steps = cfg["train_scenes"] // batch * epochs
        print(f"\n[cpu training step] batch {batch}: {seconds:.3f} s/step -> {cfg['train_scenes']} scenes x "
              f"{epochs} epochs = {steps} steps = {steps * seconds / 60:.1f} min (model only: no data loading, "
              f"random PDM targets)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
