"""Mode-selection diagnostics (e2e.mode_diagnostics, tools/diagnose_modes.py): selected vs oracle vs rules that
ignore the scene, the points lost per failing sub-score, the heads' correlations; the tool on a tiny world."""

import json

import numpy as np
import pytest
import torch
from test_demo_agent import CONFIG as DEMO_TINY
from test_encoder import one_torch_thread  # noqa: F401 (autouse fixture)

from e2e.mode_diagnostics import format_mode_report, mode_report, no_skill_choices, score_modes


def _modes(final_x):
    """(N, K, 8, 3) straight modes whose last pose is at x = final_x[n][k] (linear in time)."""
    final_x = np.asarray(final_x, dtype=np.float64)
    t = np.arange(1, 9) / 8.0
    modes = np.zeros((*final_x.shape, 8, 3))
    modes[..., 0] = final_x[..., None] * t
    return modes


def test_selected_oracle_and_the_rules_that_ignore_the_scene():
    modes = _modes([[10.0, 20.0, 30.0], [5.0, 15.0, 16.0]])
    # scene 0: the selected mode 2 collides (NC 0), the oracle is mode 1; scene 1: the selected mode is the best
    scores = {"no_at_fault_collisions": np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]]),
              "drivable_area_compliance": np.ones((2, 3)),
              "time_to_collision_within_bound": np.array([[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]]),
              "ego_progress": np.array([[0.4, 0.8, 1.0], [0.3, 0.9, 0.6]]),
              "score": np.array([[0.2, 0.9, 0.0], [0.6, 0.95, 0.8]])}
    selected = np.array([2, 1])
    assert {k: v.tolist() for k, v in no_skill_choices(modes).items()} == {"shortest": [0, 0], "medoid": [1, 1]}
    report = mode_report(scores, selected, modes)
    assert report["scenes"] == 2 and report["modes"] == 3
    assert report["score"]["selected"] == pytest.approx((0.0 + 0.95) / 2)
    assert report["score"]["oracle"] == pytest.approx((0.9 + 0.95) / 2)
    assert report["score"]["mode mean"] == pytest.approx(np.mean([0.2, 0.9, 0.0, 0.6, 0.95, 0.8]))
    assert report["no_skill"] == pytest.approx({"shortest": (0.2 + 0.6) / 2, "medoid": (0.9 + 0.95) / 2})
    assert report["sub_scores"]["no_at_fault_collisions"] == pytest.approx(
        {"selected": 0.5, "oracle": 1.0, "mode mean": 5 / 6})
    lost = report["lost_to_oracle"]  # 0.9 points of one scene out of two: 45 points, blamed on the collision
    assert lost["no_at_fault_collisions"] == {"scenes": 1, "points": pytest.approx(45.0)}
    assert lost["time_to_collision_within_bound"]["scenes"] == 0
    assert lost["progress and the rest"] == {"scenes": 0, "points": 0.0}
    assert "head_correlation" not in report
    text = format_mode_report(report)
    assert "selected 47.5, oracle (best mode) 92.5" in text and "shortest 40.0, medoid 92.5" in text


def test_head_correlations_and_a_constant_prediction():
    modes = _modes([[10.0, 20.0], [5.0, 15.0]])
    scores = {"ego_progress": np.array([[0.2, 0.8], [0.4, 0.6]]), "no_at_fault_collisions": np.ones((2, 2)),
              "score": np.array([[0.2, 0.8], [0.4, 0.6]])}
    predicted = {"ego_progress": 0.5 * scores["ego_progress"] + 0.1,  # linear in the real one
                 "no_at_fault_collisions": np.full((2, 2), 0.9)}
    report = mode_report(scores, np.array([1, 0]), modes, predicted)
    assert report["head_correlation"]["ego_progress"] == pytest.approx(1.0)
    assert report["head_correlation"]["no_at_fault_collisions"] is None
    lost = report["lost_to_oracle"]["progress and the rest"]  # scene 1: 0.6 - 0.4, no gate failing
    assert lost == {"scenes": 1, "points": pytest.approx(10.0)}
    assert "ego_progress 1.00, no_at_fault_collisions n/a" in format_mode_report(report)


def test_scenes_that_cannot_be_scored_are_reported_not_scored_as_zero():
    from tests.eval_world_fixtures import straight_world

    world = straight_world()
    modes = _modes([[10.0, 20.0], [10.0, 20.0], [10.0, 20.0]])
    modes[2, 0, 3, 0] = np.nan
    scores, kept, failed = score_modes({"a": world, "c": world}, ["a", "b", "c"], modes, "v1.1")
    assert kept == [0] and set(failed) == {"b", "c"}
    assert failed["b"] == "not in the metric cache" and "finite" in failed["c"]
    assert set(scores) >= {"score", "no_at_fault_collisions", "ego_progress"} and scores["score"].shape == (1, 2)


def test_the_tool_reports_every_mode_of_a_tiny_world(tmp_path, capsys):
    from test_pipeline import _checkpoint

    from e2e.agents import build_agent
    from navsim_io.synthetic import generate_dataset, get_preset
    from tools import diagnose_modes

    data = tmp_path / "data"
    generate_dataset(data, get_preset("tiny"), seed=0, workers=1, progress=False)
    torch.manual_seed(0)
    planner = {**DEMO_TINY["planner"], "pdm_scoring": "v1.1", "perception_features": True}
    agent = build_agent("demo_e2e", {**DEMO_TINY, "planner": planner})
    ckpt = _checkpoint(tmp_path / "best.pt", agent)
    out = tmp_path / "modes.json"
    args = [f"checkpoint={ckpt}", f"data_root={data}", f"exp_root={tmp_path / 'exp'}", "split=navtest",
            "progress=false", f"out={out}"]
    assert diagnose_modes.main(args) == 0
    printed = capsys.readouterr().out
    assert "x 3 modes: selected" in printed and "predicted vs real sub-score" in printed
    payload = json.loads(out.read_text())
    report = payload["report"]
    assert report["modes"] == 3 and report["scenes"] > 0 and payload["metric_version"] == "v1.1"
    assert report["score"]["oracle"] >= report["score"]["selected"]
    assert diagnose_modes.main([f"checkpoint={tmp_path / 'missing.pt'}", f"data_root={data}"]) == 2
    assert "checkpoint= must name a training checkpoint" in capsys.readouterr().err
