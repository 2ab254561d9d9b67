"""The evaluator is never wrong in silence (issue 9): stale metric caches, bad option values, runs with nothing
valid, a cache of the other metric, split tokens in no log, and two runs writing one output directory.

Each fault is a bad input with the exit code (or exception) and the message fragment it must produce.
"""

from __future__ import annotations

import csv
import importlib
import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from navsim_io.config import ConfigError
from navsim_io.dataset import LoaderSpec
from navsim_io.logs import read_log, write_log
from navsim_io.pdm import cache_builder as cb
from navsim_io.pdm import evaluation as ev
from navsim_io.pdm import metric_cache as mc
from navsim_io.pdm.metric_cache import MetricCache, save_world
from navsim_io.pdm.outputs import OutputLock, OutputLockedError, locks_held_by_others
from navsim_io.pdm.shards import merge_shards
from navsim_io.scene import SceneFilter
from navsim_io.splits import read_split, write_split
from tests.eval_world_fixtures import straight_trajectory, straight_world, write_straight_dataset
from tests.test_eval_evaluation import ScriptedAgent, TokenScenes

REPO = Path(__file__).resolve().parents[1]


def _cli():
    return importlib.import_module("tools.eval_navsim")


def _common(root: Path, *extra: str) -> list[str]:
    return [f"data_root={root / 'data'}", f"exp_root={root / 'exp'}", "progress=false", *extra]


def _scores(path: Path) -> dict[str, str]:
    with open(path, newline="") as fh:
        return {row["token"]: row["score"] for row in csv.DictReader(fh)}


def _log_path(root: Path) -> Path:
    (path,) = (root / "data" / "navsim_logs" / "test").glob("*.pkl")
    return path


def _shift_late_frames(root: Path, metres: float = 3.0) -> None:
    """Edit the real log in place: frames 9.. drive `metres` to the left (off the 2 m lane for the human)."""
    path = _log_path(root)
    frames = read_log(path)
    for frame in frames[9:]:
        frame["ego2global_translation"][1] += metres
    write_log(path, frames)


# ------------------------------------------------------------------------------------------- 1. stale cache


def test_an_edited_log_rebuilds_its_entries_and_rescores_the_run(tmp_path, capsys):
    write_straight_dataset(tmp_path / "data")
    cli = _cli()
    run = ["agent=human", f"out={tmp_path / 'run'}"]
    assert cli.main(_common(tmp_path, *run)) == 0
    assert "4 built, 0 reused, 0 failed" in capsys.readouterr().out
    before = _scores(tmp_path / "run" / "pdm_score.csv")
    assert cli.main(_common(tmp_path, *run)) == 0
    assert "0 built, 4 reused" in capsys.readouterr().out  # unchanged data: reused, resumed

    _shift_late_frames(tmp_path)
    assert cli.main(_common(tmp_path, *run, "workers=2")) == 0
    out = capsys.readouterr().out
    assert "4 built, 0 reused, 0 failed" in out and "4 entries were stale" in out
    assert "rescoring every token instead of resuming" in out
    after = _scores(tmp_path / "run" / "pdm_score.csv")
    assert float(after["average"]) < float(before["average"])
    # the same numbers as a cache built from scratch on the edited data
    assert cli.main(_common(tmp_path, "agent=human", f"out={tmp_path / 'fresh'}",
                            f"metric_cache={tmp_path / 'fresh_cache'}")) == 0
    assert _scores(tmp_path / "fresh" / "pdm_score.csv") == after


def test_entries_record_their_source_and_a_stale_one_is_refused_on_load(tmp_path):
    frames = write_straight_dataset(tmp_path)
    data_split, scene_filter = read_split(tmp_path / "splits", "navtest")
    spec = LoaderSpec(tmp_path / "navsim_logs" / data_split, tmp_path / "sensor_blobs" / data_split,
                         scene_filter, tmp_path / "maps")
    cache = MetricCache(tmp_path / "cache", rebuild_hint="python tools/eval_navsim.py mode=cache ...", metric="v1.1")
    cb.build_metric_cache(spec, cache, progress=False)
    token = frames[3]["token"]
    source = mc.read_meta(cache.paths[token])["source"]
    log_bytes = _log_path_of(tmp_path).read_bytes()
    assert source["log"]["size"] == len(log_bytes) and len(source["log"]["sha256"]) == 64
    assert source["map"]["name"] == frames[3]["map_location"] and source["map"]["sha256"]
    assert source["scene"] == {"num_history_frames": 4, "num_future_frames": 10}

    # A cache opened with today's sources refuses an entry built from other bytes, naming file, token and fix.
    changed = json.loads(json.dumps(cache.sources))
    log_name = cache.log_name(token)
    changed[log_name]["log"]["sha256"] = "0" * 64
    stale = MetricCache(cache.root, rebuild_hint=cache.rebuild_hint, metric="v1.1", sources=changed)
    assert stale.problem(token) == "source" and not stale.is_current(token)
    with pytest.raises(mc.MetricCacheStaleError) as info:
        stale.load(token)
    message = str(info.value)
    assert str(cache.paths[token]) in message and token in message and "mode=cache" in message
    assert "log file" in message and "changed" in message
    # a world saved by hand (no source stamp) is stale for a cache that knows its sources
    save_world(cache.path_for(log_name, "handmade"), straight_world(token="handmade"), log_name)
    stale.refresh()
    with pytest.raises(mc.MetricCacheStaleError, match="records no source"):
        stale.load("handmade")


def _log_path_of(root: Path) -> Path:
    (path,) = (root / "navsim_logs" / "test").glob("*.pkl")
    return path


def test_each_log_and_map_is_hashed_once_per_build(tmp_path, monkeypatch):
    write_straight_dataset(tmp_path)
    data_split, scene_filter = read_split(tmp_path / "splits", "navtest")
    spec = LoaderSpec(tmp_path / "navsim_logs" / data_split, tmp_path / "sensor_blobs" / data_split,
                         scene_filter, tmp_path / "maps")
    hashed = []
    real = mc.file_identity
    monkeypatch.setattr(mc, "file_identity", lambda path: hashed.append(Path(path).name) or real(path))
    report = cb.build_metric_cache(spec, MetricCache(tmp_path / "cache"), progress=False)
    assert report.built == 4 and sorted(hashed) == sorted([_log_path_of(tmp_path).name, "map.gpkg"])


def test_a_failed_rebuild_removes_the_stale_entry(tmp_path, capsys):
    frames = write_straight_dataset(tmp_path / "data")
    cli = _cli()
    assert cli.main(_common(tmp_path, "agent=human", f"out={tmp_path / 'run'}")) == 0
    capsys.readouterr()
    path = _log_path(tmp_path)
    edited = read_log(path)
    edited[4]["roadblock_ids"] = ["999"]  # the current frame of token 4 now names a roadblock the map lacks
    write_log(path, edited)
    assert cli.main(_common(tmp_path, "agent=human", f"out={tmp_path / 'run'}")) == 0
    out = capsys.readouterr().out
    assert "previous entry was removed" in out
    with open(tmp_path / "run" / "pdm_score.failures.csv") as fh:
        failures = {row["token"]: row["error"] for row in csv.DictReader(fh)}
    assert list(failures) == [frames[4]["token"]] and "its build failed" in failures[frames[4]["token"]]


# ----------------------------------------------------------------------------------- 3a. option values (table)

USAGE_ERRORS = [
    (["max_scenes=-3"], "option 'max_scenes' must be an integer >= 1"),
    (["max_scenes=0"], "option 'max_scenes' must be an integer >= 1"),
    (["max_scenes=2.5"], "option 'max_scenes'"),
    (["max_scenes=all"], "option 'max_scenes'"),
    (["workers=0"], "option 'workers' must be an integer >= 1"),
    (["workers=-2"], "option 'workers'"),
    (["workers=two"], "option 'workers'"),
    (["workers=1.5"], "option 'workers'"),
    (["shard=[3, 2]"], "option 'shard'"),
    (["shard=[0]"], "option 'shard'"),
    (["shard=[-1, 2]"], "option 'shard'"),
    (["shard=1/x"], "option 'shard'"),
    (["--shard", "2/2"], "need 0 <= i < n"),
    (["force_cache=maybe"], "option 'force_cache' must be true or false"),
    (["progress=2"], "option 'progress'"),
    (["retry_failed=1"], "option 'retry_failed'"),
    (["allow_missing_tokens=sure"], "option 'allow_missing_tokens'"),
    (["mode=merge"], "mode=merge needs out="),
]


@pytest.mark.parametrize("args, fragment", USAGE_ERRORS, ids=[" ".join(a) for a, _ in USAGE_ERRORS])
def test_bad_option_values_are_usage_errors_naming_the_key(tmp_path, capsys, args, fragment):
    # no dataset exists: a usage error must come before any work (no synthetic data generated either)
    assert _cli().main([f"data_root={tmp_path / 'none'}", f"exp_root={tmp_path / 'exp'}", *args]) == 2
    assert fragment in capsys.readouterr().err
    assert not (tmp_path / "none").exists() and not (tmp_path / "exp").exists()


def test_open_split_refuses_a_non_positive_max_scenes_for_every_tool(tmp_path):
    from navsim_io.dataset import SPLIT_DEFAULTS, open_split, resolve_paths

    write_straight_dataset(tmp_path)
    cfg = {**SPLIT_DEFAULTS, "data_root": str(tmp_path), "max_scenes": -3}
    with pytest.raises(ConfigError, match="option 'max_scenes' must be an integer >= 1"):
        open_split(cfg, resolve_paths(cfg))
    _, loader = open_split({**cfg, "max_scenes": 2}, resolve_paths(cfg))
    assert len(loader.tokens) == 2


# ---------------------------------------------------------------------------------------- 4. nothing valid


def test_a_run_in_which_every_token_fails_exits_non_zero(tmp_path, capsys):
    write_straight_dataset(tmp_path / "data")
    shutil.rmtree(tmp_path / "data" / "maps")  # every scene's map is missing: no entry can be built
    assert _cli().main(_common(tmp_path, "agent=human", f"out={tmp_path / 'run'}")) == 1
    captured = capsys.readouterr()
    failures = tmp_path / "run" / "pdm_score.failures.csv"
    assert "human: all 4 tokens failed, nothing was scored" in captured.err and str(failures) in captured.err
    assert "nan" in captured.out  # the table is still printed
    with open(failures) as fh:
        assert len(list(csv.DictReader(fh))) == 4


def test_a_merge_of_shards_without_any_valid_token_exits_non_zero(tmp_path, capsys):
    tokens = [f"tok{i}" for i in range(4)]
    cache = MetricCache(tmp_path / "cache")
    for token in tokens:
        save_world(cache.path_for("log", token), straight_world(token=token), "log")
    cache.refresh()
    outputs = {t: RuntimeError("NaN weights") for t in tokens}
    for i in range(2):
        agent = ScriptedAgent(outputs)
        ev.evaluate(agent, tokens, TokenScenes(agent), cache, tmp_path / "sharded", shard=(i, 2), progress=False)
    assert _cli().main(["mode=merge", f"out={tmp_path / 'sharded'}"]) == 1
    assert "all 4 tokens failed" in capsys.readouterr().err


# ------------------------------------------------------------------------------- 5. a cache of the other metric


def test_metric_v2_with_a_v1_1_metric_cache_is_refused_not_overwritten(tmp_path, capsys):
    write_straight_dataset(tmp_path / "data")
    shared = tmp_path / "v11_cache"
    cli = _cli()
    assert cli.main(_common(tmp_path, "agent=human", f"metric_cache={shared}", f"out={tmp_path / 'a'}")) == 0
    capsys.readouterr()
    files = sorted(shared.glob("*/*.npz"))
    stamps = [f.stat().st_mtime_ns for f in files]
    assert cli.main(_common(tmp_path, "agent=human", "metric=v2", f"metric_cache={shared}",
                            f"out={tmp_path / 'b'}")) == 2
    err = capsys.readouterr().err
    assert f"metric cache {shared} belongs to metric=v1.1" in err and "this build is for metric=v2" in err
    assert "leave metric_cache= unset" in err.lower() or "Leave metric_cache= unset" in err
    assert [f.stat().st_mtime_ns for f in files] == stamps
    assert {mc.read_meta(f)["metric"] for f in files} == {"v1.1"}
    # asked for explicitly, the entries are replaced
    assert cli.main(_common(tmp_path, "agent=human", "metric=v2", f"metric_cache={shared}", "force_cache=true",
                            f"out={tmp_path / 'b'}")) == 0
    assert {mc.read_meta(f)["metric"] for f in files} == {"v2"}


def test_the_builder_refuses_a_cache_whose_info_names_the_other_metric(tmp_path):
    write_straight_dataset(tmp_path)
    data_split, scene_filter = read_split(tmp_path / "splits", "navtest")
    spec = LoaderSpec(tmp_path / "navsim_logs" / data_split, tmp_path / "sensor_blobs" / data_split,
                         scene_filter, tmp_path / "maps")
    MetricCache(tmp_path / "cache").write_info({"metric": "v2"})  # an empty v2 cache folder
    with pytest.raises(mc.MetricCacheMetricError, match="cache_info.json says metric=v2"):
        cb.build_metric_cache(spec, MetricCache(tmp_path / "cache", metric="v1.1"), progress=False)


# ---------------------------------------------------------------------------------- 6b. split tokens in no log


def _split_with_extra_tokens(root: Path, frames: list[dict], extra: list[str]) -> list[str]:
    scene_tokens = [f["token"] for f in frames[3:7]]
    write_split(root / "data" / "splits", "navtest", "test",
                SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True,
                            tokens=scene_tokens + extra))
    return scene_tokens


def test_split_tokens_in_no_log_are_counted_reported_and_fail_the_run(tmp_path, capsys):
    frames = write_straight_dataset(tmp_path / "data")
    ghost, history_only = "feedfacefeedface", frames[0]["token"]  # in no log / a frame but no scene's current
    _split_with_extra_tokens(tmp_path, frames, [ghost, history_only])
    cli = _cli()
    assert cli.main(_common(tmp_path, "agent=human", f"out={tmp_path / 'run'}")) == 1
    captured = capsys.readouterr()
    assert "2 of the split's 6 tokens were not evaluated" in captured.err
    assert "allow_missing_tokens=true" in captured.err and "pdm_score.failures.csv" in captured.err
    assert "not found [human] 2 split tokens" in captured.out
    with open(tmp_path / "run" / "pdm_score.failures.csv") as fh:
        failures = {row["token"]: row["error"] for row in csv.DictReader(fh)}
    assert failures[ghost].startswith("token not found in any log")
    assert "is a frame of log" in failures[history_only] and set(failures) == {ghost, history_only}
    stamp = json.loads((tmp_path / "run" / "pdm_score.json").read_text())
    assert stamp["counts"]["not_found"] == 2 and set(stamp["not_found"]) == {ghost, history_only}
    assert stamp["counts"]["tokens"] == 4 and stamp["counts"]["valid"] == 4  # the found scenes are scored
    assert len(_scores(tmp_path / "run" / "pdm_score.csv")) == 5  # 4 scenes + average: no NaN rows added
    # accepted explicitly: exit 0, still reported
    assert cli.main(_common(tmp_path, "agent=human", f"out={tmp_path / 'run'}", "allow_missing_tokens=true")) == 0
    assert "not found [human] 2 split tokens" in capsys.readouterr().out


def test_shards_carry_the_missing_tokens_into_the_merge(tmp_path, capsys):
    frames = write_straight_dataset(tmp_path / "data")
    _split_with_extra_tokens(tmp_path, frames, ["feedfacefeedface"])
    cli = _cli()
    for i in range(2):
        assert cli.main(_common(tmp_path, "agent=human", f"out={tmp_path / 'sharded'}", "--shard", f"{i}/2",
                                "allow_missing_tokens=true")) == 0
    assert cli.main(["mode=merge", f"out={tmp_path / 'sharded'}"]) == 0
    stamp = json.loads((tmp_path / "sharded" / "pdm_score.json").read_text())
    assert stamp["counts"]["not_found"] == 1 and stamp["counts"]["valid"] == 4
    with open(tmp_path / "sharded" / "pdm_score.failures.csv") as fh:
        assert [row["token"] for row in csv.DictReader(fh)] == ["feedfacefeedface"]


# ----------------------------------------------------------------------------- 7. one run per output at a time


def _five_token_cache(tmp_path):
    tokens = [f"tok{i}" for i in range(5)]
    cache = MetricCache(tmp_path / "cache")
    for token in tokens:
        save_world(cache.path_for("log", token), straight_world(token=token), "log")
    cache.refresh()
    return tokens, {t: straight_trajectory(3.0 + i) for i, t in enumerate(tokens)}, cache


class SecondRunMidway(ScriptedAgent):
    """While scoring tok2, starts a second evaluation into the same out dir in another thread."""

    def __init__(self, outputs, second):
        super().__init__(outputs)
        self.second, self.error = second, None

    def compute_trajectory(self, agent_input):
        if self._next_token == "tok2" and self.error is None:
            thread = threading.Thread(target=self._second_run)
            thread.start()
            thread.join()
        return super().compute_trajectory(agent_input)

    def _second_run(self):
        try:
            self.second()
        except Exception as exc:
            self.error = exc


def test_a_second_evaluation_into_the_same_output_is_refused(tmp_path):
    tokens, outputs, cache = _five_token_cache(tmp_path)
    out = tmp_path / "out"

    def second():
        other = ScriptedAgent(outputs)
        ev.evaluate(other, tokens, TokenScenes(other), cache, out, progress=False)

    agent = SecondRunMidway(outputs, second)
    result = ev.evaluate(agent, tokens, TokenScenes(agent), cache, out, progress=False)
    assert isinstance(agent.error, OutputLockedError)
    assert str(out / ".pdm_score.lock") in str(agent.error) and "another thread" in str(agent.error)
    with open(out / "pdm_score.rows.csv", newline="") as fh:
        rows = [r[0] for r in csv.reader(fh)][1:]
    assert sorted(rows) == tokens  # each token once
    assert result.counts["valid"] == 5 and not (out / ".pdm_score.lock").exists()  # released


def test_repeated_tokens_are_scored_once(tmp_path):
    tokens, outputs, cache = _five_token_cache(tmp_path)
    agent = ScriptedAgent(outputs)
    result = ev.evaluate(agent, tokens + tokens[:2], TokenScenes(agent), cache, tmp_path / "out", progress=False)
    assert agent.calls == tokens and [r["token"] for r in result.rows] == tokens


_HOLD_LOCK = ("import sys, time\n"
              "from navsim_io.pdm.evaluation import OutputLock\n"
              "OutputLock(sys.argv[1], sys.argv[2]).acquire()\n"
              "print('locked', flush=True)\n"
              "time.sleep(120)\n")


@pytest.fixture
def hold_lock():
    """Hold an output lock from another process: hold(out_dir, stem) -> its pid."""
    procs = []

    def hold(out_dir: Path, stem: str = "pdm_score") -> int:
        proc = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out_dir), stem], cwd=REPO,
                                stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout.readline().strip() == "locked"
        return proc.pid

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()


def test_the_cli_refuses_an_output_another_process_writes(tmp_path, capsys, hold_lock):
    write_straight_dataset(tmp_path / "data")
    pid = hold_lock(tmp_path / "run")
    assert _cli().main(_common(tmp_path, "agent=human", f"out={tmp_path / 'run'}")) == 1
    err = capsys.readouterr().err
    assert str(tmp_path / "run" / ".pdm_score.lock") in err and f"pid {pid}" in err
    assert not (tmp_path / "run" / "pdm_score.rows.csv").exists()
    # another shard of the same output is a different lock: shards run side by side
    assert _cli().main(_common(tmp_path, "agent=human", f"out={tmp_path / 'run'}", "--shard", "0/2")) == 0


def test_stale_result_cleanup_never_deletes_files_another_run_writes(tmp_path, hold_lock):
    from navsim_io.pdm.outputs import drop_stale_results

    run = tmp_path / "run"
    drop_stale_results(run, {"weights": "a"})
    (run / "shard_1_of_2.rows.csv").write_text("token\n")
    pid = hold_lock(run, "shard_1_of_2")
    with pytest.raises(OutputLockedError, match=f"pid {pid}"):
        drop_stale_results(run, {"weights": "b"})
    assert (run / "shard_1_of_2.rows.csv").is_file()
    with pytest.raises(OutputLockedError, match="a shard is still being written"):
        (run / "shard_0_of_2.json").write_text(json.dumps({"finished": "x", "identity": {}}))
        merge_shards(run)


def test_a_lock_left_by_a_dead_run_is_taken_over_with_a_warning(tmp_path, capsys):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    out = tmp_path / "out"
    out.mkdir()
    (out / ".pdm_score.lock").write_text(json.dumps({"pid": pid, "host": "h", "started": "then"}))
    tokens, outputs, cache = _five_token_cache(tmp_path)
    agent = ScriptedAgent(outputs)
    result = ev.evaluate(agent, tokens, TokenScenes(agent), cache, out, progress=False)
    assert result.counts["valid"] == 5
    err = capsys.readouterr().err
    assert f"taking over the stale lock {out / '.pdm_score.lock'} of pid {pid}" in err
    assert not (out / ".pdm_score.lock").exists()


def test_lock_is_reentrant_in_its_thread_only(tmp_path):
    lock = OutputLock(tmp_path, "pdm_score")
    with lock:
        with OutputLock(tmp_path, "pdm_score"):
            assert locks_held_by_others(tmp_path) == []
        assert (tmp_path / ".pdm_score.lock").exists()
        holder = json.loads((tmp_path / ".pdm_score.lock").read_text())
        assert holder["pid"] == __import__("os").getpid() and holder["host"]
        errors = []
        thread = threading.Thread(target=lambda: errors.append(locks_held_by_others(tmp_path)))
        thread.start()
        thread.join()
        assert len(errors[0]) == 1
    assert not (tmp_path / ".pdm_score.lock").exists()
