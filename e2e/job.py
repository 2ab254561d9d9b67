"""THE main job, top to bottom: data -> features -> train DeMo-E2E++ -> PDM-score it against the baselines ->
comparison table. tools/train_e2e.py parses the command line into the config `defaults` describes and calls
`run_job`.

Steps (each reuses finished work when rerun with the same name):
  1. the dataset: with no data paths, the synthetic NAVSIM-format dataset (generated on first use);
  2. the feature cache of the train split (<exp_root>/training_cache/<dataset id>, reused per builder settings);
  3. training of the agent in `agent:` with the `train:` settings (checkpoints/last.pt every epoch, best.pt by
     `train.monitor`; logs/epochs.csv); validation loss on every `val_every_nth_log`-th log of the train split and
     the PDM score of the `val_split` scenes after every epoch (`val_pdms`); a planner over a trajectory
     vocabulary gets its anchors fitted on the training scenes first, and, with PDM-aware scoring, every anchor's
     PDM sub-scores in every training scene;
  4. the baselines: the matched TransFuser (the agent's own encoder configuration, TransFuser's planning head,
     the same `train:` budget), the ego-status MLP, constant velocity and standing still; learned baselines
     train with the agent's `train.seed`;
  5. the PDM score (metric v1.1 by default) of every agent on the validation and the test split, one CSV per agent
     and split (NAVSIM columns), and comparison tables (comparison.txt / comparison.json);
  6. a report page of the best and worst test tokens of the trained agent (renders/report.png).
All outputs go to <exp_root>/<name>/ (exp_root: NAVSIM_EXP_ROOT or <repo>/exp).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from torch.utils.data import Subset

from e2e.agents import agent_section, build_agent, resolved_agent_config
from e2e.anchors import fit_anchors
from e2e.checkpoints import load_checkpoint, load_model_state, save_checkpoint
from e2e.data import Dataset, collate, feature_cache_root
from e2e.experiment import Experiment, experiment_root
from e2e.pdm_targets import ModeScorer, WithAnchorScores, WithSceneIndex, load_or_score, training_trajectories
from e2e.render import render_report, select_best_worst
from e2e.runtime import dist_info, init_runtime, seed_everything
from e2e.training import TRAIN_DEFAULTS, fit, train_config
from e2e.validation_score import ValidationPDMScore
from navsim_io.agents_basic import build_agent as build_basic_agent
from navsim_io.config import ConfigError, dump_config, merge, parse_tool_args, read_yaml
from navsim_io.dataset import SPLIT_DEFAULTS, merged_sensor_config, open_split, resolve_paths
from navsim_io.pdm.cache_builder import prepare_cache
from navsim_io.pdm.evaluation import evaluate
from navsim_io.pdm.outputs import drop_stale_results
from navsim_io.pdm.summary import summary_table


EMBEDDED_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "demo_e2e_cpu.yaml"


def job_config(argv: list[str], doc: str | None = None) -> dict:
    """The resolved config of a command line: `config=` takes an agent YAML (configs/*.yaml: `agent: <name>`,
    model keys, optional `train:`; default the embedded CPU config) or a full config.yaml saved by an earlier run
    (`agent:` a mapping); `key=value` overrides apply on top (`doc` is the tool's --help text)."""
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
    return parse_tool_args(rest, base, doc)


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
        "val_split": "navval",  # PDM-scored after every epoch and at the end; every choice is made on it; null = none
        "test_split": "navtest",
        "val_every_nth_log": 5,  # validation = every n-th log of the train split; 0 = no validation
        "max_train_scenes": None,
        "feature_cache": None,  # default <exp_root>/training_cache/<dataset id>
        "workers": 2,  # processes for feature caching, metric caching and scoring
        "progress": True,
        "agent": resolved_agent_config(agent_yaml),
        "train": train,
        "baselines": {
            # TransFuser with the agent's `encoder:` section (a demo_e2e agent) and its `train:` section: only the
            # planning head differs; `overrides` are TransFuser keys on top (e.g. its loss weights)
            "transfuser": {"enabled": True, "overrides": {}},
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
            "progress": cfg["progress"], "metric": cfg["eval"]["metric"],
            # eval.metric_cache names the test split's cache; every other split uses its default place
            "metric_cache": cfg["eval"]["metric_cache"] if split == cfg["test_split"] else None,
            **{k: cfg[k] for k in ("data_root", "maps_root", "exp_root", "splits_dir")}}


def prepare_training_targets(cfg: dict, agent, dataset, train_idx: list[int], val_idx: list[int], seed: int,
                             cache_dir: Path, info) -> tuple:
    """What `agent.training_request()` asks for: anchors fitted on the training scenes (installed in the agent)
    and, with PDM-aware scoring, the train split's metric cache (built as the evaluator builds it; under torchrun
    rank 0 builds, the others read) with either the anchors' sub-scores in every scene attached to the samples or
    a scorer of the predicted modes installed in the agent. Returns (train set, val set or None)."""
    request = agent.training_request()
    anchors = None
    if request["num_anchors"]:
        anchors = fit_anchors(training_trajectories(dataset, train_idx), request["num_anchors"], seed)
        agent.set_anchors(torch.from_numpy(anchors))
    metric = request["pdm_metric"]
    if metric is None:
        return Subset(dataset, train_idx), Subset(dataset, val_idx) if val_idx else None
    split_cfg = {**split_config(cfg, cfg["train_split"], cfg["max_train_scenes"]), "metric": metric}
    paths = resolve_paths(split_cfg)
    spec, loader = open_split(split_cfg, paths)
    tokens = dataset.tokens
    for turn in ("main", "others"):
        if (turn == "main") == info.is_main:
            t0 = time.perf_counter()
            cache, _ = prepare_cache(split_cfg, paths, spec, loader)
            if request["pdm_targets"] == "anchors":
                scores = load_or_score(cache_dir / "anchor_scores", cache, tokens, anchors, metric,
                                       workers=int(cfg["workers"]), progress=bool(cfg["progress"]) and info.is_main)
                if info.is_main:
                    print(f"[{agent.name()}] {len(anchors)} anchors, PDM {metric} sub-scores of "
                          f"{len(scores.tokens)} scenes ({len(scores.failed)} failed) in "
                          f"{time.perf_counter() - t0:.0f} s", flush=True)
        if info.enabled:
            torch.distributed.barrier()
    if request["pdm_targets"] == "anchors":
        train_set = WithAnchorScores(dataset, train_idx, tokens, scores)
        val_set = WithAnchorScores(dataset, val_idx, tokens, scores) if val_idx else None
        reasons = scores.failed
    else:
        agent.set_mode_scorer(ModeScorer(cache, tokens, metric))
        train_set = WithSceneIndex(dataset, train_idx, tokens, cache)
        val_set = WithSceneIndex(dataset, val_idx, tokens, cache) if val_idx else None
        reasons = cache.build_failures()
    dropped = train_set.dropped + (val_set.dropped if val_set else [])
    if dropped and info.is_main:
        print(f"[{agent.name()}] {len(dropped)} scenes left out of training: no PDM scores "
              f"(e.g. {dropped[0]}: {reasons.get(dropped[0], 'not in the metric cache')})", flush=True)
    return train_set, val_set


def validation_scorer(cfg: dict, agent, cache_dir: Path, info) -> ValidationPDMScore | None:
    """The `val_split` PDM score hook of `fit` (None without a validation split); rank 0 alone scores."""
    if not cfg["val_split"] or not info.is_main:
        return None
    split_cfg = split_config(cfg, cfg["val_split"], None)
    paths = resolve_paths(split_cfg)
    spec, loader = open_split(split_cfg, paths, agent.get_sensor_config())
    dataset = Dataset(loader, agent.get_feature_builders(), agent.get_target_builders(), cache_path=cache_dir,
                      workers=int(cfg["workers"]), progress=bool(cfg["progress"]))
    cache, _ = prepare_cache(split_cfg, paths, spec, loader)
    return ValidationPDMScore(dataset, dataset.tokens, cache, cfg["eval"]["metric"])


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
    if agent.training_request():
        train_set, val_set = prepare_training_targets(cfg, agent, dataset, train_idx, val_idx,
                                                      int(train_cfg["seed"]), cache, info)
    else:
        train_set, val_set = Subset(dataset, train_idx), Subset(dataset, val_idx) if val_idx else None
    config = {"agent": agent_cfg, "train": train_cfg,
              "data": {k: cfg[k] for k in ("data_root", "train_split", "val_split", "val_every_nth_log",
                                           "max_train_scenes")}}
    if own_dir and info.is_main:
        experiment.prepare(config)
    val_scorer = validation_scorer(cfg, agent, cache, info)
    result = fit(agent, train_set, val_set, experiment, config, collate_fn=collate, epoch_metrics=val_scorer)
    chosen = experiment.best_checkpoint if cfg["eval"]["checkpoint"] == "best" and result.best_checkpoint \
        else experiment.last_checkpoint
    state = load_checkpoint(chosen, map_location=device)
    load_model_state(agent, state, chosen)
    refit_epochs = (agent.training_request() or {}).get("pdm_refit_epochs", 0)
    if refit_epochs:
        chosen, state = refit_selection(agent, train_set, chosen, state, refit_epochs, int(train_cfg["seed"]),
                                        experiment, val_scorer, info, device)
    agent.eval()  # stays on the training device for the evaluation's inference
    epochs = result.epochs
    return agent, {"checkpoint": str(chosen), "weights": {"epoch": state["epoch"], "step": state["step"]},
                   "train_seconds": round(result.seconds, 1),
                   "feature_cache_seconds": round(cache_s, 1), "steps": result.steps,
                   "final_train_loss": epochs[-1]["train_loss"] if epochs else None,
                   "final_val_loss": epochs[-1].get("val_loss") if epochs else None}


def refit_selection(agent, train_set, chosen: Path, state: dict, epochs: int, seed: int, experiment: Experiment,
                    val_scorer, info, device) -> tuple[Path, dict]:
    """The second training stage of the chosen weights (planner pdm_refit_epochs, e2e.pdm_head_refit), saved as
    checkpoints/refit.pt with where it came from; a refit.pt of the same weights and settings is loaded instead of
    being redone. Prints the validation PDM score before and after. Returns (refit.pt, its state)."""
    path = experiment.checkpoints_dir / "refit.pt"
    source = {"checkpoint": chosen.name, "epoch": state["epoch"], "step": state["step"], "epochs": epochs,
              "seed": seed}
    if path.is_file():
        saved = load_checkpoint(path, map_location=device)
        if saved.get("pdm_refit", {}).get("source") == source:
            load_model_state(agent, saved, path)
            return path, saved
    t0 = time.perf_counter()
    before = val_scorer(agent, state["epoch"]) if val_scorer else {}
    report = agent.refit_selection(train_set, epochs, seed)
    after = val_scorer(agent, state["epoch"]) if val_scorer else {}
    record = {"source": source, **report, "val_pdms_before": before.get("val_pdms"),
              "val_pdms_after": after.get("val_pdms")}
    if info.is_main:
        val = (f"; validation PDMS {before['val_pdms']:.1f} -> {after['val_pdms']:.1f}" if before and after
               else "")
        print(f"[{agent.name()}] PDM-head refit of {chosen.name}: {epochs} epochs on the final modes of "
              f"{report['scenes']} training scenes in {time.perf_counter() - t0:.0f} s, BCE "
              f"{report['loss_before']:.4f} -> {report['loss_after']:.4f}{val}", flush=True)
        save_checkpoint(path, {**state, "model": agent.state_dict(), "pdm_refit": record})
    return path, {**state, "pdm_refit": record}


def evaluate_agents(cfg: dict, agents: list, weights: dict, experiment: Experiment, split: str,
                    out_name: str) -> dict:
    """PDM-score every agent on `split` through the evaluator; one output folder per agent under <run>/<out_name>.

    `weights`: agent name -> {checkpoint, epoch, step} of the learned agents (to keep resumed rows honest)."""
    split_cfg = split_config(cfg, split, cfg["eval"]["max_scenes"])
    paths = resolve_paths(split_cfg)
    spec, loader = open_split(split_cfg, paths, merged_sensor_config(a.get_sensor_config() for a in agents))
    cache, _ = prepare_cache(split_cfg, paths, spec, loader)
    results = {}
    for agent in agents:
        out_dir = experiment.dir / out_name / agent.name()
        drop_stale_results(out_dir, {"dataset": cache.dataset, "weights": weights.get(agent.name())})
        results[agent.name()] = evaluate(agent, loader.tokens, loader, cache, out_dir, metric=cfg["eval"]["metric"],
                                         workers=int(cfg["workers"]), config=cfg, progress=bool(cfg["progress"]))
    return {"results": results, "loader": loader}


def matched_transfuser_config(cfg: dict) -> dict:
    """TransFuser with the agent's encoder configuration (only the planning head differs) and the agent's
    learning rate, plus `baselines.transfuser.overrides`."""
    agent = cfg["agent"]
    if "encoder" not in agent:
        raise ConfigError(f"baselines.transfuser: agent '{agent['agent']}' has no encoder: section to match; "
                          f"set baselines.transfuser.enabled=false")
    encoder = {k: v for k, v in agent["encoder"].items() if k != "lr"}
    return resolved_agent_config({"agent": "transfuser", **encoder, "lr": agent["lr"],
                                  **cfg["baselines"]["transfuser"]["overrides"]})


def train_baselines(cfg: dict, experiment: Experiment, timings: dict) -> list:
    """The learned baselines (matched TransFuser, ego-MLP), each in <run>/baselines/<name>, seeded as the agent."""
    seed = cfg["train"]["seed"]
    plans = []
    if cfg["baselines"]["transfuser"]["enabled"]:
        plans.append(("transfuser", matched_transfuser_config(cfg), dict(cfg["train"])))
    if cfg["baselines"]["ego_mlp"]["enabled"]:
        mlp = cfg["baselines"]["ego_mlp"]
        plans.append(("ego_mlp", mlp["agent"], {**mlp["train"], "seed": seed}))
    trained = []
    for name, agent_cfg, train_cfg in plans:
        agent, timings[name] = train_agent(cfg, agent_cfg, train_cfg, Experiment(experiment.dir / "baselines" / name),
                                           own_dir=True)
        trained.append(agent)
    return trained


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
    agents = [agent, *train_baselines(cfg, experiment, timings)]
    weights = {a.name(): {"checkpoint": timings[a.name()]["checkpoint"], **timings[a.name()]["weights"]}
               for a in agents}
    agents += [build_basic_agent(name) for name in ("constant_velocity", "stand_still") if cfg["baselines"][name]]
    if torch.distributed.is_initialized():  # training is over; rank 0 evaluates alone
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    if not info.is_main or not cfg["eval"]["enabled"]:
        return 0
    t_eval = time.perf_counter()
    splits = {"test": (cfg["test_split"], "eval")}
    if cfg["val_split"]:
        splits = {"val": (cfg["val_split"], f"eval_{cfg['val_split']}"), **splits}
    evaluated = {role: evaluate_agents(cfg, agents, weights, experiment, split, out_name)
                 for role, (split, out_name) in splits.items()}
    results = evaluated["test"]["results"]
    timings["eval_seconds"] = round(time.perf_counter() - t_eval, 1)
    tables = {role: summary_table(evaluated[role]["results"]) for role in evaluated}
    report = None
    if cfg["render"]["count"]:
        t_render = time.perf_counter()
        best, worst = select_best_worst(results[agent.name()].rows, int(cfg["render"]["count"]))
        selection = [("best", r["token"], r) for r in best] + [("worst", r["token"], r) for r in worst]
        if selection:
            report = render_report(agent, evaluated["test"]["loader"], selection, experiment.subdir("renders"))
        timings["render_seconds"] = round(time.perf_counter() - t_render, 1)
    timings["total_seconds"] = round(time.perf_counter() - t0, 1)
    summary = {"metric": cfg["eval"]["metric"], "test_split": cfg["test_split"], "val_split": cfg["val_split"],
               "seed": cfg["train"]["seed"],
               "agents": {name: {"average": r.average, "counts": r.counts, "csv": str(r.csv_path)}
                          for name, r in results.items()},
               "timings": timings, "report": str(report) if report else None}
    if "val" in evaluated:
        summary["val_agents"] = {name: {"average": r.average, "counts": r.counts, "csv": str(r.csv_path)}
                                 for name, r in evaluated["val"]["results"].items()}
    text = "\n\n".join(f"{role} split {splits[role][0]} (PDM score {cfg['eval']['metric']}):\n{table}"
                         for role, table in tables.items())
    (experiment.dir / "comparison.txt").write_text(text + "\n")
    (experiment.dir / "comparison.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    print(text)
    print(f"timings: {json.dumps(timings)}")
    print(f"outputs: {experiment.dir} (comparison.txt, eval/<agent>/pdm_score.csv, eval_<val split>/, checkpoints/, "
          f"logs/, renders/)")
    return 0
