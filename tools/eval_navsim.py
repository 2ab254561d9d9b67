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

import json
import sys
from pathlib import Path

from navsim_io.agents_basic import AGENT_FACTORIES, build_agent
from navsim_io.config import ConfigError, check_int, dump_config, parse_shard, parse_tool_args, read_yaml, \
    validate_options
from navsim_io.pipeline import (SPLIT_DEFAULTS, drop_stale_results, file_key, merged_sensor_config,  # noqa: F401
                                open_split, prepare_cache, resolve_paths, run_command, split_tokens_not_found)

DEFAULT_AGENT = "constant_velocity"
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


def _scenario_files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(p for p in path.glob("*.json"))
    if path.is_file():
        return [path]
    raise FileNotFoundError(f"scenario path {path} does not exist")


def run_scenarios(path: str, metric: str) -> int:
    """Print one JSON line per scenario; a scenario that fails prints its error and the others still run."""
    from navsim_io.pdm.scenario import load_scenario
    from navsim_io.pdm.scorer import score_proposals

    failures = 0
    for file in _scenario_files(Path(path)):
        try:
            scenario = load_scenario(file, metric)
            scores = score_proposals(scenario.world, scenario.candidate[None], metric=metric,
                                     interval_s=scenario.candidate_interval_s)[0]
            line = {"file": file.name, **scores}
        except Exception as exc:
            failures += 1
            line = {"file": file.name, "error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(line, default=_jsonable), flush=True)
    return 1 if failures else 0


def _jsonable(value):
    """numpy scalars/arrays in the scorer's diagnostics -> JSON numbers/lists."""
    return value.tolist() if hasattr(value, "tolist") else float(value)


def make_agent(name: str | None, checkpoint: str | None, agent_config: str | None = None):
    """A torch-free baseline by name, else a learned agent of e2e: from `agent_config` (an agent YAML or a saved
    config.yaml) with `checkpoint`'s weights, or, with a checkpoint alone, from the config saved in it. `name`
    None: the agent that checkpoint / agent_config holds (constant velocity without either)."""
    if name is None and checkpoint is None and agent_config is None:
        name = DEFAULT_AGENT
    if name in AGENT_FACTORIES and checkpoint is None and agent_config is None:
        return build_agent(name)
    try:
        from e2e.agents import agent_section, build_agent as build_learned_agent
        from e2e.training import CHECKPOINT_FORMAT, agent_from_checkpoint
    except ImportError as exc:
        raise ConfigError(f"agent '{name}' is not a baseline ({', '.join(sorted(AGENT_FACTORIES))}) and the "
                          f"learned agents of e2e cannot be imported: {exc}") from None
    try:
        if agent_config is None and checkpoint is not None:
            try:
                agent = agent_from_checkpoint(checkpoint)
            except ValueError as exc:
                if f"not a {CHECKPOINT_FORMAT} file" not in str(exc):
                    raise
                raise ConfigError(
                    f"{exc}. checkpoint= alone works for tools/train_e2e.py checkpoints, which hold their agent's "
                    f"config; this file holds none (e.g. a NAVSIM Lightning .ckpt or a bare state dict): pass "
                    f"agent=<name> agent_config=configs/<agent>.yaml (or the run's config.yaml) with "
                    f"checkpoint={checkpoint}") from None
            if name is not None and agent.name() != name:
                raise ConfigError(f"checkpoint {checkpoint} holds agent '{agent.name()}', not agent={name}; "
                                  f"leave agent= unset to score the checkpoint's agent")
            return agent
        config = agent_section(read_yaml(agent_config), agent_config) if agent_config else {}
        if name is None:
            name = config.get("agent")
            if not name:
                raise ConfigError(f"agent_config={agent_config} names no agent (no 'agent' key): give agent=")
        if checkpoint is not None:
            config["checkpoint_path"] = str(checkpoint)
        return build_learned_agent(name, config)
    except (KeyError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(str(exc.args[0]) if exc.args else repr(exc)) from None


def agent_names(cfg: dict) -> list[str | None]:
    """The agent= names; [None] when agent= is unset (the checkpoint's / agent config's agent, or the default)."""
    if cfg["agent"] is None:
        return [None] if cfg["checkpoint"] is not None or cfg["agent_config"] is not None else [DEFAULT_AGENT]
    names = cfg["agent"] if isinstance(cfg["agent"], list) else [cfg["agent"]]
    if not names:
        raise ConfigError("option 'agent' is an empty list; give at least one agent name")
    if cfg["checkpoint"] is not None and len(names) != 1:
        raise ConfigError("checkpoint= scores one agent; give a single agent=")
    return [str(n) for n in names]


def out_dir(cfg: dict, paths, agent_name: str, several: bool) -> Path:
    base = Path(cfg["out"]) if cfg["out"] else paths.exp_root / "eval" / f"{cfg['split']}_{cfg['metric']}"
    return base / agent_name if (several or not cfg["out"]) else base


def _resolve_agent_key(cfg: dict, agents: list) -> None:
    """agent= unset: record the agent actually scored (the checkpoint's or agent config's) in the config."""
    if cfg["agent"] is None:
        cfg["agent"] = agents[0].name()
        source = cfg["checkpoint"] or cfg["agent_config"]
        if source:
            print(f"agent={cfg['agent']} (from {source})", flush=True)


def _nothing_valid(results: dict) -> list[str]:
    """One message per result in which tokens were due but none was scored."""
    return [f"{name}: all {result.counts['tokens']} tokens failed, nothing was scored (the averages are NaN); "
            f"the reason of each token is in {result.failures_path}"
            for name, result in results.items() if result.counts["tokens"] and not result.counts["valid"]]


def run_eval(cfg: dict) -> int:
    from navsim_io.pdm.evaluation import OutputLock, evaluate, output_stem, summary_table

    paths = resolve_paths(cfg)
    names = agent_names(cfg)
    agents = [make_agent(n, cfg["checkpoint"], cfg["agent_config"]) for n in names]
    _resolve_agent_key(cfg, agents)
    spec, loader = open_split(cfg, paths, merged_sensor_config(a.get_sensor_config() for a in agents))
    not_found = split_tokens_not_found(spec, loader)
    if not_found:
        print(f"warning: {len(not_found)} of the split's tokens are in no scene of {spec.data_path}; they are not "
              f"scored and are listed in the failures CSV", file=sys.stderr, flush=True)
    shard = tuple(cfg["shard"]) if cfg["shard"] else None
    cache, _ = prepare_cache(cfg, paths, spec, loader)
    results = {}
    for agent in agents:
        target = out_dir(cfg, paths, agent.name(), len(agents) > 1)
        with OutputLock(target, output_stem(shard)):  # held from the stale-result cleanup to the last write
            drop_stale_results(target, {"dataset": cache.dataset, "agent_config": cfg["agent_config"],
                                        "weights": file_key(cfg["checkpoint"]) if cfg["checkpoint"] else None})
            results[agent.name()] = evaluate(agent, loader.tokens, loader, cache, target, metric=cfg["metric"],
                                             workers=int(cfg["workers"]), shard=shard, config=cfg,
                                             retry_failed=bool(cfg["retry_failed"]), progress=bool(cfg["progress"]),
                                             not_found=not_found)
        result = results[agent.name()]
        print(f"{agent.name()}: {result.counts['valid']} scored, {result.counts['failed']} failed, "
              f"{result.resumed} resumed, {result.seconds:.1f} s -> {result.csv_path}", flush=True)
    print(summary_table(results))
    if shard is not None:
        print(f"shard {shard[0]}/{shard[1]} done; after all shards: python tools/eval_navsim.py mode=merge "
              f"out={target.parent if len(agents) > 1 else target}")
    problems = _nothing_valid(results)
    if not_found and not cfg["allow_missing_tokens"]:
        token, reason = next(iter(not_found.items()))
        failures = ", ".join(str(r.failures_path) for r in results.values())
        problems.append(
            f"{len(not_found)} of the split's {len(loader.tokens) + len(not_found)} tokens were not evaluated (e.g. "
            f"{token}: {reason}); the averages cover the {len(loader.tokens)} scenes found and are not the split's "
            f"score. The tokens are listed in {failures}. Fix the data (python tools/check_dataset.py "
            f"split={cfg['split']}) or pass allow_missing_tokens=true to accept a partial split")
    for problem in problems:
        print(f"error: {problem}", file=sys.stderr)
    return 1 if problems else 0


def run_merge(cfg: dict) -> int:
    from navsim_io.pdm.evaluation import merge_shards, summary_table

    if not cfg["out"]:
        raise ConfigError("mode=merge needs out=<dir holding the shard outputs>")
    base = Path(cfg["out"])
    if not base.is_dir():
        raise ConfigError(f"out={base} does not exist (mode=merge reads the shard outputs in it)")
    dirs = [base] if list(base.glob("shard_*_of_*.json")) else sorted(p for p in base.iterdir()
                                                                       if list(p.glob("shard_*_of_*.json")))
    if not dirs:
        raise ConfigError(f"no shard outputs under {base}")
    results = {}
    for directory in dirs:
        result = merge_shards(directory)
        results[directory.name] = result
        print(f"merged {result.counts['shards']} shards -> {result.csv_path}")
    print(summary_table(results))
    problems = _nothing_valid(results)
    for problem in problems:
        print(f"error: {problem}", file=sys.stderr)
    return 1 if problems else 0


def run_cache(cfg: dict) -> int:
    paths = resolve_paths(cfg)
    spec, loader = open_split(cfg, paths)
    _, report = prepare_cache(cfg, paths, spec, loader)
    return 1 if report.failed else 0


def run_submission(cfg: dict) -> int:
    from tqdm import tqdm

    from navsim_io.pdm.submission import SubmissionInfo, write_submission

    paths = resolve_paths(cfg)
    names = agent_names(cfg)
    if len(names) != 1:
        raise ConfigError("mode=submission takes a single agent")
    agent = make_agent(names[0], cfg["checkpoint"], cfg["agent_config"])
    _resolve_agent_key(cfg, [agent])
    if getattr(agent, "requires_scene", False):
        raise ConfigError(f"agent {agent.name()} is privileged (requires_scene): it cannot be submitted")
    _, loader = open_split(cfg, paths, agent.get_sensor_config())
    sub = cfg["submission"]
    authors = sub["authors"] if isinstance(sub["authors"], list) else [sub["authors"]]
    info = SubmissionInfo(sub["team_name"], authors, sub["email"], sub["institution"], sub["country"])
    agent.initialize()
    predictions = {}
    for token in tqdm(loader.tokens, desc=f"{agent.name()} predictions", disable=not cfg["progress"]):
        predictions[token] = agent.compute_trajectory(loader.get_agent_input_from_token(token))
    target = Path(sub["path"] or paths.exp_root / "submission" / f"{agent.name()}_{cfg['split']}.pkl")
    write_submission(target, info, predictions, loader.tokens)
    print(f"submission with {len(predictions)} predictions -> {target}")
    return 0


MODES = {"eval": run_eval, "cache": run_cache, "merge": run_merge, "submission": run_submission}


# The size / count / flag options, checked before any work (a bad value is a usage error naming its key).
CHECKS = {"workers": "positive_int", "max_scenes": "positive_int?", "force_cache": "bool", "progress": "bool",
          "retry_failed": "bool", "allow_missing_tokens": "bool"}


def check_options(cfg: dict) -> None:
    """Validate (and normalise) CHECKS and shard= (i/n or [i, n], 0 <= i < n) in place."""
    validate_options(cfg, CHECKS)
    shard = cfg["shard"]
    if shard is None:
        return
    if isinstance(shard, str):
        try:
            cfg["shard"] = list(parse_shard(shard))
        except ConfigError:
            raise ConfigError(f"option 'shard' must look like i/n or [i, n] with 0 <= i < n, got {shard!r}") from None
        return
    if not isinstance(shard, (list, tuple)) or len(shard) != 2:
        raise ConfigError(f"option 'shard' must look like i/n or [i, n] with 0 <= i < n, got {shard!r}")
    count = check_int(shard[1], "option 'shard' (its count n)", minimum=1)
    index = check_int(shard[0], "option 'shard' (its index i)", minimum=0, maximum=count - 1)
    cfg["shard"] = [index, count]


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
