"""Feature cache: layout, exact round trip, reuse, invalidation on builder-config change, cache-only mode, collate."""

from __future__ import annotations

import shutil

import pytest
import torch
from test_encoder import one_torch_thread  # noqa: F401 (autouse fixture)
from test_features import scene_loader, write_e2e_dataset

from e2e.agents import TransfuserAgent
from e2e.data import (CacheOnlyDataset, Dataset, FeatureCacheError, build_feature_cache, builder_hash, collate,
                      entry_hash, read_entry)

SMALL = {"camera_width": 128, "camera_height": 32}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache_data")
    return root, write_e2e_dataset(root, num_frames=16)


def _agent(**overrides):
    return TransfuserAgent({**SMALL, "backbone_channels": [8, 8, 16, 16], "backbone_depths": [1, 1, 1, 1],
                            **overrides})


def _builders(agent):
    return agent.get_feature_builders(), agent.get_target_builders()


def test_cache_round_trip_reuse_and_invalidation(dataset, tmp_path):
    _, paths = dataset
    agent = _agent()
    loader = scene_loader(paths, agent.get_sensor_config())
    assert len(loader.tokens) == 3  # 16 frames, windows of 14 at every frame
    features, targets = _builders(agent)
    cache = tmp_path / "cache"
    stats = build_feature_cache(loader, features, targets, cache, progress=False)
    assert stats == {"tokens": 3, "written": 3, "reused": 0}
    log_name = next(iter(loader.get_tokens_list_per_log()))
    token = loader.tokens[0]
    entry = cache / log_name / token
    feature_hash, target_hash = builder_hash(features[0]), builder_hash(targets[0])
    assert sorted(p.name for p in entry.iterdir()) == [f"transfuser_feature.{feature_hash}.safetensors",
                                                       f"transfuser_target.{target_hash}.safetensors"]

    # exact round trip, dtypes restored (camera pixels and BEV labels are stored narrowed)
    scene = loader.get_scene_from_token(token)
    direct = {**features[0].compute_features(scene.get_agent_input()), **targets[0].compute_targets(scene)}
    sample_features, sample_targets = CacheOnlyDataset(cache, features, targets)[0]
    for key, value in {**sample_features, **sample_targets}.items():
        assert value.dtype == direct[key].dtype and torch.equal(value, direct[key]), key
    # camera (k/255) and LiDAR (k/5) values are both stored as one byte each, not as float32
    old_feature_file = entry / f"transfuser_feature.{feature_hash}.safetensors"
    assert old_feature_file.stat().st_size < 3 * 32 * 128 + 256 * 256 + 4096

    # a second build reuses everything; other settings of one builder get their own files next to the old ones,
    # so both configurations read the same cache (two experiments may share it, even at the same time)
    assert build_feature_cache(loader, features, targets, cache, progress=False)["written"] == 0
    wider = _agent(camera_width=256)
    wider_hash = builder_hash(wider.get_feature_builders()[0])
    assert wider_hash != feature_hash and builder_hash(wider.get_target_builders()[0]) == target_hash
    with pytest.raises(FeatureCacheError, match="incomplete or stale"):
        CacheOnlyDataset(cache, *_builders(wider))
    assert build_feature_cache(loader, *_builders(wider), cache, progress=False)["written"] == 3
    assert CacheOnlyDataset(cache, *_builders(wider))[0][0]["camera_feature"].shape == (3, 32, 256)
    assert CacheOnlyDataset(cache, features, targets)[0][0]["camera_feature"].shape == (3, 32, 128)
    assert len(list(entry.iterdir())) == 3 and entry_hash(old_feature_file) == feature_hash
    assert build_feature_cache(loader, features, targets, cache, progress=False)["written"] == 0
    # a file whose recorded settings disagree with its name is refused, naming both hashes
    shutil.copyfile(old_feature_file, entry / f"transfuser_feature.{wider_hash}.safetensors")
    with pytest.raises(FeatureCacheError, match=f"stale cache entry .*{feature_hash}, current {wider_hash}"):
        read_entry(entry / f"transfuser_feature.{wider_hash}.safetensors", wider_hash)


def test_parallel_build_equals_serial_and_cache_only_needs_no_logs(dataset, tmp_path):
    root, paths = dataset
    agent = _agent()
    loader = scene_loader(paths, agent.get_sensor_config())
    features, targets = _builders(agent)
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    build_feature_cache(loader, features, targets, serial, progress=False)
    stats = build_feature_cache(loader, features, targets, parallel, workers=2, chunk_size=1, progress=False)
    assert stats["written"] == 3
    digests = {b.get_unique_name(): builder_hash(b) for b in features + targets}
    for path in serial.rglob("*.safetensors"):  # (bytes may differ: safetensors' header map order is random)
        digest = digests[path.name.split(".")[0]]
        mine, theirs = (read_entry(p, digest) for p in (path, parallel / path.relative_to(serial)))
        assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)

    # copy the cache away from the logs: it must be readable with no dataset at all
    moved = tmp_path / "moved"
    shutil.copytree(serial, moved)
    only = CacheOnlyDataset(moved, features, targets)
    assert sorted(only.tokens) == sorted(loader.tokens)
    assert len(CacheOnlyDataset(moved, features, targets, log_names=["no_such_log"])) == 0
    assert CacheOnlyDataset(moved, features, targets, tokens=only.tokens[:1]).tokens == only.tokens[:1]
    with pytest.raises(FeatureCacheError, match="requested tokens are not cached"):
        CacheOnlyDataset(moved, features, targets, tokens=["0123456789abcdef"])
    batch_features, batch_targets = collate([only[0], only[1]])
    assert batch_features["camera_feature"].shape == (2, 3, 32, 128)
    assert batch_features["lidar_feature"].shape == (2, 1, 256, 256)
    assert batch_targets["bev_semantic_map"].shape == (2, 128, 256)
    assert batch_targets["bev_semantic_map"].dtype == torch.int64
    assert batch_targets["agent_labels"].dtype == torch.bool

    # a corrupt file is an error naming it
    victim = next(moved.rglob("transfuser_target.*.safetensors"))
    victim.write_bytes(b"not a safetensors file")
    with pytest.raises(FeatureCacheError, match="incomplete or stale"):
        CacheOnlyDataset(moved, features, targets)
    with pytest.raises(FeatureCacheError, match=str(victim.parent.name)):
        read_entry(victim, builder_hash(targets[0]))


def test_navsim_dataset_builds_missing_entries_and_can_compute_on_the_fly(dataset, tmp_path):
    _, paths = dataset
    agent = _agent()
    loader = scene_loader(paths, agent.get_sensor_config())
    features, targets = _builders(agent)
    cached = Dataset(loader, features, targets, cache_path=tmp_path / "c", progress=False)
    on_the_fly = Dataset(loader, features, targets)
    assert len(cached) == len(on_the_fly) == 3
    for a, b in zip(cached[2], on_the_fly[2]):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="shapes in the batch"):
        collate([({"x": torch.zeros(2)}, {}), ({"x": torch.zeros(3)}, {})])
