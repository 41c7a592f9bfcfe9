"""Every reward term on hand-computed numbers (default RewardConfig: s0 2 m, t* 1 s, |a_min a_max| = 1)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from character_rl.env.layout import OBS_DIM, OBS_INDEX
from character_rl.env.reward import (
    RewardConfig,
    follower_safety_term,
    lane_change_term,
    reward_terms,
    total_reward,
    velocity_term,
)

CONFIG = RewardConfig()
RANGE = 300.0


def test_velocity_term_hand_computed() -> None:
    r1 = velocity_term(np.array([3.5, 0.0, 7.0, 5.25, 2.625]), 3.5)
    np.testing.assert_allclose(r1, [1.0, 0.0, 0.0, 0.5, 0.75])


def test_velocity_term_rejects_non_positive_target() -> None:
    with pytest.raises(ValueError, match="v_target"):
        velocity_term(np.array([1.0]), 0.0)


def test_follower_safety_term_hand_computed() -> None:
    # Follower at 4 m/s closing at 2 m/s: s* = 2 + 4 * (1 + 2 / (2 * 1)) = 10 m.
    gaps = np.array([20.0, 10.0, 5.0, 4.0])
    r2 = follower_safety_term(gaps, 4.0, 2.0, CONFIG)
    # 1-(10/20)^2 = 0.75 -> 0;  1-1 = 0;  1-4 = -3;  1-6.25 = -5.25 -> floor -5
    np.testing.assert_allclose(r2, [0.0, 0.0, -3.0, -5.0])


def test_the_braking_term_of_s_star_takes_the_root_of_the_acceleration_bounds_product() -> None:
    # a in [-2, 2]: sqrt(|a_min a_max|) = 2, so s* = 2 + 4 * (1 + 2 / (2 * 2)) = 8 m and at a 4 m gap 1 - 4 = -3
    # (without the root, 2 |a_min a_max| = 8: s* = 7 m and R2 = -2.06)
    wide = RewardConfig(a_min_mps2=-2.0, a_max_mps2=2.0)
    np.testing.assert_allclose(follower_safety_term(np.array([4.0, 8.0]), 4.0, 2.0, wide), [-3.0, 0.0])


def test_slower_follower_needs_only_the_minimum_gap() -> None:
    # Follower at 2 m/s falling back at 4 m/s: the headway term 2*(1 - 2) < 0 is dropped, s* = s0 = 2 m.
    np.testing.assert_allclose(follower_safety_term(np.array([1.0, 2.0]), 2.0, -4.0, CONFIG), [-3.0, 0.0])


def test_no_follower_gives_zero_and_zero_gap_gives_the_floor() -> None:
    r2 = follower_safety_term(np.array([np.inf, 0.0]), np.array([9.0, 0.0]), np.array([9.0, 0.0]), CONFIG)
    np.testing.assert_array_equal(r2, [0.0, -5.0])
    # The floor even when s* = 0 (s0 = 0, stopped follower): 0/0 must not leak out as NaN.
    assert follower_safety_term(0.0, 0.0, 0.0, RewardConfig(s0_m=0.0)) == -5.0


def test_lane_change_into_less_room_is_punished() -> None:
    # 130 * 1 * 0.5 * (0.3 - 0.5) = -13
    r3 = lane_change_term(
        np.array([1, -1, 1, 0]), np.array([0.5, 0.5, 0.3, 0.5]), np.array([0.3, 0.3, 0.5, 0.1]), CONFIG
    )
    np.testing.assert_allclose(r3, [-13.0, -13.0, 0.0, 0.0])


def test_total_reward_weights_terms_by_character() -> None:
    # 1*0.5 + 2*(-3) + 3*(-13) - 0.1 = -44.6
    assert total_reward(np.array([1.0, 2.0, 3.0]), 0.5, -3.0, -13.0, -0.1) == pytest.approx(-44.6)
    c = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(total_reward(c, np.array([0.5, 0.5]), np.array([-3.0, -3.0]), 0.0, 0.0), [0.5, -3.0])


def test_total_reward_rejects_c_without_three_components() -> None:
    with pytest.raises(ValueError, match="c must have shape"):
        total_reward(np.ones(2), 1.0, 0.0, 0.0, 0.0)


def _obs(v: float, **entries: float) -> np.ndarray:
    obs = np.zeros(OBS_DIM)
    obs[OBS_INDEX["v"]] = v
    obs[OBS_INDEX["dp_lS"]] = obs[OBS_INDEX["dp_fS"]] = RANGE
    for name, value in entries.items():
        obs[OBS_INDEX[name]] = value
    return obs


def test_reward_terms_of_a_step_hand_computed() -> None:
    obs = np.stack([_obs(3.0, dp_lS=150.0), _obs(4.0, dp_lS=150.0), _obs(1.0)])
    obs_next = np.stack(
        [
            _obs(2.0, dp_lS=90.0, dp_fS=5.0, dv_fS=2.0),  # changed lane: less room, a follower closing in
            _obs(4.0, dp_lS=90.0),  # lane change refused: stays, its leader brakes; no follower
            _obs(0.0, dp_fS=0.0),  # crashed into by its follower
        ]
    )
    terms = reward_terms(
        obs_next,
        obs,
        lane_change_executed=np.array([1, 0, 0]),
        failed=np.array([False, True, False]),
        crashed=np.array([False, False, True]),
        v_target=4.0,
        sensing_range_m=RANGE,
        config=CONFIG,
    )
    expected = [
        [0.5, -3.0, -13.0, 0.0],  # R2: v_f = 2 + 2 = 4, s* = 10, 1 - 4 = -3;  R3: 130 * 0.5 * (0.3 - 0.5)
        [1.0, 0.0, 0.0, -0.1],
        [0.0, -5.0, 0.0, -10.0],
    ]
    np.testing.assert_allclose(terms, expected)


def test_follower_at_the_sensing_range_is_no_follower() -> None:
    # A 20 m range: a follower reported at 20 m closing fast would give R2 < 0 if it were real.
    obs = _obs(5.0, dp_lS=20.0, dp_fS=20.0, dv_fS=8.0)[None, :]
    terms = reward_terms(obs, obs, np.array([0]), np.array([False]), np.array([False]), 5.0, 20.0, CONFIG)
    assert terms[0, 1] == 0.0


@given(st.floats(0, 1e3), st.floats(0, 20), st.floats(-20, 20))
def test_follower_term_stays_between_floor_and_zero(gap: float, v_f: float, dv: float) -> None:
    r2 = follower_safety_term(gap, v_f, dv, CONFIG)
    assert -5.0 <= r2 <= 0.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"s0_m": -1.0}, "s0_m"),
        ({"r3_scale": -1.0}, "r3_scale"),
        ({"r_fail": 0.1}, "r_fail"),
        ({"crash_penalty": 1.0}, "crash_penalty"),
        ({"r2_floor": 1.0}, "r2_floor"),
        ({"a_min_mps2": 0.0}, "a_min_mps2"),
        ({"a_max_mps2": -2.0}, "a_max_mps2"),
    ],
)
def test_bad_reward_config_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        RewardConfig(**kwargs)
