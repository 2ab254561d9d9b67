"""The main job end to end at a tiny size: synthetic data -> features -> DeMo-E2E++ + ego-MLP training -> PDM score
of every agent next to the rule-based baselines -> comparison table; and a rerun reuses every finished step."""

import json

import pytest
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
