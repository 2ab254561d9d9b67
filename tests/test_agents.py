"""Agents: registry, sensor configs, NAVSIM Lightning checkpoint loading, inference, and short training runs."""

from __future__ import annotations

import pytest
import torch
from test_encoder import TINY, one_torch_thread  # noqa: F401 (autouse fixture)
from test_features import scene_loader, write_e2e_dataset

from e2e.agents import AGENT_REGISTRY, EgoStatusMLPAgent, TransfuserAgent, build_agent
from e2e.data import CacheOnlyDataset, build_feature_cache, collate
from e2e.checkpoints import CHECKPOINT_FORMAT, save_checkpoint
from navsim_io.scene import SensorConfig, Trajectory
from navsim_io.config import ConfigError

# NAVSIM's TransfuserModel submodules (docs/data_format.md) and a sample of full parameter names.
NAVSIM_TOP_LEVEL = {"_backbone", "_keyval_embedding", "_query_embedding", "_bev_downscale", "_status_encoding",
                    "_bev_semantic_head", "_tf_decoder", "_agent_head", "_trajectory_head"}
NAVSIM_NAMES = [
    "_backbone.image_encoder.conv1.weight", "_backbone.image_encoder.bn1.running_mean",
    "_backbone.image_encoder.layer4.0.conv2.weight", "_backbone.lidar_encoder.conv1.weight",
    "_backbone.transformers.0.pos_emb", "_backbone.transformers.3.blocks.1.attn.query.weight",
    "_backbone.transformers.2.blocks.0.attn.proj.bias", "_backbone.transformers.1.blocks.0.mlp.2.weight",
    "_backbone.transformers.0.blocks.1.ln2.weight", "_backbone.transformers.3.ln_f.bias",
    "_backbone.lidar_channel_to_img.3.weight", "_backbone.img_channel_to_lidar.0.bias", "_backbone.c5_conv.weight",
    "_backbone.up_conv5.weight", "_backbone.up_conv4.bias", "_keyval_embedding.weight", "_query_embedding.weight",
    "_bev_downscale.weight", "_status_encoding.bias", "_bev_semantic_head.0.weight", "_bev_semantic_head.2.bias",
    "_tf_decoder.layers.0.multihead_attn.in_proj_weight", "_tf_decoder.layers.0.linear2.weight",
    "_agent_head._mlp_states.0.weight", "_agent_head._mlp_states.2.bias", "_agent_head._mlp_label.0.weight",
    "_trajectory_head._mlp.0.weight", "_trajectory_head._mlp.2.bias",
]


def _lightning_checkpoint(agent: torch.nn.Module, seed: int = 7) -> dict:
    """What NAVSIM's AgentLightningModule saves: 'agent.'-prefixed weights plus Lightning's bookkeeping."""
    g = torch.Generator().manual_seed(seed)
    state = {f"agent.{k}": (torch.rand(v.shape, generator=g) if v.is_floating_point() else v.clone())
             for k, v in agent.state_dict().items()}
    return {"epoch": 19, "global_step": 32280, "pytorch-lightning_version": "2.2.1", "state_dict": state,
            "optimizer_states": [], "lr_schedulers": []}


def test_registry_and_sensor_configs():
    assert {"transfuser", "ltf", "ego_mlp"} <= set(AGENT_REGISTRY)
    tf, ltf = build_agent("transfuser", TINY), build_agent("ltf", {"agent": "ltf", **TINY})
    assert (tf.name(), ltf.name()) == ("transfuser", "ltf") and ltf.config["latent"]
    assert tf.get_sensor_config().get_sensors_at_iteration(3) == ["cam_f0", "cam_l0", "cam_r0", "lidar_pc"]
    assert tf.get_sensor_config().get_sensors_at_iteration(2) == []
    assert ltf.get_sensor_config().get_sensors_at_iteration(3) == ["cam_f0", "cam_l0", "cam_r0"]
    assert build_agent("ego_mlp").get_sensor_config() == SensorConfig.build_no_sensors()
    with pytest.raises(KeyError, match="unknown agent 'transfusr'"):
        build_agent("transfusr")
    with pytest.raises(ValueError, match="config is for agent 'ego_mlp'"):
        build_agent("transfuser", {"agent": "ego_mlp"})
    with pytest.raises(ConfigError, match="ego_mlp config: unknown config key 'hidden_dim'"):
        build_agent("ego_mlp", {"hidden_dim": 3})
    with pytest.raises(ValueError, match="latent=false"):
        build_agent("ltf", {"latent": False})


@pytest.mark.parametrize("latent", [False, True])
def test_navsim_lightning_checkpoint_lands_in_every_tensor(tmp_path, latent):
    agent = TransfuserAgent({**TINY, "latent": latent})
    names = set(agent.state_dict())
    assert {n.split(".")[1] for n in names} == NAVSIM_TOP_LEVEL and all(n.startswith("_transfuser_model.") for n in
                                                                         names)
    assert {f"_transfuser_model.{n}" for n in NAVSIM_NAMES} <= names
    assert ("_transfuser_model._backbone.lidar_latent" in names) == latent
    checkpoint = _lightning_checkpoint(agent)
    path = tmp_path / "navsim.ckpt"
    torch.save(checkpoint, path)
    fresh = TransfuserAgent({**TINY, "latent": latent, "checkpoint_path": str(path)})
    fresh.initialize()
    loaded = fresh.state_dict()
    assert len(loaded) == len(checkpoint["state_dict"])
    for key, value in checkpoint["state_dict"].items():
        assert torch.equal(loaded[key.removeprefix("agent.")], value), key

    # a checkpoint of another architecture never loads silently
    del checkpoint["state_dict"]["agent._transfuser_model._trajectory_head._mlp.2.bias"]
    torch.save(checkpoint, path)
    with pytest.raises(ValueError, match="1 missing"):
        TransfuserAgent({**TINY, "latent": latent, "checkpoint_path": str(path)}).initialize()
    wider = TransfuserAgent({**TINY, "latent": latent, "d_model": 64, "checkpoint_path": str(path)})
    with pytest.raises(ValueError, match="wrong-shaped"):
        wider.initialize()


def test_paper_setting_has_navsim_parameter_names():
    with torch.device("meta"):
        agent = TransfuserAgent({})
    names = set(agent.state_dict())
    assert {f"_transfuser_model.{n}" for n in NAVSIM_NAMES} <= names
    assert "_transfuser_model._backbone.image_encoder.layer3.5.bn2.weight" in names  # resnet34: 6 blocks in layer3


def test_ego_mlp_names_and_own_checkpoint_round_trip(tmp_path):
    agent = EgoStatusMLPAgent()
    assert [n for n, _ in agent.named_parameters()] == [f"_mlp.{i}.{p}" for i in (0, 2, 4, 6)
                                                        for p in ("weight", "bias")]
    assert agent._mlp[0].out_features == 512
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "model": agent.state_dict()})
    restored = EgoStatusMLPAgent({"checkpoint_path": str(path)})
    restored.initialize()
    assert all(torch.equal(a, b) for a, b in zip(agent.state_dict().values(), restored.state_dict().values()))


def _train(agent, batch, steps: int, lr: float) -> list[float]:
    torch.manual_seed(0)
    optimizer = agent.get_optimizers()
    for group in optimizer.param_groups:
        group["lr"] = lr
    agent.train()
    losses = []
    for _ in range(steps):
        features, targets = batch
        loss = agent.compute_loss(features, targets, agent.forward(features))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    return losses


@pytest.fixture(scope="module")
def fixture_paths(tmp_path_factory):
    return write_e2e_dataset(tmp_path_factory.mktemp("agents_data"), num_frames=16)


def test_transfuser_trains_on_the_fixture_and_plans(fixture_paths, tmp_path):
    torch.manual_seed(0)
    agent = TransfuserAgent(TINY)
    loader = scene_loader(fixture_paths, agent.get_sensor_config())
    features, targets = agent.get_feature_builders(), agent.get_target_builders()
    build_feature_cache(loader, features, targets, tmp_path / "cache", progress=False)
    dataset = CacheOnlyDataset(tmp_path / "cache", features, targets)
    batch = collate([dataset[i] for i in range(len(dataset))])
    losses = _train(agent, batch, steps=40, lr=3e-3)
    assert losses[-1] < 0.5 * losses[0], losses  # 97.3 -> 35.5 when this test was written

    trajectory = agent.compute_trajectory(loader.get_agent_input_from_token(loader.tokens[0]))
    assert isinstance(trajectory, Trajectory) and trajectory.poses.shape == (8, 3)
    assert not agent.training


def test_ego_mlp_trains_and_plans_without_sensors(fixture_paths, tmp_path):
    torch.manual_seed(0)
    agent = EgoStatusMLPAgent({"hidden_layer_dim": 64})
    loader = scene_loader(fixture_paths, agent.get_sensor_config())
    build_feature_cache(loader, agent.get_feature_builders(), agent.get_target_builders(), tmp_path / "c",
                        progress=False)
    dataset = CacheOnlyDataset(tmp_path / "c", agent.get_feature_builders(), agent.get_target_builders())
    batch = collate([dataset[i] for i in range(len(dataset))])
    losses = _train(agent, batch, steps=60, lr=3e-3)
    assert losses[-1] < 0.2 * losses[0], losses
    trajectory = agent.compute_trajectory(loader.get_agent_input_from_token(loader.tokens[0]))
    assert trajectory.poses.shape == (8, 3)


def test_config_files_build_their_agents():
    from pathlib import Path

    from e2e.agents.transfuser.model import transfuser_config
    from navsim_io.config import load_config

    configs = Path(__file__).resolve().parents[1] / "configs"
    paper = load_config(configs / "transfuser.yaml")
    assert {k: v for k, v in paper.items() if k not in ("agent", "checkpoint_path")} == transfuser_config()
    with torch.device("meta"):
        for name, latent in (("transfuser", False), ("ltf", True), ("transfuser_cpu", False)):
            config = load_config(configs / f"{name}.yaml")
            agent = build_agent(config["agent"], config)
            assert agent.config["latent"] == latent
    cpu = load_config(configs / "transfuser_cpu.yaml")
    assert (cpu["camera_width"], cpu["d_model"], cpu["pixels_per_meter"]) == (512, 128, 4.0)
    ego = load_config(configs / "ego_mlp.yaml")
    assert build_agent(ego["agent"], ego).config == {"hidden_layer_dim": 512, "lr": 1e-4, "num_poses": 8}
