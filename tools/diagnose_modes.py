"""How well a multi-mode planner (DeMo-E2E++) picks among its own modes, on a split: every mode scored.

  python tools/diagnose_modes.py checkpoint=exp/demo_e2e_cpu/checkpoints/best.pt          # navval, v1.1
  python tools/diagnose_modes.py checkpoint=... split=navtest metric=v2 out=exp/modes_navtest.json

Prints the selected mode's PDM score next to the oracle (the best of the K modes per scene), the mean over the
modes and two rules that do not look at the scene (the mode that travels least; the medoid mode), per sub-score;
the points lost to the oracle by the first failing sub-score of the selected mode; and, for PDM-aware heads, the
correlation of each predicted sub-score with the real one (e2e.mode_diagnostics). Scenes that cannot be scored
are listed with the reason. Features come from the training job's feature cache (built if absent), worlds from
the split's metric cache (built as the evaluator builds it). `out=` also writes the report as JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

from demo_cli import run_command
from navsim_io.config import ConfigError, parse_tool_args
from navsim_io.dataset import SPLIT_DEFAULTS, open_split, resolve_paths
from navsim_io.fileio import atomic_write_bytes
from navsim_io.provenance import run_stamp

DEFAULTS = {
    **SPLIT_DEFAULTS,
    "split": "navval",
    "checkpoint": None,  # a tools/train_e2e.py checkpoint of a multi-mode agent (it holds its config)
    "feature_cache": None,  # default: the training job's (<exp_root>/training_cache/<dataset id>)
    "batch_size": 16,
    "out": None,  # optional JSON report
}
CHECKS = {"batch_size": "positive_int"}


def run(argv: list[str] | None) -> int:
    cfg = parse_tool_args(argv, DEFAULTS, __doc__, checks=CHECKS)
    if not cfg["checkpoint"] or not Path(cfg["checkpoint"]).is_file():
        raise ConfigError(f"checkpoint= must name a training checkpoint; got {cfg['checkpoint']!r}")
    import torch

    from e2e.agents import agent_from_checkpoint
    from e2e.agents.demo.planner import pdm_columns
    from e2e.data import Dataset, feature_cache_root
    from e2e.mode_diagnostics import collect_modes, format_mode_report, mode_report, score_modes
    from navsim_io.pdm.cache_builder import prepare_cache

    torch.set_num_threads(max(1, int(cfg["workers"])))
    agent = agent_from_checkpoint(cfg["checkpoint"])
    paths = resolve_paths(cfg)
    spec, loader = open_split(cfg, paths, agent.get_sensor_config())
    cache_dir = Path(cfg["feature_cache"]) if cfg["feature_cache"] else feature_cache_root(paths)
    dataset = Dataset(loader, agent.get_feature_builders(), agent.get_target_builders(), cache_path=cache_dir,
                      workers=int(cfg["workers"]), progress=bool(cfg["progress"]))
    cache, _ = prepare_cache(cfg, paths, spec, loader)
    collected = collect_modes(agent, dataset, int(cfg["batch_size"]))
    tokens = list(dataset.tokens)
    worlds = {t: cache.load(t) for t in tokens if t in cache}
    scores, kept, failed = score_modes(worlds, tokens, collected["modes"], cfg["metric"])
    if not kept:
        raise ConfigError(f"no scene of {cfg['split']} could be scored: e.g. {next(iter(failed.items()))}")
    predicted = None
    if "predicted" in collected:
        columns = pdm_columns(agent.config["planner"]["pdm_scoring"])
        predicted = {c: collected["predicted"][kept, :, i] for i, c in enumerate(columns)}
    report = mode_report(scores, collected["selected"][kept], collected["modes"][kept], predicted)
    print(f"{agent.name()} ({cfg['checkpoint']}) on {cfg['split']}, PDM score {cfg['metric']}:")
    print(format_mode_report(report))
    for token, reason in failed.items():
        print(f"not scored: {token}: {reason}")
    if cfg["out"]:
        payload = {"report": report, "failed": failed, "config": cfg,
                   **run_stamp(("torch",), metric_version=cfg["metric"], checkpoint=str(cfg["checkpoint"]))}
        atomic_write_bytes(Path(cfg["out"]), json.dumps(payload, indent=2, default=float).encode())
        print(f"report: {cfg['out']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: run(argv), on_interrupt="rerun the same command")


if __name__ == "__main__":
    raise SystemExit(main())
