"""Summarise an agent's model: parameters per top-level module, every stage's tensor shapes in one forward pass at the
configured resolution, and CPU latency at batch 1 (for DeMo-E2E++ also the planner's parameter share and its
latency next to the TransFuser encoder's).

    python tools/model_summary.py                                   # configs/transfuser.yaml (paper setting)
    python tools/model_summary.py config=configs/demo_e2e.yaml runs=1
    python tools/model_summary.py config=configs/ltf.yaml threads=2 runs=5 camera_width=512
    python tools/model_summary.py config=configs/demo_e2e_cpu.yaml encoder.camera_width=512

`config=<agent yaml>` picks the agent; every other key=value is a tool option (threads, runs, batch) or overrides a
model key of the resolved agent config. The last line is `total parameters: <N>`.
"""

from __future__ import annotations

import sys
from pathlib import Path

from demo_cli import run_command
from e2e.summary import format_summary, resolved_agent_config, summarize
from navsim_io.config import ConfigError, parse_tool_args, read_yaml

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "transfuser.yaml"
TOOL_DEFAULTS = {"threads": 1, "runs": 3, "batch": 1}


def agent_and_tool_options(argv: list[str]) -> tuple[dict, dict]:
    """(resolved agent config with overrides, tool options incl. the config path) from the command line."""
    paths = [a.split("=", 1)[1] for a in argv if a.startswith("config=")]
    path = paths[-1] if paths else str(DEFAULT_CONFIG)
    agent_config = resolved_agent_config(read_yaml(path))
    clash = sorted(set(agent_config) & set(TOOL_DEFAULTS))
    if clash:
        raise ConfigError(f"{path}: keys {clash} clash with this tool's options")
    merged = parse_tool_args([a for a in argv if not a.startswith("config=")], {**TOOL_DEFAULTS, **agent_config},
                             __doc__)
    return ({k: v for k, v in merged.items() if k not in TOOL_DEFAULTS},
            {**{k: merged[k] for k in TOOL_DEFAULTS}, "config": path})


def summary_lines(argv: list[str]) -> int:
    config, options = agent_and_tool_options(argv)
    summary = summarize(config, runs=int(options["runs"]), threads=int(options["threads"]),
                        batch=int(options["batch"]))
    print("\n".join(format_summary(summary, options["config"])))
    return 0


def main(argv=None) -> int:
    return run_command(lambda: summary_lines(list(sys.argv[1:] if argv is None else argv)))


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
