"""Training outputs for people: TensorBoard event files (exact across a resume), curves.png, and the epoch-metrics
hook that feeds both and can pick best.pt (monitor_mode=max)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from e2e.checkpoints import load_checkpoint, save_checkpoint
from e2e.curves import curve_panels, main as curves_main, read_epochs_csv
from e2e.experiment import Experiment
from e2e.training import fit, train_config
from navsim_io.config import ConfigError
from test_training import LinearTrajectories, TinyAgent, _config, _fresh_agent, run_two_cpu_ranks

SCORES = [0.2, 0.9, 0.5, 0.7]  # a made-up val_pdms per epoch: best at epoch 1, not the last one


def _scalars(path: Path) -> dict[str, list[tuple[int, float]]]:
    """(step, value) per tag, as TensorBoard shows them (a resumed writer's purge applied)."""
    events = EventAccumulator(str(path), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def _pdms(agent, epoch):
    return {"val_pdms": SCORES[epoch]}


def test_tensorboard_holds_every_logged_step_and_epoch_value(tmp_path):
    exp = Experiment(tmp_path / "run")
    result = fit(_fresh_agent(), LinearTrajectories(32), LinearTrajectories(8, seed=1), exp, _config(epochs=2))
    scalars = _scalars(exp.logs_dir / "tensorboard")
    steps = [json.loads(line) for line in (exp.logs_dir / "steps.jsonl").read_text().splitlines()]
    assert [s for s, _ in scalars["step/loss"]] == [line["step"] for line in steps] == list(range(1, 9))
    assert [v for _, v in scalars["step/loss"]] == pytest.approx([line["loss"] for line in steps], rel=1e-6)
    for key in ("train_loss", "val_loss", "train/xy", "val/heading", "lr"):
        assert scalars[f"epoch/{key}"] == [(r["step"], pytest.approx(r[key], rel=1e-6)) for r in result.epochs]
    assert {"step/lr", "step/sec_per_step", "epoch/epoch_seconds"} <= set(scalars)


def test_resume_appends_to_tensorboard_once_and_keeps_hook_values(tmp_path):
    cfg = _config(epochs=4)
    exp = Experiment(tmp_path / "run")
    # 40 items = 5 steps per epoch; the crash comes in the middle of epoch 2, after steps 11 and 12 were logged
    with pytest.raises(RuntimeError, match="simulated crash"):
        fit(_fresh_agent(), LinearTrajectories(40, crash_after=40 * 2 + 20), LinearTrajectories(16, seed=1), exp,
            cfg, epoch_metrics=_pdms)
    [crashed] = (exp.logs_dir / "tensorboard").iterdir()
    assert [s for s, _ in _scalars(crashed)["step/loss"]][-1] > 10  # the partial epoch is in the first file
    cfg["train"]["resume"] = True
    result = fit(_fresh_agent(), LinearTrajectories(40), LinearTrajectories(16, seed=1), exp, cfg,
                 epoch_metrics=_pdms)

    scalars = _scalars(exp.logs_dir / "tensorboard")
    steps = [json.loads(line) for line in (exp.logs_dir / "steps.jsonl").read_text().splitlines()]
    assert [s for s, _ in scalars["step/loss"]] == list(range(1, 21))  # each step once, the new values
    assert [v for _, v in scalars["step/loss"]] == pytest.approx([line["loss"] for line in steps], rel=1e-6)
    assert scalars["epoch/val_pdms"] == [(5 * (e + 1), pytest.approx(s)) for e, s in enumerate(SCORES)]
    assert [r["val_pdms"] for r in result.epochs] == SCORES  # epochs 0-1 come back from the interrupted run
    assert [r["val_pdms"] for r in read_epochs_csv(exp.logs_dir / "epochs.csv")] == SCORES


def test_hook_values_pick_best_checkpoint_with_monitor_mode_max(tmp_path):
    seen = []

    def hook(agent, epoch):
        seen.append((epoch, agent.training, torch.is_grad_enabled()))
        return _pdms(agent, epoch)

    exp = Experiment(tmp_path / "run")
    agent = _fresh_agent()
    fit(agent, LinearTrajectories(32), LinearTrajectories(8, seed=1), exp,
        _config(epochs=4, monitor="val_pdms", monitor_mode="max"), epoch_metrics=hook)
    assert seen == [(e, False, False) for e in range(4)] and agent.training  # eval + no_grad, train mode restored
    assert [r["val_pdms"] for r in read_epochs_csv(exp.logs_dir / "epochs.csv")] == SCORES
    best = load_checkpoint(exp.best_checkpoint)
    assert (best["epoch"], best["best_value"], best["monitor_mode"]) == (1, 0.9, "max")


def test_bad_monitor_mode_and_clashing_hook_values_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="train.monitor_mode must be min or max, got 'highest'"):
        train_config({"monitor_mode": "highest"})
    with pytest.raises(ValueError, match=r"epoch_metrics returned \['val_loss'\]"):
        fit(_fresh_agent(), LinearTrajectories(16), LinearTrajectories(8), Experiment(tmp_path / "m"),
            _config(epochs=1), epoch_metrics=lambda agent, epoch: {"val_loss": 0.0})


def test_run_saved_before_monitor_mode_existed_still_resumes(tmp_path):
    exp = Experiment(tmp_path / "run")
    fit(_fresh_agent(), LinearTrajectories(16), None, exp, _config(epochs=1))
    state = load_checkpoint(exp.last_checkpoint)
    del state["metadata"]["config"]["train"]["monitor_mode"]  # as written by a run started before the key
    save_checkpoint(exp.last_checkpoint, state)
    with pytest.raises(ConfigError, match=r"train\.monitor_mode"):  # a real change is still refused
        fit(_fresh_agent(), LinearTrajectories(16), None, exp, _config(epochs=2, resume=True, monitor_mode="max"))
    result = fit(_fresh_agent(), LinearTrajectories(16), None, exp, _config(epochs=2, resume=True))
    assert result.resumed_from_epoch == 1


def test_curves_png_has_a_panel_per_value_and_redraws_standalone(tmp_path):
    exp = Experiment(tmp_path / "run")
    result = fit(_fresh_agent(), LinearTrajectories(32), LinearTrajectories(8, seed=1), exp, _config(epochs=2),
                 epoch_metrics=_pdms)
    panels = curve_panels(result.epochs)
    assert panels == {"loss": ["train_loss", "val_loss"], "xy": ["train/xy", "val/xy"],
                      "heading": ["train/heading", "val/heading"], "pdms": ["val_pdms"], "lr": ["lr"],
                      "epoch_seconds": ["epoch_seconds"]}
    image = cv2.imread(str(exp.dir / "curves.png"))
    assert (exp.dir / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert image.shape == (2 * 320, 3 * 450, 3)  # 6 panels: 2 rows of 3, 4.5 x 3.2 inches each at 100 dpi

    assert curve_panels(read_epochs_csv(exp.logs_dir / "epochs.csv")) == panels
    curves_main([str(exp.dir), "--output", str(tmp_path / "again.png")])
    assert cv2.imread(str(tmp_path / "again.png")).shape == image.shape


def _ddp_worker(rank: int, world: int, port: int, root: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.manual_seed(0)

    def hook(agent, epoch):
        Path(root, f"hook_rank{torch.distributed.get_rank()}_epoch{epoch}").touch()
        return _pdms(agent, epoch)

    fit(TinyAgent(), LinearTrajectories(32), LinearTrajectories(10, seed=1), Experiment(root),
        _config(epochs=2, monitor="val_pdms", monitor_mode="max"), epoch_metrics=hook)
    torch.distributed.destroy_process_group()


def test_ddp_hook_runs_on_rank_0_only_and_every_rank_sees_its_values(tmp_path):
    # rank 1 raises ConfigError (monitor not logged) unless rank 0 sends it the hook's values
    run_two_cpu_ranks(_ddp_worker, tmp_path)
    assert sorted(p.name for p in tmp_path.glob("hook_*")) == ["hook_rank0_epoch0", "hook_rank0_epoch1"]
    assert load_checkpoint(tmp_path / "checkpoints" / "best.pt")["epoch"] == 1
    assert len(list((tmp_path / "logs" / "tensorboard").iterdir())) == 1  # rank 0 alone writes events
