"""Acceptance: every scenario reproduces the official NAVSIM scorer's sub-scores (v1.1 PDMS and v2 EPDMS).

Discrete sub-scores must be identical, continuous ones (ego_progress, score) within 1e-4. The expected files were
produced by the official scorer on exactly these inputs (tests/data/scenarios/README.md).
"""

import json
from pathlib import Path

import pytest

from navsim_io.pdm.scenario import load_scenario
from navsim_io.pdm.scorer import score_proposals

DATA = Path(__file__).parent / "data" / "scenarios"
SCENARIOS = sorted(p.stem for p in DATA.glob("*.json"))
DISCRETE = {
    "v1.1": ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
             "time_to_collision_within_bound", "comfort"),
    "v2": ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
           "time_to_collision_within_bound", "comfort", "traffic_light_compliance", "lane_keeping",
           "history_comfort"),
}
CONTINUOUS = ("ego_progress", "score")

_WORLDS: dict = {}


def _scenario(name, metric):
    if (name, metric) not in _WORLDS:
        _WORLDS[name, metric] = load_scenario(DATA / f"{name}.json", metric)
    return _WORLDS[name, metric]


def _cases():
    for metric in ("v1.1", "v2"):
        for name in SCENARIOS:
            yield pytest.param(name, metric, id=f"{name}-{metric}")


def test_scenarios_present():
    assert len(SCENARIOS) == 38
    for name in SCENARIOS:
        for metric in ("v1.1", "v2"):
            assert (DATA / "expected" / f"{name}.{metric}.json").exists()


@pytest.mark.parametrize("name, metric", list(_cases()))
def test_scenario_matches_official(name, metric):
    expected = json.loads((DATA / "expected" / f"{name}.{metric}.json").read_text())
    sc = _scenario(name, metric)
    got = score_proposals(sc.world, sc.candidate[None], metric, sc.candidate_interval_s)[0]
    mismatches = [f"{k}: got {got[k]} expected {expected[k]}" for k in DISCRETE[metric] if got[k] != expected[k]]
    mismatches += [f"{k}: got {got[k]:.6f} expected {expected[k]:.6f}" for k in CONTINUOUS
                   if abs(got[k] - expected[k]) > 1e-4]
    assert not mismatches, "; ".join(mismatches)
