"""The merge rule (character_rl/env/merges.py) on hand-computed cases.

With SUMO's passenger-car defaults of SafetyConfig (least gap 2.5 m, headway 1 s, b = 4.5 m/s^2) a back car at v_b
behind a front one at v_f needs a bumper gap of 2.5 + v_b + (v_b^2 - v_f^2) / 9 (never less than 2.5).
"""

from __future__ import annotations

import numpy as np
import pytest

from character_rl.env import kernel
from character_rl.env.merges import merge_blocked, resolve_merges
from character_rl.env.reward import RewardConfig
from character_rl.env.safety import SafetyConfig

SAFETY = SafetyConfig()
LENGTH = 5.0


def _resolve(position: list[float], target: list[int], speed: list[float] | None = None,
             period: float | None = None, config: SafetyConfig = SAFETY) -> list[bool]:
    n = len(position)
    v = np.full(n, 5.0) if speed is None else np.array(speed)
    return resolve_merges(np.array(position), v, np.full(n, LENGTH), np.array(target), config, period).tolist()


def test_the_back_one_of_two_cars_merging_side_by_side_is_refused() -> None:
    # both at 5 m/s: need 2.5 + 5 = 7.5 m; 100 - 95 - 5 = 0 m
    assert _resolve([100.0, 95.0], [1, 1]) == [False, True]
    assert _resolve([95.0, 100.0], [1, 1]) == [True, False]  # the row order does not matter, the position does
    # 100 - 87.6 - 5 = 7.4 m < 7.5 m; 100 - 87.4 - 5 = 7.6 m
    assert _resolve([100.0, 87.6], [1, 1]) == [False, True]
    assert _resolve([100.0, 87.4], [1, 1]) == [False, False]


def test_a_faster_back_car_needs_its_braking_distance_too() -> None:
    # back 10 m/s behind front 4 m/s: need 2.5 + 10 + (100 - 16) / 9 = 21.83 m
    assert _resolve([100.0, 100.0 - 5.0 - 21.7], [2, 2], speed=[4.0, 10.0]) == [False, True]
    assert _resolve([100.0, 100.0 - 5.0 - 22.0], [2, 2], speed=[4.0, 10.0]) == [False, False]
    # front 10 behind... a slower back car: 2.5 + 4 + (16 - 100) / 9 < 2.5, so the least gap 2.5 m counts
    assert _resolve([100.0, 100.0 - 5.0 - 2.4], [2, 2], speed=[10.0, 4.0]) == [False, True]
    assert _resolve([100.0, 100.0 - 5.0 - 2.6], [2, 2], speed=[10.0, 4.0]) == [False, False]


def test_a_refused_car_blocks_nobody_and_other_lanes_do_not_count() -> None:
    # A at 100 executes; B at 97 is refused (gap -2 m); C at 86 is 9 m behind A (ok) and 6 m behind B (would not be)
    assert _resolve([100.0, 97.0, 86.0], [1, 1, 1]) == [False, True, False]
    assert _resolve([100.0, 97.0, 86.0], [1, 2, 0]) == [False, False, False]
    assert _resolve([100.0, 97.0], [1, -1]) == [False, False]  # -1: no lane change
    assert _resolve([100.0, 100.0, 100.0], [1, 1, 1]) == [False, True, True]  # level: the lower row first


def test_on_the_ring_the_positions_wrap() -> None:
    # 3 m is 5 m ahead of 298 m on a 300 m ring: gap 0 m
    assert _resolve([298.0, 3.0], [0, 0], period=300.0) == [True, False]
    assert _resolve([298.0, 3.0], [0, 0]) == [False, False]  # on an open road 298 m is far ahead
    assert _resolve([150.0, 10.0, 290.0], [0, 0, 0], period=300.0) == [False, False, False]


def test_with_the_layer_off_nothing_is_refused() -> None:
    assert _resolve([100.0, 100.0], [1, 1], config=SafetyConfig(enabled=False)) == [False, False]


def test_merge_blocked_says_which_side_a_merge_just_ahead_closes() -> None:
    # car 0 changed into lane 1 at 100 m. Side lanes are (right, left) keys.
    position = np.array([100.0, 95.0, 105.0, 80.0, 95.0])
    sides = np.array([[1, -1], [1, -1], [-1, 1], [1, -1], [2, 0]])
    merged = np.array([1, -1, -1, -1, -1])
    blocked = merge_blocked(position, np.full(5, 5.0), np.full(5, LENGTH), sides, merged, SAFETY)
    assert blocked.tolist() == [
        [False, False],  # the merger itself
        [True, False],  # 0 m behind it, its right lane is lane 1
        [False, False],  # ahead of it
        [False, False],  # 15 m behind it: enough
        [False, False],  # 0 m behind it, but lanes 2 and 0 at its sides
    ]
    none = merge_blocked(position, np.full(5, 5.0), np.full(5, LENGTH), sides, np.full(5, -1), SAFETY)
    assert not none.any()


@pytest.mark.parametrize("period", [None, 120.0])
def test_every_change_the_rule_refuses_is_one_merge_blocked_reports(period: float | None) -> None:
    """What the observer model reads (merge_blocked, from the executed changes) agrees with the rule on random
    scenes: a refused change is blocked on its side, an executed one is not blocked by any car ahead."""
    rng = np.random.default_rng(0)
    n_lanes = 3
    for _ in range(300):
        n = int(rng.integers(2, 12))
        position = rng.uniform(0.0, 60.0 if period is None else period, n)
        speed, lane = rng.uniform(0.0, 12.0, n), rng.integers(0, n_lanes, n)
        direction = rng.integers(-1, 2, n)
        sides = np.stack([np.where(lane > 0, lane - 1, -1), np.where(lane < n_lanes - 1, lane + 1, -1)], axis=1)
        target = np.where(direction > 0, sides[:, 1], np.where(direction < 0, sides[:, 0], -1))
        refused = resolve_merges(position, speed, np.full(n, LENGTH), target, SAFETY, period)
        merged = np.where(refused, -1, target)
        blocked = merge_blocked(position, speed, np.full(n, LENGTH), sides, merged, SAFETY, period)
        side = (direction > 0).astype(int)
        moving = target >= 0
        assert (blocked[np.arange(n), side][moving] == refused[moving]).all()


@pytest.mark.parametrize("period", [None, 120.0])
def test_the_compiled_merge_rule_equals_the_reference(period: float | None) -> None:
    """kernel.merges (what the env steps with) against resolve_merges and merge_blocked on random scenes."""
    rng = np.random.default_rng(1)
    c = kernel.pack_constants(RewardConfig(), SAFETY, dt_s=0.1, v_max_mps=10.0, lane_change_W=1, n_lanes=3,
                              sensing_range_m=100.0, backstop_tolerance_mps2=0.05)
    for _ in range(300):
        n = int(rng.integers(1, 14))
        position = rng.uniform(0.0, 50.0 if period is None else period, n)
        position[rng.random(n) < 0.2] = position[0]  # some level with another
        speed, length, lane = rng.uniform(0.0, 12.0, n), rng.uniform(4.0, 8.0, n), rng.integers(0, 3, n)
        direction = rng.integers(-1, 2, n)
        sides = np.stack([np.where(lane > 0, lane - 1, -1), np.where(lane < 2, lane + 1, -1)], axis=1)
        target = np.where(direction > 0, sides[:, 1], np.where(direction < 0, sides[:, 0], -1))
        refused = resolve_merges(position, speed, length, target, SAFETY, period)
        blocked = merge_blocked(position, speed, length, sides, np.where(refused, -1, target), SAFETY, period)
        got_refused, got_blocked = kernel.merges(position, speed, length, sides, direction, c, period)
        assert np.array_equal(got_refused, refused) and np.array_equal(got_blocked, blocked)
