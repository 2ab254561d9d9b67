"""DeMoE2EAgent: encoder + planner wiring, loss terms, config checks, registry, optimiser groups (tiny sizes)."""

import pytest
import torch

from e2e.agents import build_agent
from e2e.agents.demo.agent import DeMoE2EAgent, planning_errors
from test_encoder import one_torch_thread  # noqa: F401 (autouse fixture)
from navsim_io.config import ConfigError

ENCODER = {"camera_width": 128, "camera_height": 32, "pixels_per_meter": 1.0, "backbone_channels": [8, 8, 16, 16],
           "backbone_stem_width": 8, "backbone_depths": [1, 1, 1, 1], "n_head": 2, "d_model": 32, "tf_d_ffn": 64,
           "tf_num_head": 4, "tf_num_layers": 1, "bev_features_channels": 16, "bev_pixel_width": 64,
           "bev_pixel_height": 32, "bev_pixel_size": 1.0}
PLANNER = {"d_model": 32, "num_modes": 3, "num_heads": 4, "ffn_dim": 64, "state_cross_layers": 1,
           "state_mamba_layers": 1, "mode_cross_layers": 1, "mode_self_layers": 1, "hybrid_layers": 2,
           "deform_heads": 4, "deform_points": 2, "d_state": 4, "bev_channels": 16}
CONFIG = {"agent": "demo_e2e", "encoder": ENCODER, "planner": PLANNER,
          "loss": {"bev_weight": 2.0, "agent_weight": 0.5, "final_weight": 3.0}}


def _batch(b=2):
    g = torch.Generator().manual_seed(0)
    features = {"camera_feature": torch.rand(b, 3, 32, 128, generator=g), "lidar_feature": torch.rand(b, 1, 64, 64),
                "status_feature": torch.rand(b, 8, generator=g)}
    labels = torch.zeros(b, 30, dtype=torch.bool)
    labels[:, :3] = True
    targets = {"trajectory": torch.cumsum(torch.rand(b, 8, 3, generator=g), 1),
               "agent_states": torch.rand(b, 30, 5, generator=g) * 10, "agent_labels": labels,
               "bev_semantic_map": torch.randint(0, 7, (b, 32, 64), generator=g)}
    return features, targets


def test_forward_and_loss_terms():
    torch.manual_seed(0)
    agent = build_agent("demo_e2e", CONFIG)
    assert isinstance(agent, DeMoE2EAgent) and agent.name() == "demo_e2e"
    features, targets = _batch()
    out = agent(features)
    assert out["trajectory"].shape == (2, 8, 3) and out["mode_trajectories"].shape == (2, 3, 8, 3)
    assert out["bev_semantic_map"].shape == (2, 7, 32, 64) and out["agent_states"].shape == (2, 30, 5)
    terms = agent.compute_loss_terms(features, targets, out)
    assert terms["plan_ade"].item() == pytest.approx(planning_errors(out["trajectory"], targets["trajectory"])
                                                     ["plan_ade"].item())
    expected = (2.0 * terms["bev_semantic"] + 0.5 * (terms["agent_class"] + terms["agent_box"]) + terms["ts"]
                + terms["mode_reg"] + terms["mode_cls"] + 3.0 * (terms["final_reg"] + terms["final_cls"]))
    assert terms["loss"].item() == pytest.approx(expected.item(), rel=1e-5)
    terms["loss"].backward()
    planner_grads = [p.grad for p in agent._planner.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in planner_grads)
    assert agent._transfuser_model._backbone.c5_conv.weight.grad.abs().sum() > 0  # the planner trains the encoder


def test_planning_errors_of_the_driven_trajectory():
    target = torch.zeros(2, 8, 3)
    plan = torch.zeros(2, 8, 3)
    plan[0, :, 0] = 3.0  # 3 m ahead at every pose
    plan[1, -1, :2] = torch.tensor([6.0, 8.0])  # only the last pose off, by 10 m
    plan[..., 2] = 1.0  # heading does not count
    modes = torch.stack([plan, torch.full_like(plan, 100.0), plan + 0.5], dim=1)  # (2, 3, 8, 3)
    modes[1, 2] = 0.0  # sample 1: a perfect mode that the plan did not pick
    errors = planning_errors(plan, target, modes)
    assert errors["plan_ade"].item() == pytest.approx((3.0 + 10.0 / 8) / 2)
    assert errors["plan_fde"].item() == pytest.approx((3.0 + 10.0) / 2)
    assert errors["min_ade"].item() == pytest.approx((3.0 + 0.0) / 2)
    assert set(planning_errors(plan, target)) == {"plan_ade", "plan_fde"}


def test_optimizer_skips_the_unused_transfuser_head_and_decays_only_matrices():
    agent = DeMoE2EAgent({**CONFIG, "lr": 3e-4, "weight_decay": 0.01})
    optimizer = agent.get_optimizers()
    decay, no_decay = optimizer.param_groups
    assert decay["weight_decay"] == 0.01 and no_decay["weight_decay"] == 0.0 and decay["lr"] == 3e-4
    in_optimizer = {id(p) for g in optimizer.param_groups for p in g["params"]}
    head = list(agent._transfuser_model._trajectory_head.parameters())
    assert not any(id(p) in in_optimizer for p in head)
    assert len(in_optimizer) == sum(1 for p in agent.parameters() if p.requires_grad)
    a_logs = {id(m.forward_ssm.A_log) for m in agent._planner.state_mamba.mixers}
    assert a_logs <= {id(p) for p in no_decay["params"]}
    assert all(p.ndim >= 2 for p in decay["params"])


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="demo_e2e config: unknown config key 'planer'"):
        DeMoE2EAgent({**CONFIG, "planer": {}})
    with pytest.raises(ValueError, match="planner.d_model = 64 must equal encoder.d_model = 32"):
        DeMoE2EAgent({**CONFIG, "planner": {**PLANNER, "d_model": 64}})
    with pytest.raises(ValueError, match="'mode_wieght'"):
        DeMoE2EAgent({**CONFIG, "loss": {"mode_wieght": 1.0}})


def test_trains_on_the_dataset_fixture_and_plans(tmp_path):
    from test_features import scene_loader, write_e2e_dataset

    from e2e.data import CacheOnlyDataset, build_feature_cache, collate
    from navsim_io.scene import Trajectory

    torch.manual_seed(0)
    agent = DeMoE2EAgent({**CONFIG, "lr": 3e-3})
    paths = write_e2e_dataset(tmp_path / "data", num_frames=16)
    loader = scene_loader(paths, agent.get_sensor_config())
    features, targets = agent.get_feature_builders(), agent.get_target_builders()
    build_feature_cache(loader, features, targets, tmp_path / "cache", progress=False)
    dataset = CacheOnlyDataset(tmp_path / "cache", features, targets)
    batch_features, batch_targets = collate([dataset[i] for i in range(len(dataset))])
    optimizer = agent.get_optimizers()
    agent.train()
    losses = []
    for _ in range(25):
        loss = agent.compute_loss(batch_features, batch_targets, agent(batch_features))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert sum(losses[-3:]) / 3 < 0.6 * losses[0], losses
    trajectory = agent.compute_trajectory(loader.get_agent_input_from_token(loader.tokens[0]))
    assert isinstance(trajectory, Trajectory) and trajectory.poses.shape == (8, 3)


def test_config_files_build_their_agents():
    from pathlib import Path

    from navsim_io.config import load_config

    configs = Path(__file__).resolve().parents[1] / "configs"
    for name, modes, width in (("demo_e2e", 20, 256), ("demo_e2e_cpu", 8, 64)):
        config = load_config(configs / f"{name}.yaml")  # the whole YAML, train section included
        train = config["train"]
        with torch.device("meta"):
            agent = build_agent(config["agent"], config)
        planner = agent.config["planner"]
        assert (planner["num_modes"], planner["num_poses"], planner["d_model"]) == (modes, 8, width)
        # the paper's planner samples the BEV map; the CPU recipe leaves that out (chosen on navval)
        assert hasattr(agent._planner.hybrid[0], "deform") == (name == "demo_e2e")
        assert isinstance(train["batch_size"], int)
    paper = load_config(configs / "demo_e2e.yaml")
    assert (paper["lr"], paper["weight_decay"], paper["train"]["batch_size"], paper["train"]["epochs"]) == \
        (1e-4, 1e-4, 16, 100)
    assert paper["encoder"]["camera_width"] == 1024 and paper["encoder"]["pixels_per_meter"] == 4.0
