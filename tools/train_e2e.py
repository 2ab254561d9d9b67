"""THE main job: data -> features -> train DeMo-E2E++ -> PDM-score it against the baselines -> comparison table.

  python tools/train_e2e.py                                    # everything, embedded default (synthetic data, CPU)
  python tools/train_e2e.py train.epochs=2 eval.max_scenes=20  # quicker
  python tools/train_e2e.py name=paper config=configs/demo_e2e.yaml train.device=cuda train.threads=0
  torchrun --nproc_per_node 4 tools/train_e2e.py name=paper config=configs/demo_e2e.yaml train.threads=0
                                                               # DDP: batch_size is per GPU; rank 0 evaluates
  python tools/train_e2e.py train.resume=true                  # continue an interrupted run (exactly); the
                                                               # default resume=auto does so whenever it can
  python tools/train_e2e.py train.epochs=12                    # train an existing run further (resumes)

The steps are e2e.job's (its docstring lists them); each reuses finished work when rerun with the same name.
All outputs go to <exp_root>/<name>/ (exp_root: NAVSIM_EXP_ROOT or <repo>/exp).
"""

from __future__ import annotations

import sys
from pathlib import Path

from demo_cli import run_command
from e2e.agents import agent_section
from e2e.experiment import experiment_root, safe_experiment_name
from e2e.job import defaults, run_job
from navsim_io.config import ConfigError, merge, parse_tool_args, read_yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
EMBEDDED_CONFIG = REPO_ROOT / "configs" / "demo_e2e_cpu.yaml"


def parse_args(argv: list[str] | None) -> dict:
    """`config=` takes an agent YAML (configs/*.yaml: `agent: <name>`, model keys, optional `train:`) or a full
    config.yaml saved by an earlier run (`agent:` a mapping); `key=value` overrides apply on top."""
    argv = list(sys.argv[1:] if argv is None else argv)
    sources = [a.split("=", 1)[1] for a in argv if a.startswith("config=")]
    rest = [a for a in argv if not a.startswith("config=")]
    if len(sources) > 1:
        raise ConfigError(f"give at most one config= (got {sources})")
    source = sources[0] if sources else str(EMBEDDED_CONFIG)
    loaded = read_yaml(source)
    agent_section(loaded, source)  # checks that `agent:` is a name or a saved agent section
    if isinstance(loaded["agent"], dict):  # a saved tool config: the embedded defaults, then the file
        base = merge(defaults(read_yaml(EMBEDDED_CONFIG)), loaded, strict=False, source=source)
    else:
        base = defaults(loaded)
    return parse_tool_args(rest, base, __doc__)


def parse_and_run(argv: list[str] | None) -> int:
    cfg = parse_args(argv)
    if cfg["eval"]["checkpoint"] not in ("best", "last"):
        raise ConfigError(f"eval.checkpoint must be best or last, got {cfg['eval']['checkpoint']!r}")
    # before anything is written: the run directory must be one plain name inside exp_root
    cfg["name"] = safe_experiment_name(cfg["name"], cfg["exp_root"] or experiment_root())
    return run_job(cfg)


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: parse_and_run(argv),
                       on_interrupt="rerun the same command to resume (training continues from checkpoints/last.pt)")


if __name__ == "__main__":
    raise SystemExit(main())
