"""The main job end to end at a tiny size: synthetic data -> features -> DeMo-E2E++ + ego-MLP training -> PDM score
of every agent next to the rule-based baselines -> comparison table; and a rerun reuses every finished step."""

import json

import pytest
import torch
import yaml

from test_demo_agent import ENCODER, PLANNER
from test_encoder import one_torch_thread  # noqa: F401 (autouse fixture)
from tools import train_e2e
from navsim_io.synthetic import generate_dataset, get_preset


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("main_job")
    data = root / "data"
    generate_dataset(data, get_preset("tiny"), seed=0, workers=1, progress=False)
    config = root / "tiny_demo.yaml"
    config.write_text(yaml.safe_dump({"agent": "demo_e2e", "encoder": ENCODER, "planner": PLANNER,
                                      "train": {"epochs": 1, "batch_size": 4}}))
    return root, data, config


def _run(root, data, config, capsys, monkeypatch):
    monkeypatch.setenv("DEMO_E2E_DATA", str(data))  # the embedded default, pointed at the tiny dataset
    code = train_e2e.main([f"config={config}", f"exp_root={root / 'exp'}", "name=tiny", "workers=1",
                           "progress=false", "baselines.ego_mlp.train.epochs=1",
                           "baselines.ego_mlp.train.batch_size=8"])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def test_main_job_scores_every_agent_and_reuses_finished_work(tiny_world, capsys, monkeypatch):
    root, data, config = tiny_world
    code, out = _run(root, data, config, capsys, monkeypatch)
    assert code == 0, out[-2000:]
    run_dir = root / "exp" / "tiny"
    table = json.loads((run_dir / "comparison.json").read_text())
    assert set(table["agents"]) == {"demo_e2e", "transfuser", "ego_mlp", "constant_velocity", "stand_still"}
    for agent, entry in table["agents"].items():
        assert (run_dir / "eval" / agent / "pdm_score.csv").is_file()
        assert 0.0 <= entry["average"]["score"] <= 1.0, (agent, entry)
    assert (run_dir / "checkpoints" / "last.pt").is_file() and (run_dir / "renders" / "report.png").is_file()
    first = (run_dir / "comparison.txt").read_text()
    # The rerun finds every step done: same table, no new training.
    code, out = _run(root, data, config, capsys, monkeypatch)
    assert code == 0, out[-2000:]
    assert (run_dir / "comparison.txt").read_text() == first


def test_protocol_over_seeds_with_an_anchored_pdm_aware_planner(tiny_world, tmp_path, capsys, monkeypatch):
    """tools/bench_planners.py: the main job per seed (anchors fitted and PDM-scored on the training scenes, the
    PDM head refitted on the final modes), then mean ± std over seeds on the validation and test splits and the
    paired difference to the matched TransFuser."""
    from tools import bench_planners

    _, data, _ = tiny_world
    config = tmp_path / "anchored.yaml"
    config.write_text(yaml.safe_dump({"agent": "demo_e2e", "encoder": ENCODER,
                                      "planner": {**PLANNER, "mode_anchors": True, "pdm_scoring": "v1.1",
                                                  "pdm_refit_epochs": 2},
                                      "train": {"epochs": 1, "batch_size": 4, "monitor": "val_pdms",
                                                "monitor_mode": "max"}}))
    monkeypatch.setenv("DEMO_E2E_DATA", str(data))
    code = bench_planners.main(["seeds=0,1", f"config={config}", f"exp_root={tmp_path / 'exp'}", "name=proto",
                                "workers=1", "progress=false", "render.count=0", "resamples=200",
                                "baselines.ego_mlp.train.epochs=1", "baselines.ego_mlp.train.batch_size=8",
                                "baselines.constant_velocity=false"])
    captured = capsys.readouterr()
    assert code == 0, (captured.out + captured.err)[-3000:]
    report = json.loads((tmp_path / "exp" / "proto_protocol" / "protocol.json").read_text())
    assert report["seeds"] == [0, 1] and set(report["splits"]) == {"val", "test"}
    for split in report["splits"].values():
        assert set(split["summary"]) == {"demo_e2e", "transfuser", "ego_mlp", "stand_still"}
        assert split["seeds"]["demo_e2e"] == 2 and split["reference"] == "transfuser"
        diff = split["differences"]["demo_e2e"]
        assert diff["low"] <= diff["mean"] <= diff["high"]
    seed1 = tmp_path / "exp" / "proto_seed1"
    epochs = (seed1 / "logs" / "epochs.csv").read_text()
    assert "val_pdms" in epochs and (seed1 / "curves.png").is_file()
    state = torch.load(seed1 / "checkpoints" / "last.pt", weights_only=True)
    anchors = state["model"]["_planner.anchors"]
    assert anchors.shape == (PLANNER["num_modes"], 8, 3) and anchors.abs().sum() > 0  # fitted, not the zeros
    refit = torch.load(seed1 / "checkpoints" / "refit.pt", weights_only=True)["pdm_refit"]
    assert refit["source"]["epochs"] == 2 and refit["source"]["checkpoint"] == "best.pt" and refit["scenes"] > 0
    assert "PDM-head refit of best.pt: 2 epochs" in captured.out
    mlp_seeds = {yaml.safe_load((tmp_path / "exp" / f"proto_seed{s}" / "baselines" / "ego_mlp" / "config.yaml")
                                .read_text())["train"]["seed"] for s in (0, 1)}
    assert mlp_seeds == {0, 1}  # the baselines follow the seed
