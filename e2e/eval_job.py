"""The evaluation command's modes (tools/eval_navsim.py parses the command line and calls one of them): score
agents over a split (`run_eval`), merge shard outputs (`run_merge`), build the metric cache (`run_cache`), write a
submission (`run_submission`), or score hand-made scenario files (`run_scenarios`). Each returns the command's exit
status. torch is imported only when a learned agent is built (`e2e.agent_factory`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from e2e.agent_factory import agent_names, make_agent
from navsim_io.config import ConfigError, check_int, parse_shard, validate_options
from navsim_io.dataset import merged_sensor_config, open_split, resolve_paths, split_tokens_not_found
from navsim_io.pdm.cache_builder import prepare_cache
from navsim_io.pdm.outputs import drop_stale_results, file_key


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
    from navsim_io.pdm.evaluation import evaluate
    from navsim_io.pdm.outputs import OutputLock, output_stem
    from navsim_io.pdm.summary import summary_table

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
    from navsim_io.pdm.shards import merge_shards
    from navsim_io.pdm.summary import summary_table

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
