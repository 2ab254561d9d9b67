import csv
import json
import math

import numpy as np
import pytest

from navsim_io.pdm import evaluation as ev
from navsim_io.pdm import metric_cache as mc
from navsim_io.pdm.metric_cache import MetricCache, save_world
from navsim_io.pdm.rows import EvaluationError, failed_row, metric_columns
from navsim_io.pdm.score_csv import RowLog, average_row
from navsim_io.pdm.shards import merge_shards
from navsim_io.pdm.summary import summary_table
from navsim_io.pdm.two_frame import adjacent_frames
from navsim_io.scene import AgentInput, EgoStatus, Trajectory, TrajectorySampling
from tests.eval_world_fixtures import SAMPLING, straight_trajectory, straight_world

V11_HEADER = ["", "token", "valid", "no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
              "time_to_collision_within_bound", "comfort", "driving_direction_compliance", "score"]


class Scenes:
    """Scene source stand-in: every token has the same agent input (the agents below ignore it)."""

    def get_agent_input_from_token(self, token):
        status = EgoStatus(np.zeros(3), np.array([5.0, 0.0], np.float32), np.zeros(2, np.float32),
                           np.array([0, 1, 0, 0]))
        return AgentInput([status], [None], [None])

    def get_scene_from_token(self, token):
        raise AssertionError("non-privileged agents never get the scene")


class ScriptedAgent:
    """Returns a prepared output per token (a Trajectory, a bad object, or an exception to raise)."""

    requires_scene = False

    def __init__(self, outputs, interrupt_at=None):
        self.outputs, self.interrupt_at, self.calls = outputs, interrupt_at, []

    def name(self):
        return "scripted"

    def initialize(self):
        pass

    def get_sensor_config(self):
        return None

    def compute_trajectory(self, agent_input):
        token = self._next_token
        self.calls.append(token)
        if token == self.interrupt_at:
            raise KeyboardInterrupt
        out = self.outputs[token]
        if isinstance(out, BaseException):
            raise out
        return out


class TokenScenes(Scenes):
    """Tells the scripted agent which token it is computing (the real agent reads it from its input)."""

    def __init__(self, agent):
        self.agent = agent

    def get_agent_input_from_token(self, token):
        self.agent._next_token = token
        return super().get_agent_input_from_token(token)


def _raw_trajectory(poses):
    traj = object.__new__(Trajectory)  # what a buggy agent could hand back: no constructor checks
    traj.poses, traj.trajectory_sampling = poses, SAMPLING
    return traj


def _cache_with(tmp_path, tokens):
    cache = MetricCache(tmp_path / "cache", rebuild_hint="python tools/eval_navsim.py mode=cache force_cache=true")
    for token in tokens:
        save_world(cache.path_for("log", token), straight_world(token=token), "log")
    cache.refresh()
    return cache


def _run(tmp_path, agent, tokens, cache, out="out", **kwargs):
    return ev.evaluate(agent, tokens, TokenScenes(agent), cache, tmp_path / out, progress=False, **kwargs)


def _read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_bad_inputs_are_reported_per_token_and_excluded_from_the_average(tmp_path):
    nan_poses = straight_trajectory(5.0).poses.copy()
    nan_poses[2, 0] = np.inf
    outputs = {
        "good": straight_trajectory(5.0),  # score 1
        "offroad": straight_trajectory(5.0, lateral=6.0),  # leaves the road: DAC 0 -> score 0
        "nan": _raw_trajectory(nan_poses),
        "shape": _raw_trajectory(np.zeros((8, 2))),
        "missing": straight_trajectory(5.0),
        "corrupt": straight_trajectory(5.0),
        "stale": straight_trajectory(5.0),
        "crash": RuntimeError("CUDA out of memory"),
        "none": None,
    }
    tokens = list(outputs)
    cache = _cache_with(tmp_path, [t for t in tokens if t != "missing"])
    cache.paths["corrupt"].write_bytes(b"garbage")
    stale = cache.paths["stale"]
    meta_world = straight_world(token="stale")
    save_world(stale, meta_world)
    with np.load(stale) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(arrays[mc.META_KEY].tobytes())
    meta["version"] = "0-old"
    arrays[mc.META_KEY] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(stale, **arrays)

    result = _run(tmp_path, ScriptedAgent(outputs), tokens, cache)
    rows = {r["token"]: r for r in result.rows}
    assert rows["good"]["valid"] and rows["good"]["score"] == pytest.approx(1.0)
    assert rows["offroad"]["valid"] and rows["offroad"]["drivable_area_compliance"] == 0.0
    assert rows["offroad"]["score"] == 0.0  # a real 0, from a valid token
    expected_reasons = {"nan": "NaN/inf at pose indices [2]", "shape": "shape (8, 2)",
                        "missing": "not in the metric cache", "corrupt": "corrupt",
                        "stale": "MetricCacheVersionError", "crash": "agent failed: RuntimeError: CUDA out of memory",
                        "none": "not a Trajectory"}
    for token, reason in expected_reasons.items():
        assert not rows[token]["valid"], token
        assert reason in rows[token]["error"], (token, rows[token]["error"])
        assert all(math.isnan(rows[token][c]) for c in metric_columns("v1.1")), token
    assert "mode=cache force_cache=true" in rows["stale"]["error"]
    # NAVSIM averages with skipna: the 7 failures are excluded, not counted as 0.
    assert result.average["score"] == pytest.approx(0.5)
    assert result.average["drivable_area_compliance"] == pytest.approx(0.5)
    assert result.average["valid"] is False
    assert result.counts == {"tokens": 9, "valid": 2, "failed": 7, "resumed": 0}

    table = _read_csv(result.csv_path)
    assert table[0] == V11_HEADER
    assert [r[1] for r in table[1:]] == sorted(tokens) + ["average"]
    by_token = {r[1]: r for r in table[1:]}
    assert by_token["nan"][2] == "False" and by_token["nan"][3:] == [""] * 7  # NaN cells, as pandas writes
    assert float(by_token["average"][-1]) == pytest.approx(0.5) and by_token["average"][2] == "False"
    failures = {r[0]: r[1] for r in _read_csv(result.failures_path)[1:]}
    assert set(failures) == set(expected_reasons)
    stamp = json.loads(result.stamp_path.read_text())
    assert stamp["metric"] == "v1.1" and stamp["metric_cache_version"] == mc.cache_version()
    assert stamp["git_commit"] and "numpy" in stamp["packages"] and stamp["counts"]["failed"] == 7
    summary = summary_table({"scripted": result})
    assert "50.0" in summary and "failed [scripted] corrupt" in summary


def test_average_row_skips_nan_like_pandas():
    rows = [{"token": "a", "valid": True, **{c: 1.0 for c in metric_columns("v1.1")}},
            {"token": "b", "valid": True, **{c: 0.0 for c in metric_columns("v1.1")}},
            failed_row("c", "v1.1", "boom")]
    avg = average_row(rows, "v1.1")
    assert avg["token"] == "average" and avg["valid"] is False and avg["score"] == 0.5
    assert average_row(rows[:2], "v1.1")["valid"] is True
    assert math.isnan(average_row(rows[2:], "v1.1")["score"])
    assert average_row([failed_row("c", "v2", "boom")], "v2")["token"] == "average_all_frames"


def _five_tokens(tmp_path):
    tokens = [f"tok{i}" for i in range(5)]
    outputs = {t: straight_trajectory(3.0 + i, lateral=0.3 * i) for i, t in enumerate(tokens)}
    return tokens, outputs, _cache_with(tmp_path, tokens)


def test_resume_after_interruption_redoes_only_missing_tokens(tmp_path):
    tokens, outputs, cache = _five_tokens(tmp_path)
    reference = _run(tmp_path, ScriptedAgent(outputs), tokens, cache, out="reference")

    interrupted = ScriptedAgent(outputs, interrupt_at="tok3")
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, interrupted, tokens, cache, out="run")
    partial = _read_csv(tmp_path / "run" / "pdm_score.rows.csv")
    assert [r[0] for r in partial[1:]] == ["tok0", "tok1", "tok2"]
    assert not (tmp_path / "run" / "pdm_score.csv").exists()

    resumed_agent = ScriptedAgent(outputs)
    resumed = _run(tmp_path, resumed_agent, tokens, cache, out="run")
    assert resumed_agent.calls == ["tok3", "tok4"] and resumed.resumed == 3
    assert (tmp_path / "run" / "pdm_score.csv").read_text() == reference.csv_path.read_text()


def test_resume_drops_a_line_cut_short_by_a_kill(tmp_path):
    tokens, outputs, cache = _five_tokens(tmp_path)
    reference = _run(tmp_path, ScriptedAgent(outputs), tokens, cache, out="reference")
    lines = (tmp_path / "reference" / "pdm_score.rows.csv").read_text().splitlines(keepends=True)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "pdm_score.rows.csv").write_text("".join(lines[:3]) + lines[3][:25])  # 2 rows + a torn line
    agent = ScriptedAgent(outputs)
    result = _run(tmp_path, agent, tokens, cache, out="run")
    assert agent.calls == ["tok2", "tok3", "tok4"] and result.resumed == 2
    assert result.csv_path.read_text() == reference.csv_path.read_text()


def test_retry_failed_and_refusal_to_mix_runs(tmp_path):
    tokens, outputs, cache = _five_tokens(tmp_path)
    flaky = dict(outputs, tok1=RuntimeError("transient"))
    first = _run(tmp_path, ScriptedAgent(flaky), tokens, cache)
    assert [r["token"] for r in first.failed] == ["tok1"]
    again = ScriptedAgent(outputs)
    assert not _run(tmp_path, again, tokens, cache).failed or again.calls == []
    assert again.calls == []  # failures are final unless asked
    retry = ScriptedAgent(outputs)
    assert not _run(tmp_path, retry, tokens, cache, retry_failed=True).failed and retry.calls == ["tok1"]
    with pytest.raises(EvaluationError, match="different run"):
        _run(tmp_path, ScriptedAgent(outputs), tokens, cache, metric="v2")


def test_shards_merge_to_the_unsharded_csv(tmp_path):
    tokens, outputs, cache = _five_tokens(tmp_path)
    outputs["tok2"] = _raw_trajectory(np.full((8, 3), np.nan))
    whole = _run(tmp_path, ScriptedAgent(outputs), tokens, cache, out="whole")
    shards = [_run(tmp_path, ScriptedAgent(outputs), tokens, cache, out="sharded", shard=(i, 3)) for i in range(3)]
    assert sorted(t for s in shards for t in (r["token"] for r in s.rows)) == tokens
    with pytest.raises(EvaluationError, match="missing"):
        (tmp_path / "sharded" / "shard_2_of_3.json").rename(tmp_path / "moved.json")
        merge_shards(tmp_path / "sharded")
    (tmp_path / "moved.json").rename(tmp_path / "sharded" / "shard_2_of_3.json")
    merged = merge_shards(tmp_path / "sharded")
    assert merged.csv_path.read_text() == whole.csv_path.read_text()
    assert merged.failures_path.read_text() == whole.failures_path.read_text()
    assert merged.counts["shards"] == 3 and merged.average == whole.average


def test_process_pool_gives_the_same_rows(tmp_path):
    tokens, outputs, cache = _five_tokens(tmp_path)
    outputs["tok4"] = _raw_trajectory(np.zeros((3, 3)))
    serial = _run(tmp_path, ScriptedAgent(outputs), tokens, cache, out="serial")
    pooled = _run(tmp_path, ScriptedAgent(outputs), tokens, cache, out="pooled", workers=2)
    assert pooled.csv_path.read_text() == serial.csv_path.read_text()


def test_other_trajectory_samplings_are_scored(tmp_path):
    cache = _cache_with(tmp_path, ["t"])
    dense = Trajectory(np.stack([5.0 * 0.1 * np.arange(1, 41), np.zeros(40), np.zeros(40)], axis=1),
                       TrajectorySampling(num_poses=40, interval_length=0.1))
    result = _run(tmp_path, ScriptedAgent({"t": dense}), ["t"], cache)
    assert result.rows[0]["valid"] and result.rows[0]["score"] == pytest.approx(1.0)


# ---------------------------------------------------------------------------------------------------------------
# v2: two-frame extended comfort pairs consecutive frames of a log after all are scored (docs/pdm_score.md).
#   logA: a0 (t = 0), a1 (0.5), a2 (1.0), a3 (1.5, agent fails), a4 (2.0), a5 (2.5), s0 (3.0, SYNTHETIC)
#   logB: b0 (0.25), alone in its log although within 0.55 s of a0 and a1
# Pairs: a1<-a0 (same plan: EC 1), a2<-a1 (a braking plan after a cruising one: EC 0), a5<-a4 (EC 1); a0, a4
# (its predecessor failed, a2 is 1 s earlier), s0 and b0 have EC NaN and keep the /14 score.

FRAMES = {"a0": ("logA", 0.0), "a1": ("logA", 0.5), "a2": ("logA", 1.0), "a3": ("logA", 1.5), "a4": ("logA", 2.0),
          "a5": ("logA", 2.5), "s0": ("logA", 3.0), "b0": ("logB", 0.25)}


def _two_frame_setup(tmp_path):
    cache = MetricCache(tmp_path / "cache")
    for token, (log, t) in FRAMES.items():
        world = straight_world(token=token)
        world.timestamp_us = 1_600_000_000_000_000 + int(round(t * 1e6))
        if token == "s0":
            world.human_poses = None  # SYNTHETIC scene
        save_world(cache.path_for(log, token), world, log, "v2")
    cache.refresh()
    outputs = {t: straight_trajectory(5.0) for t in FRAMES}
    outputs["a2"] = straight_trajectory(2.0)
    outputs["a3"] = _raw_trajectory(np.full((8, 3), np.nan))
    return sorted(FRAMES), outputs, cache


def test_v2_pairs_consecutive_frames_and_injects_two_frame_comfort(tmp_path):
    from navsim_io.pdm.comfort import two_frame_extended_comfort
    from navsim_io.pdm.scorer import score_and_simulate

    tokens, outputs, cache = _two_frame_setup(tmp_path)
    result = _run(tmp_path, ScriptedAgent(outputs), tokens, cache, metric="v2")
    rows = {r["token"]: r for r in result.rows}
    assert adjacent_frames(RowLog(tmp_path / "out" / "pdm_score.rows.csv", "v2").read().values()) == \
        {"a1": "a0", "a2": "a1", "a5": "a4"}
    ec = {t: r["two_frame_extended_comfort"] for t, r in rows.items()}
    assert ec["a1"] == 1.0 and ec["a2"] == 0.0 and ec["a5"] == 1.0
    assert all(math.isnan(ec[t]) for t in ("a0", "a3", "a4", "s0", "b0"))
    # a2's EC from its own and a1's simulated states, 0.5 s apart
    _, cruise = score_and_simulate(cache.load("a1"), outputs["a1"].poses[None], "v2")
    _, brake = score_and_simulate(cache.load("a2"), outputs["a2"].poses[None], "v2")
    assert two_frame_extended_comfort(brake, cruise, 0.5)[0] == 0.0
    # scores: working CSV = single-frame /14 scores; final = (..14-weight sum.. + 2 EC) / 16 where paired
    single = RowLog(tmp_path / "out" / "pdm_score.rows.csv", "v2").read()
    for token, row in rows.items():
        if not row["valid"]:
            continue
        before = single[token]["score"]
        assert math.isnan(single[token]["two_frame_extended_comfort"])
        if math.isnan(ec[token]):
            assert row["score"] == before
        else:
            multiplier = row["no_at_fault_collisions"] * row["drivable_area_compliance"] * \
                row["driving_direction_compliance"] * row["traffic_light_compliance"]
            assert row["score"] == pytest.approx((before * 14 + multiplier * 2 * ec[token]) / 16, abs=1e-12)
    assert rows["a2"]["score"] < single["a2"]["score"]
    # the CSV and its average_all_frames row (skipna mean: EC over the 3 paired frames, a3 failed)
    with open(result.csv_path, newline="") as fh:
        csv_rows = {r["token"]: r for r in csv.DictReader(fh)}
    assert float(csv_rows["a2"]["two_frame_extended_comfort"]) == 0.0
    assert csv_rows["a0"]["two_frame_extended_comfort"] == ""  # NaN, as NAVSIM writes it
    average = csv_rows["average_all_frames"]
    assert float(average["two_frame_extended_comfort"]) == pytest.approx(2 / 3)
    valid_scores = [r["score"] for r in rows.values() if r["valid"]]
    assert float(average["score"]) == pytest.approx(np.mean(valid_scores)) and average["valid"] == "False"
    assert "EC" in summary_table({"scripted": result})


def test_v2_two_frame_comfort_survives_resume_and_shards(tmp_path):
    tokens, outputs, cache = _two_frame_setup(tmp_path)
    whole = _run(tmp_path, ScriptedAgent(outputs), tokens, cache, out="whole", metric="v2")
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, ScriptedAgent(outputs, interrupt_at="a2"), tokens, cache, out="run", metric="v2")
    resumed_agent = ScriptedAgent(outputs)
    resumed = _run(tmp_path, resumed_agent, tokens, cache, out="run", metric="v2")
    assert "a1" not in resumed_agent.calls and resumed.csv_path.read_text() == whole.csv_path.read_text()
    # every 2nd token per shard: each pair spans two shards, EC is computed when the shards are merged
    for i in range(2):
        shard = _run(tmp_path, ScriptedAgent(outputs), tokens, cache, out="sharded", shard=(i, 2), metric="v2",
                     workers=2 if i == 0 else 1)
        assert all(math.isnan(r["two_frame_extended_comfort"]) for r in shard.rows)
    merged = merge_shards(tmp_path / "sharded")
    assert merged.csv_path.read_text() == whole.csv_path.read_text()
