"""Two-frame extended comfort (NAVSIM v2 EC, docs/pdm_score.md) against hand-computed values.

Signals are chosen so that the Savitzky-Golay features are known in closed form: a constant is smoothed to itself,
a linear acceleration a0 + s*t (p2 fits it exactly; the even window 8 evaluates it half a sample late) has
jerk s away from the edges, a heading w*t has yaw rate w and yaw acceleration 0. Frames are 0.5 s apart, so the
36 overlapping states are current[0:36] and previous[5:41].
"""

import numpy as np
import pytest

from navsim_io.pdm.comfort import extended_comfort_features, two_frame_extended_comfort
from navsim_io.pdm.score_parts import extended_score
from navsim_io.pdm.scorer import score_and_simulate, score_proposals
from navsim_io.pdm.world import STATE_AX, STATE_HEADING
from tests.eval_world_fixtures import straight_poses, straight_world

T = np.arange(41) * 0.1  # a frame's own times


def states(acc_x=0.0, heading=0.0) -> np.ndarray:
    out = np.zeros((41, 11))
    out[:, STATE_AX] = acc_x
    out[:, STATE_HEADING] = heading
    return out


def test_features_of_closed_form_signals():
    s = np.stack([states(acc_x=1.0 + 0.3 * T, heading=0.2 * T)])
    acc, jerk, yaw_rate, yaw_acc = extended_comfort_features(s)
    # even window 8: SciPy evaluates the fit half a sample late inside, the 'interp' edges (4 samples) are exact
    np.testing.assert_allclose(acc[0, 4:37], 1.0 + 0.3 * (T[4:37] + 0.05), atol=1e-8)
    np.testing.assert_allclose(acc[0, [0, 1, 2, 3, 37, 38, 39, 40]], 1.0 + 0.3 * T[[0, 1, 2, 3, 37, 38, 39, 40]],
                               atol=1e-8)
    np.testing.assert_allclose(jerk[0, 11:30], 0.3, atol=1e-7)  # windows of 15 that see only the shifted part
    np.testing.assert_allclose(yaw_rate[0], 0.2, atol=1e-8)
    np.testing.assert_allclose(yaw_acc[0], 0.0, atol=1e-7)


@pytest.mark.parametrize("delta, expected", [(0.69, 1.0), (0.71, 0.0)])
def test_acceleration_threshold(delta, expected):
    # constant accelerations: RMS of the smoothed-magnitude difference = |delta| (limit 0.7 m/s^2)
    assert two_frame_extended_comfort(states(1.0 + delta), states(1.0), 0.5)[0] == expected


@pytest.mark.parametrize("slope, expected", [(0.45, 1.0), (0.55, 0.0)])
def test_jerk_threshold(slope, expected):
    # the current plan's acceleration differs from the previous one by slope * (t' - 1.75) on the overlap
    # t' = 0 .. 3.5 s: jerk difference = slope (limit 0.5; away from the edges, where the window-8 half-sample
    # shift bends it by < 13 %), acceleration RMS ~ slope * std(t') = 1.04 * slope, below 0.7 in both cases
    previous = states(acc_x=2.0 + 0.2 * T)
    current = states(acc_x=2.0 + 0.2 * (T + 0.5) + slope * (T - 1.75))
    assert two_frame_extended_comfort(current, previous, 0.5)[0] == expected


@pytest.mark.parametrize("dw, expected", [(0.09, 1.0), (0.11, 0.0)])
def test_yaw_rate_threshold(dw, expected):
    assert two_frame_extended_comfort(states(heading=(0.3 + dw) * T), states(heading=0.3 * T), 0.5)[0] == expected


def test_yaw_acceleration_threshold():
    # heading 0.5 * c * t^2 has yaw acceleration c exactly (p2 fits it)
    _, _, _, yaw_acc = extended_comfort_features(states(heading=0.5 * 0.12 * T ** 2)[None])
    np.testing.assert_allclose(yaw_acc[0], 0.12, atol=1e-6)
    # a heading wobble A sin(3t) against a straight previous plan: yaw-rate RMS ~ 3A/sqrt2 stays below 0.1 while
    # the yaw-acceleration RMS ~ 9A/sqrt2 crosses 0.1 between A = 0.01 and A = 0.03
    for amplitude, expected in ((0.01, 1.0), (0.03, 0.0)):
        current = states(heading=amplitude * np.sin(3.0 * T))
        _, _, yaw_rate, yaw_acc = extended_comfort_features(current[None, :36])
        assert np.sqrt(np.mean(yaw_rate ** 2)) == pytest.approx(3 * amplitude / np.sqrt(2), rel=0.1)
        assert np.sqrt(np.mean(yaw_acc ** 2)) == pytest.approx(9 * amplitude / np.sqrt(2), rel=0.15)
        assert two_frame_extended_comfort(current, states(), 0.5)[0] == expected


def test_overlap_compares_the_same_absolute_times():
    # one continuous motion seen from two frames 0.5 s apart: identical on the overlap -> EC = 1, even though
    # the acceleration swings by +-2 m/s^2; comparing without the 5-step offset would fail
    previous = states(acc_x=3.0 + 2.0 * np.sin(2.0 * T))
    current = states(acc_x=3.0 + 2.0 * np.sin(2.0 * (T + 0.5)))
    assert two_frame_extended_comfort(current, previous, 0.5)[0] == 1.0
    assert two_frame_extended_comfort(current, previous, 0.5001)[0] == 1.0  # round(dt / 0.1) = 5
    assert two_frame_extended_comfort(current, previous, 0.3)[0] == 0.0  # wrong offset -> mismatch
    batch = two_frame_extended_comfort(np.stack([current, current]), np.stack([previous, states(1.0)]), 0.5)
    np.testing.assert_array_equal(batch, [1.0, 0.0])


@pytest.mark.parametrize("dt", [0.0, -0.5, 0.55, 0.6])
def test_interval_outside_navsim_assertion_is_rejected(dt):
    with pytest.raises(ValueError, match="0 < dt < 0.55"):
        two_frame_extended_comfort(states(), states(), dt)
    with pytest.raises(ValueError, match="one shape"):
        two_frame_extended_comfort(states(), states()[:40], 0.5)


def test_extended_score_weights():
    sub = {"no_at_fault_collisions": np.array([1.0, 1.0, 0.5]), "drivable_area_compliance": np.ones(3),
           "driving_direction_compliance": np.ones(3), "traffic_light_compliance": np.ones(3),
           "ego_progress": np.full(3, 0.8), "time_to_collision_within_bound": np.ones(3),
           "lane_keeping": np.ones(3), "history_comfort": np.zeros(3)}
    # 5 * 0.8 + 5 + 2 + 0 = 11, plus 2 * EC over 16; EC NaN -> weight 0 -> over 14
    np.testing.assert_allclose(extended_score(sub, np.array([1.0, np.nan, 0.0])), [13 / 16, 11 / 14, 0.5 * 11 / 16])
    np.testing.assert_allclose(extended_score(sub), [11 / 14, 11 / 14, 0.5 * 11 / 14])


def test_scorer_exposes_simulated_states_and_leaves_single_frame_ec_unset():
    world = straight_world()
    proposals = np.stack([straight_poses(5.0), straight_poses(3.0)])
    rows, simulated = score_and_simulate(world, proposals, "v2")
    assert simulated.shape == (2, 41, 11)
    np.testing.assert_array_equal(simulated[:, 0], np.broadcast_to(world.ego_state, (2, 11)))
    assert simulated[1, -1, 0] < simulated[0, -1, 0]  # the slower plan ends behind
    assert all(r["two_frame_extended_comfort"] is None for r in rows)
    assert rows == score_proposals(world, proposals, "v2")
    assert "two_frame_extended_comfort" not in score_proposals(world, proposals, "v1.1")[0]
