"""train.ema_decay: the weight average's arithmetic, what fit validates and saves with it, exact resume."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from e2e.checkpoints import CheckpointError, load_checkpoint, load_model_state
from e2e.experiment import Experiment
from e2e.training import fit
from e2e.weight_average import WeightAverage
from test_training import LinearTrajectories, _config, _fresh_agent


def test_average_follows_the_warmed_up_decay_and_copies_integer_buffers():
    module = nn.BatchNorm1d(1)
    with torch.no_grad():
        module.weight.fill_(1.0)
    average = WeightAverage(module, decay=0.5)
    values = [3.0, 5.0, 9.0]
    expected = 1.0
    for n, value in enumerate(values):
        with torch.no_grad():
            module.weight.fill_(value)
        module.num_batches_tracked.fill_(10 + n)
        decay = min(0.5, (1 + n) / (10 + n))  # 0.1, 2/11, 0.25: below 0.5, the warm-up rules
        expected = decay * expected + (1 - decay) * value
        average.update(module)
    assert average.updates == 3
    assert average.state["weight"].item() == pytest.approx(expected, rel=1e-6)
    assert average.state["num_batches_tracked"].item() == 12  # copied, not averaged
    assert average.current_decay() == pytest.approx(4 / 13)  # still warming up: (1 + 3) / (10 + 3) < 0.5


def test_applied_swaps_the_average_in_and_restores_the_weights():
    module = nn.Linear(2, 1)
    average = WeightAverage(module, decay=0.9)
    own = {k: v.clone() for k, v in module.state_dict().items()}
    with torch.no_grad():
        module.weight.add_(1.0)
    trained = {k: v.clone() for k, v in module.state_dict().items()}
    with average.applied(module):
        assert torch.equal(module.weight, own["weight"])
    assert all(torch.equal(module.state_dict()[k], trained[k]) for k in trained)
    with pytest.raises(ValueError, match="decay"):
        WeightAverage(module, decay=1.0)


def _val_loss(agent, state_dict, data) -> float:
    agent.load_state_dict(state_dict)
    agent.eval()
    with torch.no_grad():
        features, targets = {"status_feature": data.x}, {"trajectory": data.y}
        return float(agent.compute_loss(features, targets, agent(features))["loss"])


def test_fit_validates_and_saves_the_average_and_keeps_the_trained_weights(tmp_path):
    exp = Experiment(tmp_path / "run")
    val = LinearTrajectories(8, seed=1)  # one batch of 8: the logged val_loss is one forward pass
    result = fit(_fresh_agent(), LinearTrajectories(40), val, exp, _config(epochs=3, ema_decay=0.8))
    state = load_checkpoint(exp.last_checkpoint)
    assert state["ema_updates"] == result.steps == 15
    assert any(not torch.equal(state["model"][k], state["train_model"][k]) for k in state["model"])
    probe = _fresh_agent(seed=5)
    assert _val_loss(probe, state["model"], val) == pytest.approx(result.epochs[-1]["val_loss"], rel=1e-5)
    assert _val_loss(probe, state["train_model"], val) != pytest.approx(result.epochs[-1]["val_loss"], rel=1e-5)


def test_resume_with_an_average_reproduces_the_uninterrupted_run(tmp_path):
    cfg = _config(epochs=3, ema_decay=0.9)
    full = Experiment(tmp_path / "full")
    fit(_fresh_agent(), LinearTrajectories(40), LinearTrajectories(8, seed=1), full, cfg)
    part = Experiment(tmp_path / "part")
    with pytest.raises(RuntimeError, match="simulated crash"):
        fit(_fresh_agent(), LinearTrajectories(40, crash_after=40 + 20), LinearTrajectories(8, seed=1), part, cfg)
    cfg["train"]["resume"] = True
    fit(_fresh_agent(seed=7), LinearTrajectories(40), LinearTrajectories(8, seed=1), part, cfg)
    a, b = load_checkpoint(full.last_checkpoint), load_checkpoint(part.last_checkpoint)
    assert a["ema_updates"] == b["ema_updates"]
    for key in ("model", "train_model"):
        for name in a[key]:
            assert torch.equal(a[key][name], b[key][name]), (key, name)


def test_a_checkpoint_without_trained_weights_is_named_when_asked_for_them(tmp_path):
    exp = Experiment(tmp_path / "run")
    fit(_fresh_agent(), LinearTrajectories(16), None, exp, _config(epochs=1))
    state = load_checkpoint(exp.last_checkpoint)
    with pytest.raises(CheckpointError, match="train_model"):
        load_model_state(_fresh_agent(), state, exp.last_checkpoint, key="train_model")
