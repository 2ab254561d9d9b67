"""Score agents with the PDM score (NAVSIM v1.1 PDMS, or v2 one-stage EPDMS with metric=v2).

  python tools/eval_navsim.py                                   # constant velocity on the synthetic navtest
  python tools/eval_navsim.py agent=[constant_velocity,human,pdm_closed] workers=2   # NAVSIM Table-1 style
  python tools/eval_navsim.py agent=human split=navtest metric=v2 out=exp/human_v2
  python tools/eval_navsim.py agent=human --shard 0/4 out=exp/h   (x4, any machines)  then  mode=merge out=exp/h
  python tools/eval_navsim.py mode=cache split=navtest          # only build the metric cache (reuses entries)
  python tools/eval_navsim.py mode=submission agent=transfuser checkpoint=ckpt.pt submission.team_name=...
  python tools/eval_navsim.py scenario=tests/data/scenarios [metric=v2]   # one JSON line per scenario file

The metric cache (one safe .npz per token, `<exp_root>/metric_cache/<dataset id>/<split>_<metric>`) is built on
first use; entries that exist with the current version are reused, entries built from another dataset are refused.
Each run writes to its out= dir: pdm_score.csv (NAVSIM's columns and an `average` row that skips failed tokens),
pdm_score.failures.csv (token, reason), pdm_score.json (metric version, git commit, package versions, resolved
config, counts) and a working *.rows.csv that makes a rerun of the same command resume. Learned agents
(agent=<e2e name>) are built by e2e.agents: from checkpoint= alone (a tools/train_e2e.py checkpoint holds its
config; agent= may then be left out, and a conflicting agent= is an error), or from agent_config= (configs/<agent>.yaml
or a run's config.yaml) with checkpoint= weights (a NAVSIM Lightning .ckpt holds only weights: it needs
agent_config=); submissions refuse privileged agents. With no data paths given, the synthetic dataset is used
(generated on first use).

The run exits non-zero when nothing valid came out (every token failed: see the failures CSV), when split tokens
are in no log (they are listed in the failures CSV; allow_missing_tokens=true accepts a partial split), and when
another run holds the out= directory's lock. A metric cache entry whose log or map file changed since its build
is rebuilt, and rows scored before the change are rescored.
"""

from __future__ import annotations

from demo_cli import run_command
from e2e.agent_factory import DEFAULT_AGENT
from e2e.eval_job import MODES, check_options, run_scenarios
from navsim_io.config import ConfigError, dump_config, parse_tool_args
from navsim_io.dataset import SPLIT_DEFAULTS

DEFAULTS = {
    "mode": "eval",  # eval | cache | merge | submission
    # a name or a list of names: constant_velocity | human | pdm_closed | registered; unset (null): the agent of
    # checkpoint= / agent_config= if given, else constant_velocity
    "agent": None,
    "checkpoint": None,  # learned agent checkpoint (tools/train_e2e.py's hold their config: agent_config optional)
    "agent_config": None,  # YAML of a learned agent (configs/<agent>.yaml, or a run's saved config.yaml)
    **SPLIT_DEFAULTS,  # split, metric (v1.1 | v2), workers, paths, metric_cache (default
    # <exp_root>/metric_cache/<dataset id>/<split>_<metric>), force_cache, max_scenes, progress
    "shard": None,
    "out": None,  # experiment dir; default <exp_root>/eval/<split>_<metric>/<agent>
    "scenario": None,  # a scenario JSON file or a directory of them: print one JSON line per scenario
    "retry_failed": False,  # on resume, redo tokens that failed before
    "allow_missing_tokens": False,  # exit 0 although split tokens are in no log (they are still reported)
    "submission": {"path": None, "team_name": "", "authors": [], "email": "", "institution": "", "country": ""},
}


def run(argv: list[str] | None) -> int:
    cfg = parse_tool_args(argv, DEFAULTS, __doc__)
    check_options(cfg)
    if cfg["agent"] is None and cfg["checkpoint"] is None and cfg["agent_config"] is None:
        cfg["agent"] = DEFAULT_AGENT  # else the checkpoint's / agent config's agent, resolved when it is built
    if cfg["metric"] not in ("v1.1", "v2"):
        raise ConfigError(f"metric must be v1.1 or v2, got {cfg['metric']!r}")
    if cfg["scenario"] is not None:
        return run_scenarios(cfg["scenario"], cfg["metric"])
    if cfg["mode"] not in MODES:
        raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {cfg['mode']!r}")
    print("resolved config:\n" + dump_config(cfg), flush=True)
    return MODES[cfg["mode"]](cfg)


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda: run(argv))


if __name__ == "__main__":
    raise SystemExit(main())
