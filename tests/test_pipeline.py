"""The commands' shared plumbing (navsim_io.dataset), the agent registry as the tools use it, dataset-keyed metric
caches, checkpoints scored without an agent config, and AbstractAgent.predict (tiny sizes)."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_demo_agent import CONFIG as DEMO_TINY  # tiny encoder + planner sizes
from test_encoder import one_torch_thread  # noqa: F401 (autouse fixture)

from e2e.agents import EgoStatusMLPAgent, agent_section, build_agent
from e2e.checkpoints import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, save_checkpoint
from navsim_io.paths import DatasetPaths
from navsim_io.pdm.metric_cache import MetricCache, MetricCacheDatasetError, load_world, save_world
from e2e.data import feature_cache_root
from navsim_io.dataset import dataset_id, merged_sensor_config
from navsim_io.pdm.cache_builder import cache_root
from navsim_io.pdm.outputs import drop_stale_results
from navsim_io.scene import SensorConfig
from tests.eval_world_fixtures import straight_world, write_straight_dataset

REPO = Path(__file__).resolve().parents[1]


def _eval_cli():
    return importlib.import_module("tools.eval_navsim")


def _python(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stderr
    return done.stdout


def _checkpoint(path: Path, agent) -> Path:
    """A checkpoint as e2e.training.fit writes it (format, agent name, registry config, weights)."""
    save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "agent": agent.name(),
                           "agent_config": {"agent": agent.name(), **agent.config}, "model": agent.state_dict()})
    return path


# --------------------------------------------------------------------------------------------------- registry


def test_importing_the_registry_registers_every_model_where_it_is_defined():
    out = _python(
        "from e2e.agents import AGENT_REGISTRY, build_agent\n"
        "try:\n"
        "    build_agent('demo_e2e', {'planer': {}})\n"
        "except ValueError as exc:\n"
        "    print(exc)\n"
        "print(sorted(AGENT_REGISTRY))\n")
    assert "demo_e2e config: unknown config key 'planer'" in out  # it reached the DeMo agent's own config check
    assert "['demo_e2e', 'ego_mlp', 'ltf', 'transfuser']" in out


def test_tools_share_the_pipeline_module_not_each_other():
    out = _python(
        "import sys\n"
        "import tools.train_e2e\n"
        "print('tools.eval_navsim' in sys.modules, 'navsim_io.dataset' in sys.modules)\n")
    assert out.split() == ["False", "True"]


def test_pipeline_is_torch_free():
    assert _python("import sys, navsim_io.dataset\nprint('torch' in sys.modules)\n").strip() == "False"


def test_agent_section_of_an_agent_yaml_and_of_a_saved_config():
    assert agent_section({"agent": "demo_e2e", "lr": 1e-3, "train": {"epochs": 4}}) == {"agent": "demo_e2e",
                                                                                       "lr": 1e-3}
    saved = {"name": "run", "agent": {"agent": "ego_mlp", "hidden_layer_dim": 16}, "train": {"epochs": 1}}
    assert agent_section(saved) == {"agent": "ego_mlp", "hidden_layer_dim": 16}
    with pytest.raises(ValueError, match="x.yaml: needs a top-level 'agent'"):
        agent_section({"lr": 1.0}, "x.yaml")


# ------------------------------------------------------------------------------------ eval_navsim checkpoints


def test_eval_scores_a_checkpoint_without_agent_config(tmp_path, capsys):
    write_straight_dataset(tmp_path / "data")
    torch.manual_seed(0)
    agent = EgoStatusMLPAgent({"hidden_layer_dim": 16})  # not the default size: only the saved config fits it
    ckpt = _checkpoint(tmp_path / "last.pt", agent)
    common = [f"data_root={tmp_path / 'data'}", f"exp_root={tmp_path / 'exp'}", "progress=false"]
    cli = _eval_cli()
    assert cli.main(["agent=ego_mlp", f"checkpoint={ckpt}", f"out={tmp_path / 'run'}", *common]) == 0
    stamp = json.loads((tmp_path / "run" / "pdm_score.json").read_text())
    assert stamp["counts"]["tokens"] == 4 and stamp["counts"]["valid"] == 4
    first = (tmp_path / "run" / "pdm_score.csv").read_text()
    assert "0 resumed" in capsys.readouterr().out
    # Training went on: the same checkpoint path now holds other weights -> rescored, never resumed.
    torch.manual_seed(1)
    _checkpoint(ckpt, EgoStatusMLPAgent({"hidden_layer_dim": 16, "num_poses": 8}))
    assert cli.main(["agent=ego_mlp", f"checkpoint={ckpt}", f"out={tmp_path / 'run'}", *common]) == 0
    out = capsys.readouterr().out
    assert "result files of other weights or another dataset" in out and "0 resumed" in out
    assert (tmp_path / "run" / "pdm_score.csv").read_text() != first
    assert cli.main(["agent=ego_mlp", f"checkpoint={ckpt}", f"out={tmp_path / 'run'}", *common]) == 0
    assert "4 resumed" in capsys.readouterr().out  # unchanged weights: resumed as before
    assert cli.main(["agent=transfuser", f"checkpoint={ckpt}", *common]) == 2
    assert "holds agent 'ego_mlp', not agent=transfuser" in capsys.readouterr().err


def test_checkpoint_alone_scores_the_checkpoints_agent_and_a_weights_only_file_asks_for_its_config(tmp_path,
                                                                                                   capsys):
    write_straight_dataset(tmp_path / "data")
    torch.manual_seed(0)
    agent = EgoStatusMLPAgent({"hidden_layer_dim": 16})
    ckpt = _checkpoint(tmp_path / "best.pt", agent)
    common = [f"data_root={tmp_path / 'data'}", f"exp_root={tmp_path / 'exp'}", "progress=false"]
    cli = _eval_cli()
    # no agent= given: the checkpoint's agent is scored (the default agent does not get in the way)
    assert cli.main([f"checkpoint={ckpt}", f"out={tmp_path / 'run'}", *common]) == 0
    assert "agent=ego_mlp (from" in capsys.readouterr().out
    stamp = json.loads((tmp_path / "run" / "pdm_score.json").read_text())
    assert stamp["identity"]["agent"] == "ego_mlp" and stamp["config"]["agent"] == "ego_mlp"
    assert stamp["counts"]["valid"] == 4
    # an explicit agent= that contradicts the checkpoint stays an error, naming both
    assert cli.main(["agent=constant_velocity", f"checkpoint={ckpt}", *common]) == 2
    assert "holds agent 'ego_mlp', not agent=constant_velocity" in capsys.readouterr().err
    # a NAVSIM Lightning .ckpt holds only weights: the error says agent_config= is needed
    lightning = tmp_path / "navsim.ckpt"
    torch.save({"state_dict": {f"agent.{k}": v for k, v in agent.state_dict().items()}}, lightning)
    assert cli.main(["agent=ego_mlp", f"checkpoint={lightning}", *common]) == 2
    err = capsys.readouterr().err
    assert str(lightning) in err and "agent_config=configs/<agent>.yaml" in err and "Lightning" in err
    config = tmp_path / "ego.yaml"
    config.write_text(json.dumps({"agent": "ego_mlp", "hidden_layer_dim": 16}))
    assert cli.main([f"agent_config={config}", f"checkpoint={lightning}", f"out={tmp_path / 'l'}", *common]) == 0
    assert json.loads((tmp_path / "l" / "pdm_score.json").read_text())["identity"]["agent"] == "ego_mlp"


def test_make_agent_from_checkpoint_or_from_a_training_config(tmp_path):
    from e2e import agent_factory as cli

    torch.manual_seed(0)
    demo = build_agent("demo_e2e", DEMO_TINY)
    ckpt = _checkpoint(tmp_path / "demo.pt", demo)
    restored = cli.make_agent("demo_e2e", str(ckpt))
    assert restored.config["planner"]["num_modes"] == 3
    assert all(torch.equal(a, b) for a, b in zip(demo.state_dict().values(), restored.state_dict().values()))
    # a full training YAML (agent keys + train: section) as agent_config, weights from checkpoint=
    with torch.device("meta"):
        from_yaml = cli.make_agent("demo_e2e", None, str(REPO / "configs" / "demo_e2e_cpu.yaml"))
    assert from_yaml.config["planner"]["num_modes"] == 8
    config_yaml = tmp_path / "config.yaml"  # a run's saved config.yaml: its agent: mapping
    config_yaml.write_text(json.dumps({"name": "r", "agent": DEMO_TINY, "train": {"epochs": 1}}))
    agent = cli.make_agent("demo_e2e", str(ckpt), str(config_yaml))
    agent.initialize()
    assert all(torch.equal(a, b) for a, b in zip(demo.state_dict().values(), agent.state_dict().values()))
    ltf = build_agent("ltf", {**DEMO_TINY["encoder"], "latent": True})
    assert cli.make_agent("ltf", str(_checkpoint(tmp_path / "ltf.pt", ltf))).name() == "ltf"


# ------------------------------------------------------------------------------------- dataset-keyed caches


def test_default_caches_are_keyed_by_one_dataset_id(tmp_path):
    a, b = tmp_path / "a" / "data", tmp_path / "b" / "data"  # same folder name, different datasets
    cfg = {"split": "navtest", "metric": "v1.1", "metric_cache": None}
    pa, pb = (DatasetPaths.resolve("navtest", data_root=r, exp_root=tmp_path / "exp") for r in (a, b))
    assert dataset_id(a) != dataset_id(b) and dataset_id(a).startswith("data-")
    assert cache_root(cfg, pa) != cache_root(cfg, pb)
    assert cache_root(cfg, pa).parent.name == feature_cache_root(pa).name == dataset_id(a)
    assert cache_root(cfg, pa).name == "navtest_v1.1"
    a.mkdir(parents=True)
    before = dataset_id(a)
    (a / "synthetic_dataset.json").write_text(json.dumps({"preset": {"name": "tiny"}, "seed": 0}))
    assert dataset_id(a) != before  # regenerated with another preset at the same path: another dataset
    assert cache_root({**cfg, "metric_cache": str(tmp_path / "mine")}, pa) == tmp_path / "mine"


def test_metric_cache_refuses_entries_of_another_dataset(tmp_path):
    world = straight_world(token="tok")
    save_world(tmp_path / "log" / "tok.npz", world, "log", dataset="data-aaaa")
    assert load_world(tmp_path / "log" / "tok.npz", dataset="data-aaaa").token == "tok"
    hint = "python tools/eval_navsim.py mode=cache metric_cache=x force_cache=true"
    cache = MetricCache(tmp_path, rebuild_hint=hint, metric="v1.1", dataset="data-bbbb")
    with pytest.raises(MetricCacheDatasetError, match="built from dataset data-aaaa, not data-bbbb") as info:
        cache.load("tok")
    assert hint in str(info.value) and "tok.npz" in str(info.value)
    with pytest.raises(MetricCacheDatasetError):
        cache.is_current("tok")  # a build must not silently overwrite it
    assert MetricCache(tmp_path, dataset="data-aaaa").is_current("tok")
    assert MetricCache(tmp_path).load("tok").token == "tok"  # no dataset given: any entry


def test_two_datasets_with_the_same_tokens_never_share_worlds(tmp_path, capsys):
    first = write_straight_dataset(tmp_path / "a" / "data", start_x=-40.0)
    second = write_straight_dataset(tmp_path / "b" / "data", start_x=-30.0)
    assert [f["token"] for f in first] == [f["token"] for f in second]
    cli = _eval_cli()
    common = ["agent=constant_velocity", f"exp_root={tmp_path / 'exp'}", "progress=false"]
    for name in ("a", "b"):
        assert cli.main([*common, f"data_root={tmp_path / name / 'data'}", f"out={tmp_path / name / 'run'}"]) == 0
        assert "4 built, 0 reused, 0 failed" in capsys.readouterr().out  # b does not reuse a's worlds
    shared = tmp_path / "shared_cache"
    assert cli.main([*common, f"data_root={tmp_path / 'a' / 'data'}", f"metric_cache={shared}",
                     f"out={tmp_path / 'a' / 'run2'}"]) == 0
    capsys.readouterr()
    assert cli.main([*common, f"data_root={tmp_path / 'b' / 'data'}", f"metric_cache={shared}",
                     f"out={tmp_path / 'b' / 'run2'}"]) == 1
    err = capsys.readouterr().err
    assert f"not {dataset_id(tmp_path / 'b' / 'data')}" in err
    assert f"mode=cache split=navtest metric=v1.1 metric_cache={shared} force_cache=true" in err


def test_drop_stale_results_keeps_rows_of_the_same_key_only(tmp_path):
    run = tmp_path / "run"
    drop_stale_results(run, {"dataset": "a", "weights": None})
    (run / "pdm_score.rows.csv").write_text("token\n")
    (run / "pdm_score.states").mkdir()  # v2's simulated states
    (run / "pdm_score.states" / "t.npy").write_bytes(b"")
    (run / "shard_0_of_2.csv").write_text("")
    (run / "notes.txt").write_text("mine")
    drop_stale_results(run, {"dataset": "a", "weights": None})
    assert (run / "pdm_score.rows.csv").is_file() and (run / "pdm_score.states").is_dir()
    drop_stale_results(run, {"dataset": "b", "weights": None})
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt", "results_key.json"]


def test_merged_sensor_config_is_the_union():
    a = SensorConfig(cam_f0=[3], cam_l0=False, cam_l1=False, cam_l2=False, cam_r0=[2], cam_r1=False,
                     cam_r2=False, cam_b0=True, lidar_pc=False)
    b = SensorConfig(cam_f0=[1, 3], cam_l0=[3], cam_l1=False, cam_l2=False, cam_r0=False, cam_r1=False,
                     cam_r2=False, cam_b0=[0], lidar_pc=False)
    merged = merged_sensor_config([a, b])
    assert (merged.cam_f0, merged.cam_l0, merged.cam_r0, merged.cam_b0, merged.lidar_pc) == \
        ([1, 3], [3], [2], True, False)


# ------------------------------------------------------------------------------------------------ predict


def test_predict_gives_every_mode_and_compute_trajectory_and_render_use_it(tmp_path):
    from test_features import scene_loader, write_e2e_dataset

    from e2e.render import predict_plan

    torch.manual_seed(0)
    agent = build_agent("demo_e2e", DEMO_TINY)
    loader = scene_loader(write_e2e_dataset(tmp_path / "data", num_frames=14), agent.get_sensor_config())
    agent_input = loader.get_agent_input_from_token(loader.tokens[0])
    agent.train()
    out = agent.predict(agent_input)
    assert not agent.training
    assert out["trajectory"].shape == (8, 3) and out["mode_trajectories"].shape == (3, 8, 3)
    assert out["mode_scores"].shape == (3,) and out["trajectory"].device.type == "cpu"
    best = out["mode_trajectories"][out["mode_scores"].argmax()]
    np.testing.assert_allclose(out["trajectory"].numpy(), best.numpy(), atol=1e-6)
    np.testing.assert_allclose(agent.compute_trajectory(agent_input).poses, out["trajectory"].numpy(), atol=1e-6)
    plan = predict_plan(agent, agent_input)
    np.testing.assert_allclose(plan.modes, out["mode_trajectories"].numpy(), atol=1e-6)
    np.testing.assert_allclose(plan.scores, out["mode_scores"].numpy(), atol=1e-6)
