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

from demo_cli import run_command
from e2e.experiment import experiment_root, safe_experiment_name
from e2e.job import job_config, run_job
from navsim_io.config import ConfigError

def parse_args(argv: list[str] | None) -> dict:
    """The main job's resolved config from the command line (e2e.job.job_config)."""
    return job_config(list(sys.argv[1:] if argv is None else argv), __doc__)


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
