"""The training loop on a tiny real agent: loss falls, resume is exact, checkpoints round-trip safely, provenance."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from e2e.agents import agent_from_checkpoint, build_agent, register_agent, resolved_agent_config
from e2e.checkpoints import CheckpointError, load_checkpoint, load_weights, save_checkpoint
from e2e.experiment import Experiment, run_metadata
from e2e.runtime import amp_dtype, resolve_device
from e2e.training import TRAIN_DEFAULTS, fit, train_config
from navsim_io.config import ConfigError, load_config

REPO = Path(__file__).resolve().parents[1]


class TinyAgent(nn.Module):
    """A real agent in NAVSIM's shape: status features -> (8, 3) trajectory, L1 loss, Adam; dropout so that the
    RNG matters for exact resume, and a component loss dict so that component logging is exercised."""

    def __init__(self, hidden: int = 32, lr: float = 1e-2):
        super().__init__()
        self.lr = lr
        self.net = nn.Sequential(nn.Linear(8, hidden), nn.ReLU(), nn.Dropout(0.2), nn.Linear(hidden, 24))

    def name(self) -> str:
        return "tiny_agent"

    def forward(self, features):
        return {"trajectory": self.net(features["status_feature"]).view(-1, 8, 3)}

    def compute_loss(self, features, targets, predictions):
        error = (predictions["trajectory"] - targets["trajectory"]).abs()
        xy, heading = error[..., :2].mean(), error[..., 2].mean()
        return {"loss": xy + heading, "xy": xy, "heading": heading}

    def get_optimizers(self):
        return torch.optim.AdamW(self.parameters(), lr=self.lr, weight_decay=1e-4)


class LinearTrajectories(Dataset):
    """Targets a fixed linear function of the inputs (learnable), optionally raising after `crash_after` items."""

    def __init__(self, n: int, seed: int = 0, crash_after: int | None = None):
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 8, generator=g)
        weight = torch.randn(8, 24, generator=torch.Generator().manual_seed(99)) * 0.5
        self.y = (self.x @ weight).view(n, 8, 3)
        self.crash_after, self.served = crash_after, 0

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        if self.crash_after is not None and self.served >= self.crash_after:
            raise RuntimeError("simulated crash")
        self.served += 1
        return {"status_feature": self.x[i]}, {"trajectory": self.y[i]}


def _config(**train):
    base = {"train": dict(TRAIN_DEFAULTS, epochs=4, batch_size=8, device="cpu", log_every=1, threads=1)}
    base["train"].update(train)
    return base


def _fresh_agent(seed: int = 0) -> TinyAgent:
    torch.manual_seed(seed)
    return TinyAgent()


def test_loss_falls_and_logs_are_written(tmp_path):
    exp = Experiment(tmp_path / "run")
    result = fit(_fresh_agent(), LinearTrajectories(64), LinearTrajectories(16, seed=1), exp, _config(epochs=6))
    losses = [r["train_loss"] for r in result.epochs]
    assert len(losses) == 6 and losses[-1] < 0.6 * losses[0]
    assert result.epochs[-1]["val_loss"] < result.epochs[0]["val_loss"]
    # 64 samples / batch 8 = 8 steps per epoch, one log line per step (log_every=1)
    steps = [json.loads(line) for line in (exp.logs_dir / "steps.jsonl").read_text().splitlines()]
    assert [s["step"] for s in steps] == list(range(1, 49)) and result.steps == 48
    header = (exp.logs_dir / "epochs.csv").read_text().splitlines()[0].split(",")
    assert {"epoch", "train_loss", "val_loss", "train/xy", "val/heading", "lr"} <= set(header)
    assert exp.best_checkpoint.is_file() and exp.last_checkpoint.is_file()
    assert not [p for p in exp.checkpoints_dir.iterdir() if ".tmp" in p.name]


def test_resume_after_crash_reproduces_uninterrupted_run(tmp_path):
    cfg = _config(epochs=4, lr_schedule="cosine", warmup_epochs=1.0, grad_clip=1.0)
    full = Experiment(tmp_path / "full")
    ref_agent = _fresh_agent()
    ref = fit(ref_agent, LinearTrajectories(40), LinearTrajectories(16, seed=1), full, cfg)

    # Same run, killed in the middle of epoch 2 (0-based): 40 items/epoch (drop_last keeps 5 batches = 40).
    part = Experiment(tmp_path / "part")
    with pytest.raises(RuntimeError, match="simulated crash"):
        fit(_fresh_agent(), LinearTrajectories(40, crash_after=40 * 2 + 20), LinearTrajectories(16, seed=1), part,
            cfg)
    assert load_checkpoint(part.last_checkpoint)["epoch"] == 1
    # A fresh process would build the agent with a different RNG state: resume must not depend on it.
    resumed_agent = _fresh_agent(seed=123)
    cfg["train"]["resume"] = True
    res = fit(resumed_agent, LinearTrajectories(40), LinearTrajectories(16, seed=1), part, cfg)

    assert res.resumed_from_epoch == 2
    for (name, a), (_, b) in zip(ref_agent.state_dict().items(), resumed_agent.state_dict().items()):
        assert torch.equal(a, b), name
    assert [r["train_loss"] for r in res.epochs] == [r["train_loss"] for r in ref.epochs]
    assert [r["val_loss"] for r in res.epochs] == [r["val_loss"] for r in ref.epochs]
    def curve(e: Experiment) -> list[tuple]:
        lines = (e.logs_dir / "steps.jsonl").read_text().splitlines()
        return [(s["step"], s["loss"], s["lr"]) for s in map(json.loads, lines)]

    assert curve(part) == curve(full)  # the crashed epoch's partial log lines were dropped, the curve is identical


def test_resume_refuses_changed_config_and_fresh_run_refuses_overwrite(tmp_path):
    exp = Experiment(tmp_path / "run")
    fit(_fresh_agent(), LinearTrajectories(16), None, exp, _config(epochs=1))
    with pytest.raises(FileExistsError, match="resume=true"):
        fit(_fresh_agent(), LinearTrajectories(16), None, exp, _config(epochs=2))
    with pytest.raises(ConfigError, match=r"train\.batch_size"):
        fit(_fresh_agent(), LinearTrajectories(16), None, exp, _config(epochs=2, batch_size=4, resume=True))
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        fit(_fresh_agent(), LinearTrajectories(16), None, Experiment(tmp_path / "other"), _config(resume=True))
    # epochs may grow on resume (continue training); 'auto' resumes when a checkpoint exists
    result = fit(_fresh_agent(), LinearTrajectories(16), None, exp, _config(epochs=2, resume="auto"))
    assert result.resumed_from_epoch == 1 and [r["epoch"] for r in result.epochs] == [0, 1]


class EgoStatusTrajectories(LinearTrajectories):
    """The same data under the ego-status MLP's feature name."""

    def __getitem__(self, i):
        features, targets = super().__getitem__(i)
        return {"ego_status": features["status_feature"]}, targets


def test_a_model_key_added_since_the_run_started_resumes_at_its_default(tmp_path):
    exp = Experiment(tmp_path / "run")
    agent_cfg = resolved_agent_config({"agent": "ego_mlp", "hidden_layer_dim": 16, "lr": 1e-3})
    build = lambda: (torch.manual_seed(0), build_agent("ego_mlp", agent_cfg))[1]  # noqa: E731
    fit(build(), EgoStatusTrajectories(16), None, exp, {**_config(epochs=1), "agent": agent_cfg})
    state = load_checkpoint(exp.last_checkpoint)
    del state["metadata"]["config"]["agent"]["num_poses"]  # as saved before the key existed (at its default, 8)
    save_checkpoint(exp.last_checkpoint, state)
    result = fit(build(), EgoStatusTrajectories(16), None, exp, {**_config(epochs=2, resume=True), "agent": agent_cfg})
    assert result.resumed_from_epoch == 1
    del state["metadata"]["config"]["agent"]["lr"]  # absent now reads as the default 1e-4, not the run's 1e-3
    save_checkpoint(exp.last_checkpoint, state)
    with pytest.raises(ConfigError, match=r"agent\.lr"):
        fit(build(), EgoStatusTrajectories(16), None, exp, {**_config(epochs=3, resume=True), "agent": agent_cfg})


def test_checkpoint_round_trip_weights_only_and_metadata(tmp_path):
    exp = Experiment(tmp_path / "run")
    config = _config(epochs=1)
    agent = _fresh_agent()
    fit(agent, LinearTrajectories(16), LinearTrajectories(8, seed=1), exp, config, metric_version="v1.1")
    state = load_checkpoint(exp.last_checkpoint)  # weights_only=True inside
    assert set(state) >= {"model", "optimizer", "scheduler", "scaler", "epoch", "step", "rng", "metadata"}
    assert state["agent"] == "tiny_agent" and state["epoch"] == 0 and state["step"] == 2
    meta = state["metadata"]
    assert meta["config"] == config and meta["metric_version"] == "v1.1"
    assert torch.__version__.startswith(meta["packages"]["torch"])
    assert "git_commit" in meta and "created_utc" in meta

    clone = _fresh_agent(seed=7)
    missing, unexpected = load_weights(clone, exp.last_checkpoint)
    assert missing == [] and unexpected == []
    agent.eval(), clone.eval()
    x = {"status_feature": torch.randn(3, 8)}
    assert torch.equal(agent(x)["trajectory"], clone(x)["trajectory"])

    # weights_only refuses arbitrary pickled objects (no code from a checkpoint runs), and says so without torch's
    # advice to retry with weights_only=False (tests/test_checkpoint_faults.py has the full table)
    evil = tmp_path / "evil.pt"
    torch.save({"format": "demo-e2e-checkpoint", "format_version": 1, "payload": TinyAgent()}, evil)
    with pytest.raises(CheckpointError, match="refused for safety") as refused:
        load_checkpoint(evil)
    assert "weights_only" not in str(refused.value) and str(evil) in str(refused.value)
    save_checkpoint(tmp_path / "plain.pt", {"format": "other"})
    with pytest.raises(ValueError, match="not a demo-e2e-checkpoint"):
        load_checkpoint(tmp_path / "plain.pt")


def test_init_checkpoint_lightning_prefix_and_strict_errors(tmp_path):
    source = _fresh_agent(seed=3)
    lightning = tmp_path / "navsim.ckpt"
    torch.save({"state_dict": {f"agent.{k}": v for k, v in source.state_dict().items()}, "epoch": 9}, lightning)
    target = _fresh_agent(seed=4)
    load_weights(target, lightning)
    assert all(torch.equal(a, b) for a, b in zip(source.state_dict().values(), target.state_dict().values()))

    wider = TinyAgent(hidden=16)
    with pytest.raises(ValueError, match="missing|unexpected"):
        load_weights(wider, lightning)
    missing, unexpected = load_weights(wider, lightning, strict=False)  # only the last bias has a matching shape
    assert missing == ["net.0.bias", "net.0.weight", "net.3.weight"] and "net.0.weight" in unexpected
    nothing = tmp_path / "nothing.pt"
    torch.save({"other.weight": torch.zeros(2)}, nothing)
    with pytest.raises(ValueError, match="nothing would be loaded"):
        load_weights(target, nothing, strict=False)

    # train.init_checkpoint starts a run from those weights (lr 0: the run leaves them as loaded)
    torch.manual_seed(5)
    agent = TinyAgent(lr=0.0)
    fit(agent, LinearTrajectories(16), None, Experiment(tmp_path / "run"),
        _config(epochs=1, init_checkpoint=str(lightning)))
    assert all(torch.equal(a, b) for a, b in zip(source.state_dict().values(), agent.state_dict().values()))


def test_train_config_validation_and_overrides(tmp_path):
    with pytest.raises(ConfigError, match="unknown config key 'train.epoch'"):
        train_config({"epoch": 3})
    with pytest.raises(ConfigError, match="resume"):
        train_config({"resume": "yes"})
    with pytest.raises(ConfigError, match=r"monitor='val/nope'.*val/xy"):
        fit(_fresh_agent(), LinearTrajectories(16), LinearTrajectories(8), Experiment(tmp_path / "m"),
            _config(epochs=1, monitor="val/nope"))
    cfg = load_config({"train": dict(TRAIN_DEFAULTS)}, ["train.amp=bf16", "train.device=cpu", "train.resume=auto"])
    assert train_config(cfg["train"])["amp"] == "bf16"


def test_monitor_picks_best_checkpoint(tmp_path):
    exp = Experiment(tmp_path / "run")
    result = fit(_fresh_agent(), LinearTrajectories(32), LinearTrajectories(8, seed=1), exp,
                 _config(epochs=3, monitor="val/heading"))
    best_epoch = min(result.epochs, key=lambda r: r["val/heading"])["epoch"]
    state = load_checkpoint(exp.best_checkpoint)
    assert state["epoch"] == best_epoch and state["monitor"] == "val/heading"
    assert state["best_value"] == min(r["val/heading"] for r in result.epochs)


def test_experiment_prepare_writes_config_and_metadata(tmp_path, monkeypatch):
    monkeypatch.setenv("NAVSIM_EXP_ROOT", str(tmp_path))
    exp = Experiment.named("demo")
    assert exp.dir == tmp_path / "demo"
    meta = exp.prepare({"train": {"epochs": 2}}, metric_version="v1.1")
    assert (exp.dir / "config.yaml").read_text() == "train:\n  epochs: 2\n"
    written = json.loads(exp.metadata_path.read_text())
    assert written == meta and written["metric_version"] == "v1.1" and written["packages"]["numpy"]
    assert set(run_metadata()) >= {"git_commit", "packages", "metric_version"}
    with pytest.raises(ValueError, match="plain directory name"):
        Experiment.named("../up")


BAD_NAMES = {
    # name: message fragment (the key is always named)
    "../../escaped": "contains a path separator",
    "..": "is '.' or '..'",
    ".": "is '.' or '..'",
    "": "is empty",
    "  ": "is empty",
    "a/b": "contains a path separator",
    "/tmp/abs": "contains a path separator",
    "a\\b": "contains a path separator",
    "~root": "starts with '~'",
    "tab\there": "control characters",
    None: "(a string)",
    True: "(a string)",
    3.5: "(a string)",
    ("a",): "(a string)",
}


@pytest.mark.parametrize("name", list(BAD_NAMES), ids=repr)
def test_experiment_name_must_stay_inside_exp_root(tmp_path, name):
    with pytest.raises(ConfigError, match="name") as info:
        Experiment.named(name, tmp_path / "exp")
    assert BAD_NAMES[name] in str(info.value)
    assert not (tmp_path / "exp").exists()


def test_experiment_name_through_a_symlink_out_of_exp_root_is_refused(tmp_path):
    root = tmp_path / "exp"
    (tmp_path / "elsewhere").mkdir()
    root.mkdir()
    (root / "link").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ConfigError, match=r"name='link' .*resolves to .*elsewhere, outside"):
        Experiment.named("link", root)
    assert Experiment.named("run_1", root).dir == root / "run_1"
    assert Experiment.named(2024, root).dir == root / "2024"  # name=2024 on the command line parses as an int


def test_train_e2e_refuses_an_escaping_name_before_writing_anything(tmp_path, capsys):
    from tools import train_e2e as tool

    root = tmp_path / "a" / "b" / "exp"
    assert tool.main(["name=../../escaped", f"exp_root={root}"]) == 2
    err = capsys.readouterr().err
    assert "name='../../escaped' must be a single plain directory name under exp_root" in err
    assert "Traceback" not in err
    assert list(tmp_path.rglob("*")) == []  # not even exp_root was created


def _ddp_worker(rank: int, world: int, port: int, root: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.manual_seed(0)
    agent = TinyAgent()
    fit(agent, LinearTrajectories(32), LinearTrajectories(10, seed=1), Experiment(root), _config(epochs=2))
    torch.save(agent.state_dict(), os.path.join(root, f"rank{rank}.pt"))
    torch.distributed.destroy_process_group()


def run_two_cpu_ranks(worker, root) -> None:
    """worker(rank, world, port, root) in two forked processes on a free local port (fork: the workers inherit the
    imported modules; spawn would re-import torch and the test module, ~20 s)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.start_processes(worker, args=(2, port, str(root)), nprocs=2, join=True, start_method="fork")


def test_ddp_two_cpu_processes_stay_in_sync(tmp_path):
    run_two_cpu_ranks(_ddp_worker, tmp_path)
    a, b = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert all(torch.equal(a[k], b[k]) for k in a)  # gradients were all-reduced: replicas identical
    state = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert state["metadata"]["world_size"] == 2 and state["step"] == 4  # 32 / (8 x 2 ranks) = 2 steps/epoch
    assert all(torch.equal(state["model"][k], a[k]) for k in a)
    epochs = [json.loads(x) for x in (tmp_path / "logs" / "epochs.jsonl").read_text().splitlines()]
    assert len(epochs) == 2 and all("val_loss" in e for e in epochs)  # rank 0 alone wrote the logs


def _tiny_from_config(config: dict) -> TinyAgent:
    return TinyAgent(hidden=config["hidden"], lr=config["lr"])


def test_agent_from_checkpoint_rebuilds_the_trained_agent(tmp_path):
    register_agent("tiny_agent_test", _tiny_from_config)
    agent_cfg = {"agent": "tiny_agent_test", "hidden": 12, "lr": 1e-2}
    torch.manual_seed(0)
    agent = _tiny_from_config(agent_cfg)
    exp = Experiment(tmp_path / "run")
    fit(agent, LinearTrajectories(16), None, exp, {**_config(epochs=1), "agent": agent_cfg})
    rebuilt = agent_from_checkpoint(exp.last_checkpoint)
    assert isinstance(rebuilt, TinyAgent) and rebuilt.net[0].out_features == 12
    assert all(torch.equal(a, b) for a, b in zip(agent.state_dict().values(), rebuilt.state_dict().values()))


def test_gradient_accumulation_matches_the_larger_batch(tmp_path):
    class NoDropout(TinyAgent):
        def __init__(self):
            super().__init__()
            self.net[2].p = 0.0

    results = []
    for batch, accumulate in ((8, 1), (4, 2)):
        torch.manual_seed(0)
        agent = NoDropout()
        fit(agent, LinearTrajectories(32), None, Experiment(tmp_path / f"b{batch}"),
            _config(epochs=2, batch_size=batch, accumulate_grad_batches=accumulate))
        results.append(agent.state_dict())
    for key in results[0]:
        torch.testing.assert_close(results[0][key], results[1][key], rtol=1e-5, atol=1e-6)


def test_device_and_amp_resolution_on_cpu():
    assert resolve_device("cpu").type == "cpu"
    assert amp_dtype("auto", torch.device("cpu")) is None and amp_dtype("fp16", torch.device("cpu")) is None
    with pytest.raises(ConfigError, match="device must be"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        assert resolve_device("auto").type == "cpu"
        with pytest.raises(RuntimeError, match="cuda.is_available"):
            resolve_device("cuda")
