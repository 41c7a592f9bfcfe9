"""The safety layer on hand-computed Krauss numbers: the acceleration cap and lane-change refusal."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from character_rl.env.layout import OBS_DIM, OBS_INDEX
from character_rl.env.safety import SafetyConfig, acceleration_cap, apply_safety, lane_change_feasible

CONFIG = SafetyConfig()  # tau = 1 s, b = 4.5 m/s^2, emergency 9 m/s^2, min_gap 2.5 m
DT = 0.1
RANGE = 300.0


def _obs(v: float = 5.0, lane: int = 1, **neighbours: float) -> np.ndarray:
    """One physical observation: every neighbour at the sensing range (nobody) unless given, e.g. dp_lS=10.5."""
    obs = np.zeros(OBS_DIM)
    obs[OBS_INDEX["v"]] = v
    obs[OBS_INDEX["k"]] = lane
    for name in ("dp_lL", "dp_lS", "dp_lR", "dp_fL", "dp_fS", "dp_fR"):
        obs[OBS_INDEX[name]] = RANGE
    for name, value in neighbours.items():
        obs[OBS_INDEX[name]] = value
    return obs[None, :]


def test_cap_is_krauss_safe_speed_behind_the_leader() -> None:
    # v = 5, leader 10.5 m ahead at 3 m/s: g = 8, v_safe = -4.5 + sqrt(4.5^2 + 3^2 + 2*4.5*8) = -4.5 + sqrt(101.25)
    v_safe = -4.5 + math.sqrt(101.25)  # 5.5623 m/s
    cap = acceleration_cap(_obs(v=5.0, dp_lS=10.5, dv_lS=-2.0), DT, CONFIG)
    np.testing.assert_allclose(cap, [(v_safe - 5.0) / DT])
    assert cap[0] == pytest.approx(5.62306, abs=1e-5)


def test_cap_is_zero_at_the_secure_gap() -> None:
    # Leader at the ego's speed 5 m/s, 7.5 m ahead: g = 5, v_safe = -4.5 + sqrt(20.25 + 25 + 45) = 5 exactly.
    assert acceleration_cap(_obs(v=5.0, dp_lS=7.5), DT, CONFIG)[0] == pytest.approx(0.0, abs=1e-12)


def test_cap_never_asks_for_more_than_emergency_braking() -> None:
    # Stopped leader at min_gap: v_safe = 0, (0 - 5)/0.1 = -50 m/s^2 -> floored at -9.
    assert acceleration_cap(_obs(v=5.0, dp_lS=2.5, dv_lS=-5.0), DT, CONFIG)[0] == -9.0


def test_cap_never_asks_for_a_negative_speed() -> None:
    # Slow ego, stopped leader inside min_gap: v_safe = 0, cap = -0.5/0.1 = -5 (the speed just reaches 0).
    assert acceleration_cap(_obs(v=0.5, dp_lS=1.0, dv_lS=-0.5), DT, CONFIG)[0] == pytest.approx(-5.0)


def test_no_leader_in_range_gives_no_cap() -> None:
    obs = _obs(v=5.0)
    assert acceleration_cap(obs, DT, CONFIG, sensing_range_m=RANGE)[0] == np.inf
    # Without the range, the gap of 300 m reads as a far leader: a finite cap that never binds.
    assert 100.0 < acceleration_cap(obs, DT, CONFIG)[0] < np.inf


def test_disabled_layer_has_no_cap() -> None:
    off = SafetyConfig(enabled=False)
    assert acceleration_cap(_obs(v=5.0, dp_lS=0.0), DT, off)[0] == np.inf


def test_cap_is_vectorised_over_vehicles() -> None:
    obs = np.concatenate([_obs(v=5.0, dp_lS=10.5, dv_lS=-2.0), _obs(v=5.0, dp_lS=7.5), _obs(v=5.0)])
    cap = acceleration_cap(obs, DT, CONFIG, sensing_range_m=RANGE)
    np.testing.assert_allclose(cap, [5.62305899, 0.0, np.inf], atol=1e-7)


def test_keeping_the_lane_is_always_feasible() -> None:
    obs = _obs(v=5.0, lane=0, dp_lL=0.0, dp_fL=0.0, dp_lR=0.0, dp_fR=0.0)
    assert lane_change_feasible(obs, 0, 3, CONFIG)[0]


def test_lane_change_off_the_road_is_refused_even_when_disabled() -> None:
    right_edge, left_edge = _obs(lane=0), _obs(lane=2)
    for config in (CONFIG, SafetyConfig(enabled=False)):
        assert not lane_change_feasible(right_edge, -1, 3, config)[0]
        assert not lane_change_feasible(left_edge, +1, 3, config)[0]
        assert lane_change_feasible(right_edge, +1, 3, config)[0]


def test_lane_change_needs_the_secure_gap_to_the_new_leader() -> None:
    # Leader at the ego's speed: secure gap = 1 s * 5 m/s, plus the 2.5 m minimum = 7.5 m.
    assert lane_change_feasible(_obs(v=5.0, dp_lL=7.5), +1, 3, CONFIG)[0]
    assert not lane_change_feasible(_obs(v=5.0, dp_lL=7.4), +1, 3, CONFIG)[0]
    # Leader slower by 2 m/s: 2.5 + 5 + (25 - 9)/9 = 9.2778 m.
    assert lane_change_feasible(_obs(v=5.0, dp_lR=9.28, dv_lR=-2.0), -1, 3, CONFIG)[0]
    assert not lane_change_feasible(_obs(v=5.0, dp_lR=9.27, dv_lR=-2.0), -1, 3, CONFIG)[0]


def test_faster_follower_needs_a_longer_gap() -> None:
    # Follower at 7 m/s behind an ego at 5: 2.5 + 7 + (49 - 25)/9 = 12.1667 m.
    assert not lane_change_feasible(_obs(v=5.0, dp_fL=12.16, dv_fL=2.0), +1, 3, CONFIG)[0]
    assert lane_change_feasible(_obs(v=5.0, dp_fL=12.17, dv_fL=2.0), +1, 3, CONFIG)[0]
    # The same 10 m gap is enough for a follower at the ego's speed (7.5 m) or a stopped one (2.5 m).
    assert lane_change_feasible(_obs(v=5.0, dp_fL=10.0), +1, 3, CONFIG)[0]
    assert lane_change_feasible(_obs(v=5.0, dp_fL=2.5, dv_fL=-5.0), +1, 3, CONFIG)[0]


def test_gap_at_a_short_sensing_range_means_nobody_there() -> None:
    obs = _obs(v=5.0, dp_lL=5.0, dp_fL=5.0)  # 5 m gaps: unsafe as real cars ...
    assert not lane_change_feasible(obs, +1, 3, CONFIG)[0]
    assert lane_change_feasible(obs, +1, 3, CONFIG, sensing_range_m=5.0)[0]  # ... but the range is 5 m


def test_executed_lane_change_is_capped_behind_the_new_leader() -> None:
    # Same lane is open; the left lane's leader sits exactly at the secure gap (cap 0 behind it).
    obs = _obs(v=5.0, dp_lL=7.5)
    result = apply_safety(obs, 1.0, +1, 3, DT, CONFIG, sensing_range_m=RANGE)
    assert result.lane_change[0] == 1 and not result.lane_refused[0]
    assert result.accel_mps2[0] == pytest.approx(0.0, abs=1e-12) and result.accel_capped[0]


def test_refused_lane_change_keeps_the_lane_and_the_same_lane_cap() -> None:
    obs = _obs(v=5.0, dp_lS=10.5, dv_lS=-2.0, dp_lL=3.0)
    result = apply_safety(obs, 1.0, +1, 3, DT, CONFIG, sensing_range_m=RANGE)
    assert result.lane_change[0] == 0 and result.lane_refused[0]
    assert result.accel_mps2[0] == 1.0 and not result.accel_capped[0]  # 1 < 5.62 behind the same-lane leader


def test_apply_safety_lowers_only_commands_above_the_cap() -> None:
    obs = np.concatenate([_obs(v=5.0, dp_lS=7.5), _obs(v=5.0, dp_lS=7.5), _obs(v=5.0, dp_lS=2.5, dv_lS=-5.0)])
    result = apply_safety(obs, np.array([1.0, -1.0, -1.0]), 0, 3, DT, CONFIG)
    np.testing.assert_allclose(result.accel_mps2, [0.0, -1.0, -9.0], atol=1e-12)
    np.testing.assert_array_equal(result.accel_capped, [True, False, True])
    np.testing.assert_array_equal(result.lane_refused, [False, False, False])


def test_disabled_layer_passes_commands_through_except_off_the_road() -> None:
    off = SafetyConfig(enabled=False)
    obs = np.concatenate([_obs(v=5.0, lane=1, dp_lS=0.0, dp_lL=0.0, dp_fL=0.0), _obs(v=5.0, lane=0)])
    result = apply_safety(obs, np.array([1.0, 0.5]), np.array([+1, -1]), 3, DT, off)
    np.testing.assert_array_equal(result.accel_mps2, [1.0, 0.5])
    np.testing.assert_array_equal(result.accel_capped, [False, False])
    np.testing.assert_array_equal(result.lane_change, [1, 0])
    np.testing.assert_array_equal(result.lane_refused, [False, True])


@settings(max_examples=200)
@given(
    v=st.floats(0, 15),
    gap=st.floats(0, 100),
    v_leader=st.floats(0, 15),
    accel=st.floats(-5, 5),
)
def test_applied_acceleration_keeps_speed_at_or_below_safe_speed(
    v: float, gap: float, v_leader: float, accel: float
) -> None:
    result = apply_safety(_obs(v=v, dp_lS=gap, dv_lS=v_leader - v), accel, 0, 3, DT, CONFIG)
    v_safe = -4.5 + math.sqrt(4.5**2 + v_leader**2 + 2 * 4.5 * max(gap - 2.5, 0.0))
    a = result.accel_mps2[0]
    assert a <= accel
    assert v + a * DT <= v_safe + 1e-9 or a == -9.0  # safe, or braking as hard as allowed
    assert v + a * DT >= -1e-9 or a == accel  # the layer itself never asks for a negative speed


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"decel_mps2": 0.0}, "decel_mps2"),
        ({"emergency_decel_mps2": 3.0}, "emergency_decel_mps2"),
        ({"min_gap_m": -1.0}, "min_gap_m"),
        ({"lane_change_headway_s": -0.1}, "lane_change_headway_s"),
    ],
)
def test_bad_safety_config_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SafetyConfig(**kwargs)


def test_bad_lane_change_and_step_are_rejected() -> None:
    with pytest.raises(ValueError, match="lane_change"):
        apply_safety(_obs(), 0.0, 2, 3, DT, CONFIG)
    with pytest.raises(ValueError, match="dt_s"):
        acceleration_cap(_obs(), 0.0, CONFIG)
    with pytest.raises(ValueError, match="obs_phys"):
        acceleration_cap(np.zeros((2, 13)), DT, CONFIG)
