"""THE main job, top to bottom: data -> features -> train DeMo-E2E++ -> PDM-score it against the baselines ->
comparison table. tools/train_e2e.py parses the command line into the config `defaults` describes and calls
`run_job`.

Steps (each reuses finished work when rerun with the same name):
  1. the dataset: with no data paths, the synthetic NAVSIM-format dataset (generated on first use);
  2. the feature cache of the train split (<exp_root>/training_cache/<dataset id>, reused per builder settings);
  3. training of the agent in `agent:` with the `train:` settings (checkpoints/last.pt every epoch, best.pt by val
     loss; logs/epochs.csv); validation on every `val_every_nth_log`-th log of the train split;
  4. the baselines: constant velocity, standing still, and the ego-status MLP (trained here too, quickly);
  5. the PDM score (metric v1.1 by default) of every agent on the test split, one CSV per agent (NAVSIM columns),
     and a comparison table (comparison.txt / comparison.json);
  6. a report page of the best and worst test tokens of the trained agent (renders/report.png).
All outputs go to <exp_root>/<name>/ (exp_root: NAVSIM_EXP_ROOT or <repo>/exp).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from torch.utils.data import Subset

from e2e.agents import build_agent, resolved_agent_config
from e2e.checkpoints import load_checkpoint, load_model_state
from e2e.data import Dataset, collate, feature_cache_root
from e2e.experiment import Experiment, experiment_root
from e2e.render import render_report, select_best_worst
from e2e.runtime import dist_info, init_runtime, seed_everything
from e2e.training import TRAIN_DEFAULTS, fit, train_config
from navsim_io.agents_basic import build_agent as build_basic_agent
from navsim_io.config import ConfigError, dump_config, merge
from navsim_io.dataset import SPLIT_DEFAULTS, merged_sensor_config, open_split, resolve_paths
from navsim_io.pdm.cache_builder import prepare_cache
from navsim_io.pdm.evaluation import evaluate
from navsim_io.pdm.outputs import drop_stale_results
from navsim_io.pdm.summary import summary_table


def defaults(agent_yaml: dict) -> dict:
    """Tool settings around an agent YAML (`agent: <name>` + model keys); its `train:` section overrides ours."""
    # threads=1: on a 2-core machine that anything else also uses, OpenMP's spin-waiting made 2 intra-op threads
    # ~10x slower per step than 1 (measured: 0.8 CPU-s/step with 1 thread, 5-8 CPU-s/step with 2); set
    # train.threads=0 (torch's default) on a dedicated many-core machine or a GPU.
    train = dict(TRAIN_DEFAULTS, epochs=10, batch_size=8, resume="auto", log_every=5, threads=1)
    try:
        train = merge(train, agent_yaml.get("train") or {}, strict=True, source="train")
    except ConfigError as exc:
        raise ConfigError(f"train: section of the agent config: {exc}") from None
    return {
        "name": "demo_e2e_cpu",  # experiment directory <exp_root>/<name>
        "exp_root": None,
        "data_root": None,  # default OPENSCENE_DATA_ROOT, else the synthetic dataset (generated on first use)
        "maps_root": None,
        "splits_dir": None,
        "train_split": "navtrain",
        "test_split": "navtest",
        "val_every_nth_log": 5,  # validation = every n-th log of the train split; 0 = no validation
        "max_train_scenes": None,
        "feature_cache": None,  # default <exp_root>/training_cache/<dataset id>
        "workers": 2,  # processes for feature caching, metric caching and scoring
        "progress": True,
        "agent": resolved_agent_config(agent_yaml),
        "train": train,
        "baselines": {
            "constant_velocity": True,
            "stand_still": True,  # all-zero poses: the floor a learned planner must clear
            "ego_mlp": {
                "enabled": True,
                "agent": resolved_agent_config({"agent": "ego_mlp", "hidden_layer_dim": 512, "lr": 1e-3}),
                "train": dict(TRAIN_DEFAULTS, epochs=40, batch_size=64, resume="auto", log_every=20, threads=1),
            },
        },
        "eval": {
            "enabled": True,
            "metric": "v1.1",  # v1.1 (PDMS) | v2 (EPDMS)
            "checkpoint": "best",  # best (by train.monitor) | last
            "max_scenes": None,
            "metric_cache": None,  # default <exp_root>/metric_cache/<dataset id>/<split>_<metric>
        },
        "render": {"count": 3},  # best and worst test tokens of the trained agent on the report page; 0 = none
    }


def split_config(cfg: dict, split: str, max_scenes) -> dict:
    """The `navsim_io.dataset` config of one split (our paths and eval settings), so that paths, loaders and
    caches are exactly the evaluator's."""
    return {**SPLIT_DEFAULTS, "split": split, "max_scenes": max_scenes, "workers": cfg["workers"],
            "progress": cfg["progress"], "metric": cfg["eval"]["metric"], "metric_cache": cfg["eval"]["metric_cache"],
            **{k: cfg[k] for k in ("data_root", "maps_root", "exp_root", "splits_dir")}}


def train_agent(cfg: dict, agent_cfg: dict, train_cfg: dict, experiment: Experiment,
                own_dir: bool) -> tuple[torch.nn.Module, dict]:
    """Build the agent, cache its features on the train split, fit it; returns it with its chosen weights loaded.

    `own_dir`: the experiment is this agent's alone (a baseline's sub-folder), so its config.yaml is written here.
    """
    device, info = init_runtime(train_config(train_cfg))  # process group first: rank 0 alone builds the feature cache
    seed_everything(int(train_cfg["seed"]))
    agent = build_agent(agent_cfg["agent"], agent_cfg)
    split_cfg = split_config(cfg, cfg["train_split"], cfg["max_train_scenes"])
    paths = resolve_paths(split_cfg)
    _, loader = open_split(split_cfg, paths, agent.get_sensor_config())
    cache = Path(cfg["feature_cache"] or feature_cache_root(paths))
    t0 = time.perf_counter()
    for turn in ("main", "others"):  # under torchrun: rank 0 builds the cache, then the other ranks read it
        if (turn == "main") == info.is_main:
            dataset = Dataset(loader, agent.get_feature_builders(), agent.get_target_builders(), cache_path=cache,
                              workers=int(cfg["workers"]), progress=bool(cfg["progress"]) and info.is_main)
        if info.enabled:
            torch.distributed.barrier()
    cache_s = time.perf_counter() - t0
    index = {token: i for i, token in enumerate(dataset.tokens)}
    logs = list(loader.get_tokens_list_per_log().items())
    n = int(cfg["val_every_nth_log"])
    val_logs = {log for i, (log, _) in enumerate(logs) if n and len(logs) > 1 and i % n == n - 1}
    train_idx = [index[t] for log, tokens in logs if log not in val_logs for t in tokens]
    val_idx = [index[t] for log, tokens in logs if log in val_logs for t in tokens]
    if info.is_main:
        print(f"[{agent.name()}] {len(train_idx)} train / {len(val_idx)} val scenes ({len(val_logs)} of "
              f"{len(logs)} logs held out), feature cache {cache} ({cache_s:.0f} s)", flush=True)
    config = {"agent": agent_cfg, "train": train_cfg,
              "data": {k: cfg[k] for k in ("data_root", "train_split", "val_every_nth_log", "max_train_scenes")}}
    if own_dir and info.is_main:
        experiment.prepare(config)
    result = fit(agent, Subset(dataset, train_idx), Subset(dataset, val_idx) if val_idx else None, experiment,
                 config, collate_fn=collate)
    chosen = experiment.best_checkpoint if cfg["eval"]["checkpoint"] == "best" and result.best_checkpoint \
        else experiment.last_checkpoint
    state = load_checkpoint(chosen, map_location=device)
    load_model_state(agent, state, chosen)
    agent.eval()  # stays on the training device for the evaluation's inference
    epochs = result.epochs
    return agent, {"checkpoint": str(chosen), "weights": {"epoch": state["epoch"], "step": state["step"]},
                   "train_seconds": round(result.seconds, 1),
                   "feature_cache_seconds": round(cache_s, 1), "steps": result.steps,
                   "final_train_loss": epochs[-1]["train_loss"] if epochs else None,
                   "final_val_loss": epochs[-1].get("val_loss") if epochs else None}


def evaluate_agents(cfg: dict, agents: list, weights: dict, experiment: Experiment) -> dict:
    """PDM-score every agent on the test split through the evaluator; one output folder per agent.

    `weights`: agent name -> {checkpoint, epoch, step} of the learned agents (to keep resumed rows honest)."""
    split_cfg = split_config(cfg, cfg["test_split"], cfg["eval"]["max_scenes"])
    paths = resolve_paths(split_cfg)
    spec, loader = open_split(split_cfg, paths, merged_sensor_config(a.get_sensor_config() for a in agents))
    cache, _ = prepare_cache(split_cfg, paths, spec, loader)
    results = {}
    for agent in agents:
        out_dir = experiment.dir / "eval" / agent.name()
        drop_stale_results(out_dir, {"dataset": cache.dataset, "weights": weights.get(agent.name())})
        results[agent.name()] = evaluate(agent, loader.tokens, loader, cache, out_dir, metric=cfg["eval"]["metric"],
                                         workers=int(cfg["workers"]), config=cfg, progress=bool(cfg["progress"]))
    return {"results": results, "loader": loader}


def run_job(cfg: dict) -> int:
    """The whole job on a resolved config (see the module docstring); 0 when it finished."""
    info = dist_info()
    experiment = Experiment.named(cfg["name"], cfg["exp_root"] or experiment_root())
    if info.is_main:
        print("resolved config:\n" + dump_config(cfg), flush=True)
        experiment.prepare(cfg, metric_version=cfg["eval"]["metric"])
    t0 = time.perf_counter()
    timings: dict = {}
    agent_key = cfg["agent"]["agent"]
    agent, timings[agent_key] = train_agent(cfg, cfg["agent"], cfg["train"], experiment, own_dir=False)
    agents, weights = [agent], {agent.name(): {"checkpoint": timings[agent_key]["checkpoint"],
                                                **timings[agent_key]["weights"]}}
    if cfg["baselines"]["ego_mlp"]["enabled"]:
        mlp_cfg = cfg["baselines"]["ego_mlp"]
        mlp, timings["ego_mlp"] = train_agent(cfg, mlp_cfg["agent"], mlp_cfg["train"],
                                              Experiment(experiment.dir / "baselines" / "ego_mlp"), own_dir=True)
        agents.append(mlp)
        weights[mlp.name()] = {"checkpoint": timings["ego_mlp"]["checkpoint"], **timings["ego_mlp"]["weights"]}
    agents += [build_basic_agent(name) for name in ("constant_velocity", "stand_still") if cfg["baselines"][name]]
    if torch.distributed.is_initialized():  # training is over; rank 0 evaluates alone
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    if not info.is_main or not cfg["eval"]["enabled"]:
        return 0
    t_eval = time.perf_counter()
    evaluated = evaluate_agents(cfg, agents, weights, experiment)
    results = evaluated["results"]
    timings["eval_seconds"] = round(time.perf_counter() - t_eval, 1)
    table = summary_table(results)
    report = None
    if cfg["render"]["count"]:
        t_render = time.perf_counter()
        best, worst = select_best_worst(results[agent.name()].rows, int(cfg["render"]["count"]))
        selection = [("best", r["token"], r) for r in best] + [("worst", r["token"], r) for r in worst]
        if selection:
            report = render_report(agent, evaluated["loader"], selection, experiment.subdir("renders"))
        timings["render_seconds"] = round(time.perf_counter() - t_render, 1)
    timings["total_seconds"] = round(time.perf_counter() - t0, 1)
    summary = {"metric": cfg["eval"]["metric"], "test_split": cfg["test_split"],
               "agents": {name: {"average": r.average, "counts": r.counts, "csv": str(r.csv_path)}
                          for name, r in results.items()},
               "timings": timings, "report": str(report) if report else None}
    (experiment.dir / "comparison.txt").write_text(table + "\n")
    (experiment.dir / "comparison.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    print(table)
    print(f"timings: {json.dumps(timings)}")
    print(f"outputs: {experiment.dir} (comparison.txt, eval/<agent>/pdm_score.csv, checkpoints/, logs/, renders/)")
    return 0
