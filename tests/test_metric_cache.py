import json
import zipfile

import numpy as np
import pytest
import shapely

from navsim_io.pdm import metric_cache as mc
from navsim_io.pdm.metric_cache import MetricCache, MetricCacheError, MetricCacheVersionError, load_world, save_world
from navsim_io.pdm.world import AgentTracks
from tests.eval_world_fixtures import straight_world


def _assert_same_world(a, b):
    assert a.token == b.token and a.timestamp_us == b.timestamp_us
    np.testing.assert_array_equal(a.ego_state, b.ego_state)
    np.testing.assert_array_equal(a.centerline, b.centerline)
    for name in ("boxes", "velocities", "present"):
        np.testing.assert_array_equal(getattr(a.agents, name), getattr(b.agents, name))
    assert a.agents.tokens == b.agents.tokens and a.agents.types == b.agents.types
    assert [(p.id, p.layer) for p in a.map_polygons] == [(p.id, p.layer) for p in b.map_polygons]
    assert all(p.polygon.equals_exact(q.polygon, 0) for p, q in zip(a.map_polygons, b.map_polygons))
    assert a.route_lane_ids == b.route_lane_ids and a.red_light_ids == b.red_light_ids
    assert a.speed_limit_mps == b.speed_limit_mps and a.human_interval_s == b.human_interval_s
    for name in ("reference_poses", "reference_times_s", "human_poses", "history_times_s", "history_states"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None)
        if x is not None:
            np.testing.assert_array_equal(x, y)
            assert x.dtype == y.dtype


def test_round_trip_is_exact_and_skips_derived_state(tmp_path):
    world = straight_world(lead_vehicle_x=40.0)
    world.red_light_ids[0] = ["123"]
    world.speed_limit_mps = None
    world.cache["tree"] = object()  # derived data must not be written (and could not be)
    path = save_world(tmp_path / "log" / f"{world.token}.npz", world, log_name="log")
    loaded = load_world(path)
    _assert_same_world(world, loaded)
    assert loaded.cache == {}
    meta = mc.read_meta(path)
    assert meta["token"] == world.token and meta["log_name"] == "log" and meta["version"] == mc.cache_version()


def test_file_is_a_plain_npz_without_pickles(tmp_path):
    path = save_world(tmp_path / "x.npz", straight_world())
    with np.load(path, allow_pickle=False) as data:  # would raise if any member needed pickle
        assert all(data[k].dtype != object for k in data.files)
    with zipfile.ZipFile(path) as zf:
        assert all(name.endswith(".npy") for name in zf.namelist())


def test_version_mismatch_says_how_to_rebuild(tmp_path, monkeypatch):
    path = save_world(tmp_path / "log" / "tok.npz", straight_world(token="tok"))
    monkeypatch.setattr(mc, "CACHE_FORMAT", mc.CACHE_FORMAT + 1)
    hint = "python tools/eval_navsim.py mode=cache split=navtest metric_cache=/c force_cache=true"
    with pytest.raises(MetricCacheVersionError) as info:
        load_world(path, rebuild_hint=hint)
    message = str(info.value)
    assert str(path) in message and "tok" in message and hint in message
    assert not MetricCache(tmp_path).is_current("tok")  # a build would redo it


def test_schema_change_changes_the_version(monkeypatch):
    before = mc.cache_version()
    monkeypatch.setattr(mc, "_schema_fingerprint", lambda cls, seen=None: "PDMWorld(other)")
    mc._schema_digest.cache_clear()
    try:
        assert mc.cache_version() != before
    finally:
        monkeypatch.undo()
        mc._schema_digest.cache_clear()
    assert mc.cache_version() == before


@pytest.mark.parametrize("damage", ["truncate", "garbage", "bad_json"])
def test_corrupt_file_is_a_clear_error(tmp_path, damage):
    path = save_world(tmp_path / "log" / "tok.npz", straight_world(token="tok"))
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "garbage":
        path.write_bytes(b"not a zip file at all")
    else:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
        arrays[mc.META_KEY] = np.frombuffer(b"{broken", dtype=np.uint8)
        np.savez(path, **arrays)
    with pytest.raises(MetricCacheError, match="corrupt") as info:
        MetricCache(tmp_path).load("tok")
    assert str(path) in str(info.value)


def test_cache_file_cannot_name_foreign_classes(tmp_path):
    path = save_world(tmp_path / "x.npz", straight_world())
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(arrays[mc.META_KEY].tobytes())
    meta["world"]["fields"]["agents"]["__dataclass__"] = "os:system"
    arrays[mc.META_KEY] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(path, **arrays)
    with pytest.raises(MetricCacheError, match="outside navsim_io"):
        load_world(path)


def test_cache_directory_lookup_missing_token_and_build_failures(tmp_path):
    cache = MetricCache(tmp_path, rebuild_hint="run the build")
    save_world(cache.path_for("log_a", "t1"), straight_world(token="t1"), "log_a")
    save_world(cache.path_for("log_b", "t2"), straight_world(token="t2"), "log_b")
    cache.refresh()
    assert sorted(cache.tokens) == ["t1", "t2"] and "t1" in cache and cache.is_current("t2")
    assert cache.load("t2").token == "t2"
    with pytest.raises(KeyError, match="run the build"):
        cache.load("t3")
    cache.record_build_failures({"t3": "ValueError: no route"}, attempted=["t3"])
    with pytest.raises(KeyError, match="no route"):
        cache.load("t3")
    cache.record_build_failures({}, attempted=["t3"])  # a later successful attempt clears it
    assert cache.build_failures() == {}


def test_interrupted_write_leaves_no_partial_entry(tmp_path, monkeypatch):
    cache = MetricCache(tmp_path)

    def explode(fh, **arrays):
        fh.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(mc.np, "savez", explode)
    with pytest.raises(KeyboardInterrupt):
        save_world(cache.path_for("log", "tok"), straight_world(token="tok"))
    assert cache.tokens == []  # only the hidden temp file exists, never a half-written tok.npz


def test_empty_agents_and_geometry_types_round_trip(tmp_path):
    world = straight_world()
    world.agents = AgentTracks.empty(11)
    world.map_polygons[0].polygon = shapely.Polygon([(0, 0), (5, 0), (5, 5)], holes=[[(1, 1), (2, 1), (2, 2)]])
    loaded = load_world(save_world(tmp_path / "x.npz", world))
    assert loaded.agents.boxes.shape == (11, 0, 6)
    assert loaded.map_polygons[0].polygon.equals(world.map_polygons[0].polygon)
