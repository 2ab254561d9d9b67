import csv
import importlib
import json
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "tests" / "data" / "scenarios"


def _cli():
    return importlib.import_module("tools.eval_navsim")


def _json_lines(text):
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def test_help_lists_every_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        _cli().main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for key in ("agent:", "split:", "metric:", "workers:", "shard:", "out:", "scenario:", "checkpoint:"):
        assert key in out


def test_unknown_key_and_bad_metric_are_usage_errors(capsys):
    cli = _cli()
    assert cli.main(["agnet=human"]) == 2
    assert "unknown config key 'agnet'" in capsys.readouterr().err
    assert cli.main(["metric=v3"]) == 2
    assert "metric must be v1.1 or v2" in capsys.readouterr().err


def test_scenario_mode_prints_one_json_line_per_file_and_survives_bad_files(tmp_path, capsys):
    name = "000_arcL_adjacent_idm-lc_left.json"  # has a reference: no PDM-Closed needed
    shutil.copy(SCENARIOS / name, tmp_path / name)
    (tmp_path / "broken.json").write_text("{not json")
    data = json.loads((SCENARIOS / name).read_text())
    del data["candidate"]
    (tmp_path / "no_candidate.json").write_text(json.dumps(data))
    assert _cli().main([f"scenario={tmp_path}"]) == 1  # some scenario failed
    lines = _json_lines(capsys.readouterr().out)
    assert [line["file"] for line in lines] == [name, "broken.json", "no_candidate.json"]
    expected = json.loads((SCENARIOS / "expected" / name.replace(".json", ".v1.1.json")).read_text())
    for key in ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
                "time_to_collision_within_bound", "comfort"):
        assert lines[0][key] == expected[key], key
    for key in ("ego_progress", "score"):
        assert lines[0][key] == pytest.approx(expected[key], abs=1e-4)
    assert "not valid JSON" in lines[1]["error"] and "candidate" in lines[2]["error"]


def test_scenario_mode_v2_keys(capsys):
    name = "000_arcL_adjacent_idm-lc_left.json"
    assert _cli().main([f"scenario={SCENARIOS / name}", "metric=v2"]) == 0
    (line,) = _json_lines(capsys.readouterr().out)
    for key in ("traffic_light_compliance", "lane_keeping", "history_comfort", "score"):
        assert key in line


def _csv_rows(path):
    with open(path, newline="") as fh:
        return {row["token"]: row for row in csv.DictReader(fh)}


def test_dataset_run_builds_cache_scores_baselines_and_reports_bad_tokens(tmp_path, capsys):
    pytest.importorskip("navsim_io.pdm.closed_planner")
    from tests.eval_world_fixtures import write_straight_dataset

    frames = write_straight_dataset(tmp_path / "data", bad_route_frame=5)  # the scene whose current frame is 5
    bad_token = frames[5]["token"]
    common = [f"data_root={tmp_path / 'data'}", f"exp_root={tmp_path / 'exp'}", "progress=false"]
    cli = _cli()
    assert cli.main(["agent=[constant_velocity,human]", f"out={tmp_path / 'run'}", *common]) == 0
    out = capsys.readouterr().out
    assert "3 built, 0 reused, 1 failed" in out and "constant_velocity" in out and "human" in out
    human = _csv_rows(tmp_path / "run" / "human" / "pdm_score.csv")
    assert list(human)[-1] == "average" and len(human) == 5
    assert human[bad_token]["valid"] == "False" and human[bad_token]["score"] == ""
    with open(tmp_path / "run" / "human" / "pdm_score.failures.csv") as fh:
        assert "route roadblock id 999" in fh.read()
    valid = [r for t, r in human.items() if t not in (bad_token, "average")]
    assert all(r["valid"] == "True" and float(r["drivable_area_compliance"]) == 1.0 for r in valid)
    mean = sum(float(r["score"]) for r in valid) / 3
    assert float(human["average"]["score"]) == pytest.approx(mean)  # the failed token is excluded
    stamp = json.loads((tmp_path / "run" / "human" / "pdm_score.json").read_text())
    assert stamp["config"]["agent"] == ["constant_velocity", "human"] and stamp["metric"] == "v1.1"

    # Second run: the cache is reused, results resume (nothing recomputed), shards + merge reproduce the CSV.
    assert cli.main(["agent=human", f"out={tmp_path / 'sharded'}", "--shard", "0/2", *common]) == 0
    assert "0 built, 3 reused, 1 failed" in capsys.readouterr().out
    assert cli.main(["agent=human", f"out={tmp_path / 'sharded'}", "--shard", "1/2", *common]) == 0
    assert cli.main(["mode=merge", f"out={tmp_path / 'sharded'}"]) == 0
    assert (tmp_path / "sharded" / "pdm_score.csv").read_text() == \
        (tmp_path / "run" / "human" / "pdm_score.csv").read_text()


def test_submission_refuses_privileged_agents_and_writes_a_valid_pickle(tmp_path, capsys):
    from navsim_io.pdm.submission import load_submission
    from tests.eval_world_fixtures import write_straight_dataset

    write_straight_dataset(tmp_path / "data")
    common = [f"data_root={tmp_path / 'data'}", f"exp_root={tmp_path / 'exp'}", "progress=false", "mode=submission"]
    cli = _cli()
    assert cli.main(["agent=human", *common]) == 2
    assert "privileged" in capsys.readouterr().err
    assert cli.main(["agent=constant_velocity", *common]) == 1  # metadata missing -> validation error
    assert "'team_name' must be a non-empty string" in capsys.readouterr().err
    target = tmp_path / "sub.pkl"
    meta = ["submission.team_name=t", "submission.authors=[A B]", "submission.email=a@b.cd",
            "submission.institution=i", "submission.country=c", f"submission.path={target}"]
    assert cli.main(["agent=constant_velocity", *common, *meta]) == 0
    info, predictions = load_submission(target)
    assert info.team_name == "t" and len(predictions) == 4
