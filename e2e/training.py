"""The training loop for any `AbstractAgent`: seeded, resumable bit-for-bit, AMP and DDP when there is a GPU.

NAVSIM trains through Lightning with no resume flag and checkpoints in a hidden `lightning_logs/` folder.
Here one plain loop does it: `fit(agent, train_set, val_set, experiment, config)` writes
`checkpoints/last.pt` atomically after every epoch (plain state dicts, loadable with `weights_only=True`), logs
per-step and per-epoch losses under `logs/` (JSONL/CSV, and TensorBoard event files in `logs/tensorboard/`),
redraws `curves.png` in the run directory, and `train.resume=true` continues an interrupted run so that its loss
curve and final weights equal those of an uninterrupted run. An `epoch_metrics` hook adds values computed on the
model after each epoch's validation (e.g. the PDM score of a validation split), which `train.monitor` may name.

Why resume is exact: every epoch re-seeds torch / numpy / random (and the data order and loader workers) from
`(seed, epoch, rank)`, so an epoch's randomness never depends on what ran before it; the checkpoint then only needs
model, optimizer, LR scheduler and grad-scaler state, and this also holds for every DDP rank (whose RNG states would
otherwise all have to be gathered).

Multi-GPU: run the same command under `torchrun --nproc_per_node N`; the process group comes from torchrun's
environment variables (nccl on CUDA, gloo on CPU), data is split with `DistributedSampler`, only rank 0 logs and
writes. `train.batch_size` is per process: the global batch is batch_size x world_size x accumulate_grad_batches,
printed at start (NAVSIM's effective batch silently grows with the GPU count).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import operator
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from torch.utils.tensorboard import SummaryWriter

from e2e.agents import AGENT_REGISTRY, resolved_agent_config
from e2e.checkpoints import (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, load_checkpoint, load_model_state, load_weights,
                             save_checkpoint)
from e2e.curves import write_curves
from e2e.experiment import Experiment, run_metadata, write_text_atomic
from e2e.runtime import (DistInfo, ShardSampler, amp_dtype, amp_name, derived_seed, init_runtime, seed_everything,
                         to_device, worker_init)
from e2e.weight_average import WeightAverage
from navsim_io.config import ConfigError, merge

# Every key the `train:` section accepts (unknown keys are errors, via navsim_io.config.merge).
TRAIN_DEFAULTS: dict[str, Any] = {
    "epochs": 10,
    "batch_size": 16,  # per process
    "num_workers": 0,
    "seed": 0,
    "deterministic": True,  # torch.use_deterministic_algorithms (warn-only) + cuDNN deterministic
    "device": "auto",  # auto | cpu | cuda | cuda:N
    "amp": "auto",  # auto | off | bf16 | fp16; CUDA only (always off on CPU)
    "compile": False,  # torch.compile the agent's forward
    "grad_clip": 0.0,  # max global grad norm; 0 = off (NAVSIM default)
    "accumulate_grad_batches": 1,
    "lr_schedule": "none",  # none | cosine (per optimizer step, after a linear warm-up)
    "warmup_epochs": 0.0,
    "min_lr_ratio": 0.0,  # cosine floor as a fraction of the base LR
    "drop_last": True,  # drop the last incomplete training batch (BatchNorm needs > 1 sample)
    "limit_train_batches": 0,  # 0 = all; else batches per epoch (quick runs)
    "limit_val_batches": 0,
    "log_every": 10,  # optimizer steps between lines in logs/steps.jsonl
    "resume": False,  # false | true (must find checkpoints/last.pt) | auto (resume if present)
    "init_checkpoint": None,  # local weights to start from (ours, a Lightning .ckpt, or a raw state dict)
    "init_checkpoint_strict": True,  # missing/unexpected keys are an error (else listed and skipped)
    "checkpoint_every": 0,  # also keep checkpoints/epoch_NNN.pt every N epochs; 0 = last.pt + best.pt only
    "monitor": "val_loss",  # logged epoch value that picks best.pt, e.g. val/final_reg or an epoch_metrics value
    "monitor_mode": "min",  # min | max: whether a lower (losses) or higher (scores such as val_pdms) monitor is better
    "threads": 0,  # torch.set_num_threads; 0 = leave torch's default
    # 0 = off; else validation, best.pt and the checkpoints' `model` use the exponential moving average of the
    # weights with this decay per optimizer step (e2e.weight_average); `train_model` keeps the trained weights
    "ema_decay": 0.0,
    "ddp_find_unused_parameters": False,
}

# Keys that may change between an interrupted run and its resumption without changing what is computed
# (or, for epochs, by extending it).
RESUME_MUTABLE_KEYS = ("epochs", "resume", "num_workers", "log_every", "threads", "checkpoint_every",
                       "init_checkpoint", "init_checkpoint_strict", "limit_val_batches", "device")


def train_config(section: Mapping | None) -> dict[str, Any]:
    """The `train:` section completed with defaults; an unknown key raises ConfigError naming it."""
    cfg = merge({"train": TRAIN_DEFAULTS}, {"train": dict(section or {})}, strict=True, source="config")["train"]
    if cfg["resume"] not in (True, False, "auto"):
        raise ConfigError(f"train.resume must be true, false or auto, got {cfg['resume']!r}")
    if cfg["lr_schedule"] not in ("none", "cosine"):
        raise ConfigError(f"train.lr_schedule must be none or cosine, got {cfg['lr_schedule']!r}")
    if cfg["amp"] not in ("auto", "off", "bf16", "fp16", False):
        raise ConfigError(f"train.amp must be auto, off, bf16 or fp16, got {cfg['amp']!r}")
    if cfg["monitor_mode"] not in ("min", "max"):
        raise ConfigError(f"train.monitor_mode must be min or max, got {cfg['monitor_mode']!r}")
    for key in ("epochs", "batch_size", "accumulate_grad_batches", "log_every"):
        if not isinstance(cfg[key], int) or cfg[key] < 1:
            raise ConfigError(f"train.{key} must be a positive integer, got {cfg[key]!r}")
    return cfg


def config_differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested configs."""
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out: list[str] = []
        for key in sorted(set(old) | set(new), key=str):
            out += config_differences(old.get(key, "<absent>"), new.get(key, "<absent>"), f"{prefix}{key}.")
        return out
    return [] if old == new else [prefix.rstrip(".")]


def _defaults_filled(config: Mapping[str, Any], section: str) -> dict[str, Any]:
    """`config` with its training section completed by TRAIN_DEFAULTS and its registered agent's section
    re-resolved by that agent, so that on resume a key absent from a run's saved config (one added to the loop or
    to the model since the run started) compares as its default."""
    filled = {**config, section: {**TRAIN_DEFAULTS, **(config.get(section) or {})}}
    agent = config.get("agent")
    if isinstance(agent, Mapping) and agent.get("agent") in AGENT_REGISTRY:
        filled["agent"] = resolved_agent_config(dict(agent))
    return filled


# ---------------------------------------------------------------------------------------------------- the loop


@dataclass
class TrainResult:
    epochs: list[dict[str, Any]]
    last_checkpoint: Path
    best_checkpoint: Path | None
    steps: int
    seconds: float
    resumed_from_epoch: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _compute_loss(agent: nn.Module, features, targets, predictions) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The total loss and its named terms (for the logs): `compute_loss_terms` where the agent has it (a dict with
    'loss'), else NAVSIM's `compute_loss`, which may return the scalar or such a dict."""
    terms = getattr(agent, "compute_loss_terms", None)
    return _loss_terms((terms or agent.compute_loss)(features, targets, predictions))


def _loss_terms(output: Any) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    if isinstance(output, torch.Tensor):
        return output, {}
    if isinstance(output, Mapping) and isinstance(output.get("loss"), torch.Tensor):
        return output["loss"], {k: v.detach() for k, v in output.items() if k != "loss" and torch.is_tensor(v)}
    raise TypeError(f"compute_loss must return a scalar tensor or a dict with 'loss', got {type(output).__name__}")


def _optimizer_and_scheduler(agent: nn.Module, cfg: Mapping, steps_per_epoch: int):
    """The agent's own optimizer (NAVSIM's get_optimizers contract), plus its scheduler or the config's schedule.

    Returns (optimizer, scheduler or None, interval 'step'|'epoch').
    """
    spec = agent.get_optimizers()
    scheduler, interval = None, "epoch"
    if isinstance(spec, torch.optim.Optimizer):
        optimizer = spec
    elif isinstance(spec, Mapping) and isinstance(spec.get("optimizer"), torch.optim.Optimizer):
        optimizer = spec["optimizer"]
        scheduler = spec.get("lr_scheduler")
        if isinstance(scheduler, Mapping):  # Lightning style {"scheduler": s, "interval": "step"|"epoch"}
            interval = scheduler.get("interval", "epoch")
            scheduler = scheduler["scheduler"]
    else:
        raise TypeError(f"{type(agent).__name__}.get_optimizers() must return an Optimizer or "
                        f"{{'optimizer': ..., 'lr_scheduler': ...}}, got {type(spec).__name__}")
    if cfg["lr_schedule"] == "cosine":
        if scheduler is not None:
            raise ConfigError(f"{type(agent).__name__} brings its own lr_scheduler; set train.lr_schedule=none")
        total = max(1, steps_per_epoch * cfg["epochs"])
        warmup = int(round(cfg["warmup_epochs"] * steps_per_epoch))
        floor = float(cfg["min_lr_ratio"])

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / warmup
            progress = min(1.0, (step - warmup) / max(1, total - warmup))
            return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

        scheduler, interval = torch.optim.lr_scheduler.LambdaLR(optimizer, factor), "step"
    return optimizer, scheduler, interval


def _all_reduce_sums(values: dict[str, float], info: DistInfo, device: torch.device) -> dict[str, float]:
    """Sum named floats over ranks (identity for one process); a key absent on a rank (no batch there) counts 0."""
    if not info.enabled:
        return values
    gathered: list[list[str]] = [[] for _ in range(info.world_size)]
    dist.all_gather_object(gathered, sorted(values))
    keys = sorted(set().union(*gathered))
    tensor = torch.tensor([values.get(k, 0.0) for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(tensor)
    return dict(zip(keys, tensor.tolist()))


class _Logs:
    """logs/steps.jsonl (append), logs/epochs.jsonl + epochs.csv and curves.png (rewritten), and TensorBoard event
    files in logs/tensorboard/ (tags `step/<key>` and `epoch/<key>` at the optimizer step), rank 0 only."""

    def __init__(self, experiment: Experiment, enabled: bool):
        self.enabled = enabled
        self.steps_path = experiment.logs_dir / "steps.jsonl"
        self.epochs_path = experiment.logs_dir / "epochs.jsonl"
        self.csv_path = experiment.logs_dir / "epochs.csv"
        self.tensorboard_dir = experiment.logs_dir / "tensorboard"
        self.curves_path = experiment.dir / "curves.png"
        self.title = experiment.dir.name
        self.epochs: list[dict[str, Any]] = []
        self.writer: SummaryWriter | None = None

    def restart_at(self, first_epoch: int, step: int) -> None:
        """Keep only records of epochs before `first_epoch`, which ended at optimizer step `step` (a crash may have
        logged part of a later epoch)."""
        if not self.enabled:
            return
        self.epochs = [r for r in _read_jsonl(self.epochs_path) if r["epoch"] < first_epoch]
        kept = [r for r in _read_jsonl(self.steps_path) if r["epoch"] < first_epoch]
        write_text_atomic(self.steps_path, "".join(json.dumps(r) + "\n" for r in kept))
        self._write_epochs()
        # Event files are append-only: a new one whose purge_step makes TensorBoard drop every earlier event
        # logged after `step`, so a resumed run shows each step once.
        self.writer = SummaryWriter(str(self.tensorboard_dir), purge_step=step + 1)

    def step(self, record: dict[str, Any]) -> None:
        if self.enabled:
            with open(self.steps_path, "a") as handle:
                handle.write(json.dumps(record) + "\n")
            self._scalars("step", record)

    def epoch(self, record: dict[str, Any]) -> None:
        if self.enabled:
            self.epochs.append(record)
            self._write_epochs()
            self._scalars("epoch", record)
            self.writer.flush()  # on disk before the epoch's checkpoint, so a resume never lacks a finished epoch

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def _scalars(self, kind: str, record: Mapping[str, Any]) -> None:
        for key, value in record.items():
            if key not in ("epoch", "step") and isinstance(value, (int, float)):
                self.writer.add_scalar(f"{kind}/{key}", value, global_step=record["step"])

    def _write_epochs(self) -> None:
        write_text_atomic(self.epochs_path, "".join(json.dumps(r) + "\n" for r in self.epochs))
        columns: list[str] = []
        for record in self.epochs:
            columns += [k for k in record if k not in columns]
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=columns, restval="", lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.epochs)
        write_text_atomic(self.csv_path, text.getvalue())
        if self.epochs:
            write_curves(self.epochs, self.curves_path, title=self.title)
        else:
            self.curves_path.unlink(missing_ok=True)


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _print(info: DistInfo, *args: Any) -> None:
    if info.is_main:
        print(*args, flush=True)


def fit(
    agent: nn.Module,
    train_set: Dataset,
    val_set: Dataset | None,
    experiment: Experiment,
    config: Mapping[str, Any],
    section: str = "train",
    collate_fn: Callable | None = None,
    metric_version: str | None = None,
    agent_config: Mapping[str, Any] | None = None,
    epoch_metrics: Callable[[nn.Module, int], Mapping[str, float]] | None = None,
) -> TrainResult:
    """Train `agent` on `train_set` (items `(features, targets)`), validating on `val_set` every epoch.

    `config` is the full resolved config (saved in every checkpoint); its `section` holds the training keys
    (TRAIN_DEFAULTS). `agent_config` (default: `config["agent"]` when that is a mapping) is the registry config the
    agent was built from, saved so that `agent_from_checkpoint` can rebuild it. `epoch_metrics(agent, epoch)`, if
    given, runs on rank 0 after each epoch's validation and its values join that epoch's record (logs, curves,
    `train.monitor`). Checkpoints and logs go to `experiment`. Call under torchrun for DDP.
    """
    if agent_config is None and isinstance(config.get("agent"), Mapping):
        agent_config = config["agent"]
    cfg = train_config(config.get(section))
    device, info = init_runtime(cfg)
    dtype = amp_dtype(cfg["amp"], device)
    if device.type == "cpu" and cfg["amp"] not in ("auto", "off", False):
        _print(info, f"[train] amp={cfg['amp']} ignored on CPU (full precision)")

    if info.is_main:
        for path in (experiment.checkpoints_dir, experiment.logs_dir):
            path.mkdir(parents=True, exist_ok=True)
    agent.to(device)

    # Data: the order of epoch e depends only on (seed, e) -- DistributedSampler seeds its permutation with
    # seed + epoch -- and loader workers get seeds from a generator re-seeded per (seed, e, rank).
    train_sampler = DistributedSampler(train_set, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                       seed=cfg["seed"], drop_last=False)
    loader_generator = torch.Generator()
    common = dict(num_workers=cfg["num_workers"], collate_fn=collate_fn, pin_memory=device.type == "cuda",
                  worker_init_fn=worker_init, generator=loader_generator)
    train_loader = DataLoader(train_set, batch_size=cfg["batch_size"], sampler=train_sampler,
                              drop_last=cfg["drop_last"], **common)
    val_loader = None
    if val_set is not None and len(val_set) > 0:
        val_loader = DataLoader(val_set, batch_size=cfg["batch_size"], sampler=ShardSampler(len(val_set), info),
                                **common)
    batches_per_epoch = len(train_loader)
    if cfg["limit_train_batches"]:
        batches_per_epoch = min(batches_per_epoch, int(cfg["limit_train_batches"]))
    if batches_per_epoch == 0:
        raise ValueError(f"training set of {len(train_set)} samples gives no batch of {cfg['batch_size']} "
                         f"per process x {info.world_size} (drop_last={cfg['drop_last']})")
    accumulate = cfg["accumulate_grad_batches"]
    steps_per_epoch = math.ceil(batches_per_epoch / accumulate)

    optimizer, scheduler, interval = _optimizer_and_scheduler(agent, cfg, steps_per_epoch)
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)

    # Resume from our own last checkpoint, or start from init_checkpoint weights.
    better = operator.gt if cfg["monitor_mode"] == "max" else operator.lt
    worst = -math.inf if cfg["monitor_mode"] == "max" else math.inf
    start_epoch, step, best_val, resumed = 0, 0, worst, None
    average: WeightAverage | None = None
    last_path = experiment.last_checkpoint
    if cfg["resume"] is True and not last_path.is_file():
        raise FileNotFoundError(f"train.resume=true but there is no checkpoint at {last_path}")
    if cfg["resume"] in (True, "auto") and last_path.is_file():
        state = load_checkpoint(last_path, map_location=device)
        saved, current = (_defaults_filled(c, section) for c in (state["metadata"]["config"], config))
        changed = [k for k in config_differences(saved, current)
                   if not (k.startswith(f"{section}.") and k.split(".", 1)[1] in RESUME_MUTABLE_KEYS)]
        if changed:
            raise ConfigError(f"{last_path}: cannot resume, the config differs from the checkpoint's in {changed} "
                              f"(use another experiment name, or train.resume=false with a fresh directory)")
        load_model_state(agent, state, last_path, key="train_model" if cfg["ema_decay"] else "model")
        if cfg["ema_decay"]:
            average = WeightAverage(agent, cfg["ema_decay"], updates=state["ema_updates"], state=state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if scheduler is not None and state.get("scheduler") is not None:
            scheduler.load_state_dict(state["scheduler"])
        scaler.load_state_dict(state["scaler"])
        start_epoch, step = state["epoch"] + 1, state["step"]
        best_val = state["best_value"] if state["best_value"] is not None else worst
        resumed = start_epoch
        _print(info, f"[train] resumed from {last_path} (epoch {state['epoch']} done, step {step})")
    elif cfg["resume"] is False and last_path.is_file():
        raise FileExistsError(f"{last_path} exists: pass train.resume=true to continue that run, or use another "
                              f"experiment directory")
    elif cfg["init_checkpoint"]:
        missing, unexpected = load_weights(agent, cfg["init_checkpoint"], strict=cfg["init_checkpoint_strict"])
        _print(info, f"[train] loaded {cfg['init_checkpoint']} ({len(missing)} missing, {len(unexpected)} "
                     f"unexpected keys{': ' + str((missing + unexpected)[:6]) if missing or unexpected else ''})")

    if cfg["ema_decay"] and average is None:
        average = WeightAverage(agent, cfg["ema_decay"])

    model: nn.Module = agent
    ddp: nn.parallel.DistributedDataParallel | None = None
    if info.enabled:
        model = ddp = nn.parallel.DistributedDataParallel(
            agent, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=cfg["ddp_find_unused_parameters"])
    if cfg["compile"]:
        model = torch.compile(model)

    metadata = run_metadata(metric_version=metric_version, config=dict(config), world_size=info.world_size,
                            device=str(device), amp=amp_name(dtype))
    _print(info, f"[train] {type(agent).__name__} on {device} x{info.world_size}, amp={metadata['amp']}, "
                 f"global batch {cfg['batch_size'] * info.world_size * accumulate}, "
                 f"{batches_per_epoch} batches/epoch, epochs {start_epoch}..{cfg['epochs'] - 1}")

    logs = _Logs(experiment, info.is_main)
    logs.restart_at(start_epoch, step)

    t_start = time.perf_counter()
    autocast = lambda: torch.autocast(device_type=device.type, dtype=dtype or torch.float32,  # noqa: E731
                                      enabled=dtype is not None)
    try:
        for epoch in range(start_epoch, cfg["epochs"]):
            t_epoch = time.perf_counter()
            seed_everything(derived_seed(cfg["seed"], epoch, info.rank))
            loader_generator.manual_seed(derived_seed(cfg["seed"], epoch, info.rank, 1))
            train_sampler.set_epoch(epoch)

            agent.train()
            sums: dict[str, float] = {"loss": 0.0, "count": 0.0}
            window: list[float] = []
            t_window, c_window = time.perf_counter(), time.process_time()
            optimizer.zero_grad(set_to_none=True)
            for index, (features, targets) in enumerate(train_loader):
                if index >= batches_per_epoch:
                    break
                features, targets = to_device(features, device), to_device(targets, device)
                sync = (index + 1) % accumulate == 0 or index + 1 == batches_per_epoch
                with ddp.no_sync() if ddp is not None and not sync else contextlib.nullcontext():
                    with autocast():
                        predictions = model(features)
                        loss, parts = _compute_loss(agent, features, targets, predictions)
                    if not torch.isfinite(loss.detach()):
                        raise FloatingPointError(f"non-finite training loss {loss.item()} at epoch {epoch}, "
                                                 f"batch {index}, step {step} ({experiment.dir})")
                    scaler.scale(loss / accumulate).backward()
                batch = _batch_size(targets)
                value = float(loss.detach())
                sums["loss"] += value * batch
                sums["count"] += batch
                for name, part in parts.items():
                    sums[name] = sums.get(name, 0.0) + float(part.float().mean()) * batch
                window.append(value)
                if not sync:
                    continue
                if cfg["grad_clip"] and cfg["grad_clip"] > 0:
                    scaler.unscale_(optimizer)
                    torch.nn.utils.clip_grad_norm_(agent.parameters(), float(cfg["grad_clip"]))
                scaler.step(optimizer)
                scaler.update()
                optimizer.zero_grad(set_to_none=True)
                step += 1
                if average is not None:
                    average.update(agent)
                if scheduler is not None and interval == "step":
                    scheduler.step()
                if step % cfg["log_every"] == 0:
                    steps_done = max(1, len(window) / accumulate)
                    line = {"epoch": epoch, "step": step, "loss": float(np.mean(window)),
                            "lr": optimizer.param_groups[0]["lr"],
                            "sec_per_step": (time.perf_counter() - t_window) / steps_done,
                            # CPU seconds of this process per step: on a shared machine, wall time / this shows
                            # how much of the CPU the run actually got
                            "cpu_sec_per_step": (time.process_time() - c_window) / steps_done}
                    logs.step(line)
                    _print(info, f"[train] epoch {epoch} step {step}/{steps_per_epoch * cfg['epochs']} "
                                 f"loss {line['loss']:.4f} lr {line['lr']:.3g} {line['sec_per_step']:.2f} s/step "
                                 f"({line['cpu_sec_per_step']:.2f} CPU-s/step)")
                    window, t_window, c_window = [], time.perf_counter(), time.process_time()
            if scheduler is not None and interval == "epoch":
                scheduler.step()

            totals = _all_reduce_sums(sums, info, device)
            record: dict[str, Any] = {"epoch": epoch, "step": step,
                                      "train_loss": totals["loss"] / max(1.0, totals["count"])}
            record.update({f"train/{k}": v / max(1.0, totals["count"]) for k, v in totals.items()
                           if k not in ("loss", "count")})
            with average.applied(agent) if average is not None else contextlib.nullcontext():
                if val_loader is not None:
                    val = evaluate_loss(agent, model, val_loader, device, autocast, cfg["limit_val_batches"], info)
                    record["val_loss"] = val.pop("loss")
                    record.update({f"val/{k}": v for k, v in val.items()})
                if epoch_metrics is not None:
                    record.update(_epoch_metrics(epoch_metrics, agent, epoch, record, info))
            record["lr"] = optimizer.param_groups[0]["lr"]
            record["epoch_seconds"] = time.perf_counter() - t_epoch
            logs.epoch(record)
            _print(info, "[train] " + "  ".join(f"{k}={v:.5g}" if isinstance(v, float) else f"{k}={v}"
                                                for k, v in record.items()))

            value = record.get(cfg["monitor"])
            if value is None and (val_loader is not None or not cfg["monitor"].startswith("val")):
                raise ConfigError(f"train.monitor={cfg['monitor']!r} is not a logged epoch value; choose one of "
                                  f"{sorted(k for k in record if k not in ('epoch', 'step', 'lr', 'epoch_seconds'))}")
            improved = value is not None and better(value, best_val)
            if improved:
                best_val = value
            if info.is_main:
                state = {
                    "format": CHECKPOINT_FORMAT,
                    "format_version": CHECKPOINT_VERSION,
                    "agent": agent.name() if hasattr(agent, "name") else type(agent).__name__,
                    "agent_config": dict(agent_config) if agent_config is not None else None,
                    "model": average.state if average is not None else agent.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict() if scheduler is not None else None,
                    "scaler": scaler.state_dict(),
                    "epoch": epoch,
                    "step": step,
                    "monitor": cfg["monitor"],
                    "monitor_mode": cfg["monitor_mode"],
                    "best_value": best_val if math.isfinite(best_val) else None,
                    "rng": {"seed": cfg["seed"], "scheme": "per-epoch reseed from (seed, epoch, rank)"},
                    "metadata": metadata,
                }
                if average is not None:
                    state.update(train_model=agent.state_dict(), ema_updates=average.updates)
                save_checkpoint(last_path, state)
                if improved:
                    save_checkpoint(experiment.best_checkpoint, state)
                if cfg["checkpoint_every"] and (epoch + 1) % int(cfg["checkpoint_every"]) == 0:
                    save_checkpoint(experiment.checkpoints_dir / f"epoch_{epoch:03d}.pt", state)
            if info.enabled:
                dist.barrier()
    finally:
        logs.close()

    best = experiment.best_checkpoint if experiment.best_checkpoint.is_file() else None
    return TrainResult(epochs=list(logs.epochs), last_checkpoint=last_path, best_checkpoint=best, steps=step,
                       seconds=time.perf_counter() - t_start, resumed_from_epoch=resumed)


def _batch_size(targets: Any) -> int:
    """Samples in a batch: the leading dimension of its first tensor."""
    if isinstance(targets, torch.Tensor):
        return int(targets.shape[0]) if targets.dim() else 1
    if isinstance(targets, Mapping):
        for value in targets.values():
            return _batch_size(value)
    if isinstance(targets, (list, tuple)) and targets:
        return _batch_size(targets[0])
    return 1


def _epoch_metrics(hook: Callable, agent: nn.Module, epoch: int, record: Mapping[str, Any],
                   info: DistInfo) -> dict[str, float]:
    """The hook's values for `epoch`, computed on rank 0 and sent to every rank so that all see the same record.

    It gets the bare agent, not the DDP wrapper (whose forward would wait for the other ranks), in eval mode and
    without gradients; train mode is restored afterwards. Meanwhile the other ranks wait in the broadcast, so under
    DDP the hook must finish within the process group's timeout (torch's default: 10 min on NCCL)."""
    values: list[Any] = [None]
    if info.is_main:
        agent.eval()
        try:
            with torch.no_grad():
                values[0] = {str(k): float(v) for k, v in hook(agent, epoch).items()}
        finally:
            agent.train()
        clash = sorted(set(values[0]) & {*record, "lr", "epoch_seconds"})
        if clash:
            raise ValueError(f"epoch_metrics returned {clash}, which fit already logs; give them other names")
    if info.enabled:
        dist.broadcast_object_list(values, src=0)
    return values[0]


@torch.no_grad()
def evaluate_loss(agent: nn.Module, model: nn.Module, loader: DataLoader, device: torch.device,
                  autocast: Callable, limit: int, info: DistInfo) -> dict[str, float]:
    """Mean validation loss (and components) over the whole set, summed exactly across DDP ranks."""
    agent.eval()
    sums: dict[str, float] = {"loss": 0.0, "count": 0.0}
    for index, (features, targets) in enumerate(loader):
        if limit and index >= limit:
            break
        features, targets = to_device(features, device), to_device(targets, device)
        with autocast():
            loss, parts = _compute_loss(agent, features, targets, model(features))
        batch = _batch_size(targets)
        sums["loss"] += float(loss) * batch
        sums["count"] += batch
        for name, part in parts.items():
            sums[name] = sums.get(name, 0.0) + float(part.float().mean()) * batch
    totals = _all_reduce_sums(sums, info, device)
    count = max(1.0, totals.pop("count"))
    return {k: v / count for k, v in totals.items()}
