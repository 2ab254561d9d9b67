"""The second training stage of DeMo-E2E++'s PDM-aware selection (planner pdm_refit_epochs, e2e.pdm_head_refit):
only the selecting head changes, it learns the final modes' scores, deterministically; the job saves the result as
checkpoints/refit.pt and reuses it for the same weights and settings."""

from types import SimpleNamespace

import pytest
import torch
from test_demo_agent import CONFIG, _batch
from test_encoder import one_torch_thread  # noqa: F401 (autouse fixture)

from e2e.agents import build_agent
from e2e.agents.demo.planner import resolve_planner_config
from e2e.checkpoints import CHECKPOINT_FORMAT, CHECKPOINT_VERSION
from e2e.job import refit_selection
from e2e.pdm_head_refit import final_mode_samples

PLANNER = {**CONFIG["planner"], "pdm_scoring": "v1.1", "pdm_refit_epochs": 5}


def _agent(seed=0):
    torch.manual_seed(seed)
    return build_agent("demo_e2e", {**CONFIG, "planner": PLANNER}).eval()


def _samples(n=4):
    features, targets = _batch(n)
    return [({k: v[i] for k, v in features.items()},
             {**{k: v[i] for k, v in targets.items()}, "scene_index": torch.tensor(i)}) for i in range(n)]


def first_mode_is_perfect(scene_index, trajectories):
    """A stand-in for the PDM scorer: (L, B, K, 7) sub-scores, all 1 for mode 0 and all 0 for the others."""
    out = torch.zeros(*trajectories.shape[:3], 7)
    out[:, :, 0] = 1.0
    return out


def test_the_refit_trains_the_selecting_head_alone_towards_the_final_modes_scores():
    agent = _agent()
    agent.set_mode_scorer(first_mode_is_perfect)
    samples = _samples()
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    features, targets = final_mode_samples(agent, samples, first_mode_is_perfect)
    assert features.shape == (4, 3, PLANNER["d_model"]) and targets.shape == (4, 3, 6)  # 6 predicted sub-scores
    report = agent.refit_selection(samples, epochs=50, seed=0)
    assert report["scenes"] == 4 and report["epochs"] == 50 and report["loss_after"] < report["loss_before"]
    changed = {k for k, v in agent.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("_planner.hybrid.1.pdm_head.") for k in changed)  # the last layer's head
    batch = {k: torch.stack([s[0][k] for s in samples]) for k in samples[0][0]}
    with torch.no_grad():
        out = agent(batch)
    assert (out["selection_scores"].argmax(dim=1) == 0).all()  # mode 0 now wins everywhere
    again = _agent()
    again.set_mode_scorer(first_mode_is_perfect)
    again.refit_selection(samples, epochs=50, seed=0)
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in agent.state_dict().items())


def test_the_refit_needs_pdm_scoring_of_the_modes_and_a_scorer():
    with pytest.raises(ValueError, match="pdm_refit_epochs.*needs 'pdm_scoring'"):
        resolve_planner_config({"pdm_refit_epochs": 3})
    with pytest.raises(ValueError, match="pdm_targets: modes"):
        resolve_planner_config({"pdm_refit_epochs": 3, "pdm_scoring": "v1.1", "mode_anchors": True,
                                "pdm_targets": "anchors"})
    with pytest.raises(RuntimeError, match="mode scorer"):
        _agent().refit_selection(_samples(), epochs=1, seed=0)
    assert _agent().training_request()["pdm_refit_epochs"] == 5


def test_the_job_saves_the_refit_and_reuses_it_for_the_same_weights(tmp_path, capsys):
    agent = _agent()
    agent.set_mode_scorer(first_mode_is_perfect)
    chosen = tmp_path / "best.pt"
    state = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "epoch": 3, "step": 40,
             "model": agent.state_dict()}
    scored = []

    def val_scorer(model, epoch):
        scored.append(epoch)
        return {"val_pdms": 50.0 + len(scored)}

    experiment = SimpleNamespace(checkpoints_dir=tmp_path)
    path, refit_state = refit_selection(agent, _samples(), chosen, state, 20, 0, experiment, val_scorer,
                                        SimpleNamespace(is_main=True), "cpu")
    assert path == tmp_path / "refit.pt" and path.is_file()
    record = refit_state["pdm_refit"]
    assert record["source"] == {"checkpoint": "best.pt", "epoch": 3, "step": 40, "epochs": 20, "seed": 0}
    assert (record["val_pdms_before"], record["val_pdms_after"]) == (51.0, 52.0)
    assert "validation PDMS 51.0 -> 52.0" in capsys.readouterr().out
    refit_weights = {k: v.clone() for k, v in agent.state_dict().items()}
    fresh = _agent()
    fresh.refit_selection = None  # reused, never recomputed
    path, _ = refit_selection(fresh, _samples(), chosen, state, 20, 0, experiment, val_scorer,
                              SimpleNamespace(is_main=True), "cpu")
    assert all(torch.equal(v, refit_weights[k]) for k, v in fresh.state_dict().items()) and len(scored) == 2
    other = _agent()
    other.set_mode_scorer(first_mode_is_perfect)
    refit_selection(other, _samples(), chosen, state, 7, 0, experiment, val_scorer,
                    SimpleNamespace(is_main=True), "cpu")  # other settings: redone
    assert len(scored) == 4
