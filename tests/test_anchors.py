"""The trajectory vocabulary (e2e.anchors), the anchors' PDM targets (navsim_io.pdm.vocabulary,
e2e.pdm_targets) and how the anchored planner learns and selects with them."""

import numpy as np
import pytest
import torch

from eval_world_fixtures import straight_poses, straight_world
from e2e.agents import agent_from_checkpoint, build_agent
from e2e.agents.demo.losses import planner_loss, winner_take_all_loss
from e2e.pdm_targets import ModeScorer, WithAnchorScores, WithSceneIndex, load_or_score, scores_path
from e2e.anchors import anchor_distances, fit_anchors
from e2e.checkpoints import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, save_checkpoint
from navsim_io.pdm.metric_cache import MetricCache, save_world
from navsim_io.pdm.scorer import score_proposals
from navsim_io.pdm.vocabulary import VOCABULARY_COLUMNS, score_vocabulary
from test_demo_agent import CONFIG, _batch


def _three_manoeuvres(n_per: int = 20, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Trajectories around three known means (stop, straight at 5 m/s, a left arc) with small noise."""
    rng = np.random.default_rng(seed)
    t = 0.5 * np.arange(1, 9)
    means = np.zeros((3, 8, 3))
    means[1, :, 0] = 5.0 * t
    means[2, :, 0], means[2, :, 1], means[2, :, 2] = 3.0 * t, 0.4 * t ** 2, 0.2 * t
    noise = rng.normal(0, 0.05, size=(3, n_per, 8, 3))
    return (means[:, None] + noise).reshape(-1, 8, 3), means


def test_kmeans_finds_the_three_manoeuvres_in_a_fixed_order():
    trajectories, means = _three_manoeuvres()
    anchors = fit_anchors(trajectories, 3, seed=0)
    assert anchors.shape == (3, 8, 3) and anchors.dtype == np.float32
    # sorted by final x: stop (0 m), the arc (12 m), straight (20 m)
    expected = means[[0, 2, 1]]
    assert np.abs(anchors - expected).max() < 0.05
    assert np.all(np.diff(anchors[:, -1, 0]) > 0)


def test_anchors_are_deterministic_for_a_seed():
    trajectories, _ = _three_manoeuvres(seed=1)
    a = fit_anchors(trajectories, 5, seed=3)
    assert np.array_equal(a, fit_anchors(trajectories, 5, seed=3))
    assert len({tuple(x) for x in a.reshape(5, -1).round(4)}) == 5  # no empty / duplicate cluster


def test_fit_anchors_refuses_bad_input():
    with pytest.raises(ValueError, match="cannot fit 4 anchors to 3"):
        fit_anchors(np.zeros((3, 8, 3)), 4, seed=0)
    bad = np.zeros((5, 8, 3))
    bad[2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_anchors(bad, 2, seed=0)


def test_anchor_distances_is_the_mean_xy_distance():
    anchors = np.zeros((2, 8, 3))
    anchors[1, :, 1] = 3.0
    trajectory = np.zeros((1, 8, 3))
    trajectory[0, :, 0] = 4.0
    trajectory[0, :, 2] = 9.0  # heading does not count
    assert np.allclose(anchor_distances(anchors, trajectory), [[4.0, 5.0]])


ANCHORED = {**CONFIG, "planner": {**CONFIG["planner"], "mode_anchors": True, "pdm_scoring": "v1.1",
                                   "pdm_targets": "anchors"}}


def _anchored_agent(seed: int = 0):
    torch.manual_seed(seed)
    agent = build_agent("demo_e2e", ANCHORED)
    anchors = torch.zeros(3, 8, 3)
    anchors[1, :, 0] = torch.arange(1, 9) * 2.5
    anchors[2, :, 0] = torch.arange(1, 9) * 5.0
    agent.set_anchors(anchors)
    return agent, anchors


def test_anchors_travel_with_the_checkpoint(tmp_path):
    agent, anchors = _anchored_agent()
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "epoch": 0, "step": 0,
                           "agent": "demo_e2e", "agent_config": agent.config, "model": agent.state_dict()})
    loaded = agent_from_checkpoint(path)
    assert torch.equal(loaded._planner.anchors, anchors)
    assert agent.training_request() == {"num_anchors": 3, "pdm_metric": "v1.1", "pdm_targets": "anchors",
                                       "pdm_refit_epochs": 0}
    with pytest.raises(ValueError, match="anchors of shape"):
        agent.set_anchors(torch.zeros(4, 8, 3))


def test_the_winner_is_the_nearest_anchor_in_every_layer():
    anchors = torch.zeros(3, 8, 3)
    anchors[1, :, 0] = 10.0
    anchors[2, :, 0] = 20.0
    target = torch.zeros(1, 8, 3)
    target[..., 0] = 11.0  # nearest anchor: 1
    modes = anchors[None].clone()
    modes[0, 2, :, 0] = 11.0  # mode 2 lies on the target, but its anchor is far: not the winner
    out = winner_take_all_loss(modes, torch.zeros(1, 3), target, anchors=anchors)
    assert out["best"].tolist() == [1]
    assert out["reg"].item() == pytest.approx(torch.nn.functional.smooth_l1_loss(modes[0, 1], target[0]).item())
    # the anchor term pulls the non-winners (0 and 2) to their anchors: mode 2 is 9 m off in x at every pose
    assert out["anchor"].item() == pytest.approx((0.0 + (9.0 - 0.5) / 2) / 2)
    assert winner_take_all_loss(modes, torch.zeros(1, 3), target)["best"].tolist() == [2]  # without anchors


def test_anchored_pdm_planner_trains_and_selects_by_predicted_score():
    agent, _ = _anchored_agent()
    features, targets = _batch()
    targets["anchor_scores"] = torch.rand(2, 3, len(VOCABULARY_COLUMNS["v1.1"]))
    out = agent(features)
    assert out["layer_pdm_logits"].shape == (2, 2, 3, 6) and out["pdm_predicted"].shape == (2, 3)
    sub = torch.sigmoid(out["layer_pdm_logits"][-1])
    nc, dac, ep, ttc, comfort = sub[..., 0], sub[..., 1], sub[..., 4], sub[..., 3], sub[..., 5]
    assert torch.allclose(out["pdm_predicted"], nc * dac * (5 * ep + 5 * ttc + 2 * comfort) / 12, atol=1e-6)
    w = agent.config["planner"]["selection_imitation_weight"]
    expected = out["pdm_predicted"].log() + w * out["mode_scores"].log_softmax(1)
    assert torch.allclose(out["selection_scores"], expected, atol=1e-5)
    best = expected.argmax(1)
    assert torch.equal(out["trajectory"], out["mode_trajectories"][torch.arange(2), best])
    terms = agent.compute_loss_terms(features, targets, out)
    assert {"pdm", "anchor"} <= set(terms)
    terms["loss"].backward()
    assert agent._planner.hybrid[-1].pdm_head[0].weight.grad.abs().sum() > 0
    with pytest.raises(KeyError, match="PDM targets"):
        planner_loss(out, targets["trajectory"], anchors=agent._planner.anchors)


def test_pdm_targets_of_anchors_need_anchors():
    bad = {**CONFIG, "planner": {**CONFIG["planner"], "pdm_scoring": "v1.1", "pdm_targets": "anchors"}}
    with pytest.raises(ValueError, match="needs 'mode_anchors'"):
        build_agent("demo_e2e", bad)


@pytest.fixture()
def two_scene_cache(tmp_path):
    cache = MetricCache(tmp_path / "cache")
    save_world(cache.path_for("log", "a" * 16), straight_world("a" * 16), "log")
    save_world(cache.path_for("log", "b" * 16), straight_world("b" * 16, lead_vehicle_x=25.0), "log")
    cache.refresh()
    return cache


def _vocabulary() -> np.ndarray:
    return np.stack([straight_poses(0.0), straight_poses(5.0), straight_poses(5.0, lateral=6.0)])


@pytest.mark.parametrize("metric", ["v1.1", "v2"])
def test_vocabulary_scores_equal_the_evaluators_scores_one_by_one(two_scene_cache, metric):
    vocabulary = _vocabulary()
    result = score_vocabulary(two_scene_cache, ["a" * 16, "b" * 16, "c" * 16], vocabulary, metric)
    assert result.tokens == ["a" * 16, "b" * 16] and list(result.failed) == ["c" * 16]
    assert result.scores.shape == (2, 3, len(VOCABULARY_COLUMNS[metric]))
    for i, token in enumerate(result.tokens):
        for k in range(3):
            row = score_proposals(two_scene_cache.load(token), vocabulary[k:k + 1], metric)[0]
            assert result.scores[i, k].tolist() == pytest.approx([row[c] for c in result.columns], abs=1e-6)
    scores = dict(zip(result.columns, result.scores[0].T))
    assert scores["drivable_area_compliance"].tolist() == [1.0, 1.0, 0.0]  # 6 m to the left leaves the road
    if metric == "v1.1":
        assert scores["no_at_fault_collisions"][1] == 1.0 and result.scores[1, 1, 0] == 0.0  # the parked car is hit


def test_anchor_scores_are_cached_and_attached(two_scene_cache, tmp_path):
    vocabulary = _vocabulary().astype(np.float32)
    tokens = ["a" * 16, "b" * 16, "c" * 16]
    first = load_or_score(tmp_path / "scores", two_scene_cache, tokens, vocabulary, "v1.1")
    path = scores_path(tmp_path / "scores", vocabulary, "v1.1", two_scene_cache, tokens)
    assert path.is_file()
    again = load_or_score(tmp_path / "scores", two_scene_cache, tokens, vocabulary, "v1.1")
    assert again.tokens == first.tokens and np.array_equal(again.scores, first.scores) and again.failed == first.failed
    other = scores_path(tmp_path / "scores", vocabulary + 1, "v1.1", two_scene_cache, tokens)
    assert other != path  # other anchors are scored anew

    samples = [({"x": torch.tensor([float(i)])}, {"trajectory": torch.zeros(8, 3)}) for i in range(3)]
    dataset = WithAnchorScores(samples, [0, 1, 2], tokens, first)
    assert len(dataset) == 2 and dataset.dropped == ["c" * 16]
    features, targets = dataset[1]
    assert features["x"].item() == 1.0 and torch.equal(targets["anchor_scores"], torch.from_numpy(first.scores[1]))


def test_mode_scores_are_the_evaluators_scores_of_the_predicted_modes(two_scene_cache):
    tokens = ["a" * 16, "c" * 16, "b" * 16]  # "c" is not in the cache: left out of the dataset
    samples = [({"x": torch.tensor([float(i)])}, {"trajectory": torch.zeros(8, 3)}) for i in range(3)]
    dataset = WithSceneIndex(samples, [0, 1, 2], tokens, two_scene_cache)
    assert len(dataset) == 2 and dataset.dropped == ["c" * 16]
    assert [int(dataset[i][1]["scene_index"]) for i in range(2)] == [0, 2]
    layers = torch.from_numpy(np.stack([_vocabulary(), _vocabulary()[::-1]])).float()  # (L=2, K=3, T, 3)
    trajectories = torch.stack([layers, layers], dim=1)  # (L, B=2, K, T, 3)
    scores = ModeScorer(two_scene_cache, tokens, "v1.1")(torch.tensor([0, 2]), trajectories)
    assert scores.shape == (2, 2, 3, len(VOCABULARY_COLUMNS["v1.1"])) and scores.dtype == torch.float32
    for b, token in enumerate(["a" * 16, "b" * 16]):
        for layer in range(2):
            poses = trajectories[layer, b].double().numpy()
            rows = score_proposals(two_scene_cache.load(token), poses, "v1.1")
            expected = [[row[c] for c in VOCABULARY_COLUMNS["v1.1"]] for row in rows]
            assert np.allclose(scores[layer, b].numpy(), np.array(expected), atol=1e-6)
    assert scores[1, 0, 0, 1] == 0.0 and scores[0, 0, 2, 1] == 0.0  # the off-road proposal, wherever it sits
