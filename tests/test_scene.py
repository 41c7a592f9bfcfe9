"""Scene pooling: the offsets' least squares by hand, exact on a noise-free ring, better than the per-vehicle
smoother on a noisy one, calibrated stds, the fall-back where a neighbour has no rows, and the gaps the safety
cap pins on a real SUMO episode."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from character_rl.env.safety import SafetyConfig, acceleration_cap
from character_rl.inference.scene import (
    _CapRows,
    _fitted,
    _Gaps,
    _pairs,
    _Rows,
    _Speeds,
    has_neighbours,
    scene_states,
)
from character_rl.inference.smoothing import SmootherConfig, smooth_trajectories
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import policy_env_config
from character_rl.trajectories.drive import Recording
from character_rl.trajectories.rollout import RolloutSpec, record_recordings
from character_rl.trajectories.schema import NEIGHBOUR_COLUMNS, OBS_PHYS_COLUMNS, STATE_STD_COLUMNS, TrajectoryMeta
from character_rl.trajectories.table import recordings_frame
from tests.helpers import META, PER_VEHICLE, RING_M, drive_ring, meta_with, ring_recording

SLOTS = [c[3:] for c in NEIGHBOUR_COLUMNS]


def _slot_values(df: pd.DataFrame, kind: str) -> np.ndarray:
    return df[[f"o_{kind}_{slot}" for slot in SLOTS]].to_numpy()


def test_pair_normal_equations_by_hand() -> None:
    # y0 = b1 - b0 with weight 2, y1 = 3 (b2 - b1) with weight 1: w x^2 and w x y per observation.
    normal, rhs = _pairs(3, np.array([0, 1]), np.array([1, 2]), np.array([2.0, 9.0]), np.array([2.0 * 0.5, 3.0 * 4.0]))
    np.testing.assert_array_equal(normal, [[2, -2, 0], [-2, 11, -9], [0, -9, 9]])
    np.testing.assert_array_equal(rhs, [-1.0, 1.0 - 12.0, 12.0])


def test_two_cars_speeds_and_gaps_are_the_least_squares_of_what_both_saw() -> None:
    # One lane, two cars, one step (no gap drift to learn from): each sees its own speed (3.2 and 2.9 m/s) and
    # the other as leader and as follower (dv -0.1 as car a sees it, +0.1 as b does: four rows). Least squares
    # over (v_a - 3.2)^2 + (v_b - 2.9)^2 + 4 (v_b - v_a + 0.1)^2 (equal weights): v_a + v_b = 6.1 and
    # 9 (v_b - v_a) = -1.1, so v = (28 / 9, 26.9 / 9). Each gap is the mean of the two views of it: a -> b seen
    # as 100 (a's leader) and 102 (b's follower), b -> a as 186 and 190.
    seen = {"a": (3.2, -0.1, 100.0, 190.0, "b"), "b": (2.9, 0.1, 186.0, 102.0, "a")}
    rows = [{"episode": 0, "step": 0, "vehicle_id": vid, "is_agent": True, "accel_observed_mps2": 0.0,
             "lane_change_observed": 0, "o_v": v,
             "o_k": 0, **{f"o_{kind}_{s}": 0.0 for kind in ("dv", "dp") for s in SLOTS}, "o_dv_lS": dv, "o_dv_fS": dv,
             "o_dp_lS": ahead, "o_dp_fS": behind, **{f"nb_{s}": other if s in ("lS", "fS") else "" for s in SLOTS}}
            for vid, (v, dv, ahead, behind, other) in seen.items()]
    meta = meta_with(n_lanes=1)
    states = scene_states(pd.DataFrame(rows), meta, noise_std=0.01)
    np.testing.assert_allclose(states.speed, [28 / 9, 26.9 / 9], rtol=1e-9)
    np.testing.assert_allclose(states.dv[:, [1, 4]], [[-1.1 / 9] * 2, [1.1 / 9] * 2], rtol=1e-9)
    np.testing.assert_allclose(states.gap[:, [1, 4]], [[101.0, 188.0], [188.0, 101.0]])
    assert states.settled[:, [1, 4]].all() and not states.settled[:, [0, 2, 3, 5]].any()
    assert states.nobody[:, [0, 2, 3, 5]].all()


def test_a_noise_free_ring_is_pooled_exactly() -> None:
    clean = recordings_frame([ring_recording()], META)
    assert has_neighbours(clean)
    states = scene_states(clean, META)
    np.testing.assert_allclose(states.speed, clean["o_v"], atol=1e-6)
    settled, gap = states.settled, _slot_values(clean, "dp")
    assert settled.mean() > 0.6
    np.testing.assert_allclose(states.dv[settled], _slot_values(clean, "dv")[settled], atol=1e-6)
    # Exact where the cars do not overlap; where they do (the gap clamps at 0) the fit has only the rows it puts
    # above 0 to go by, which left up to 0.7 m on 4 of the 624 such entries.
    apart = settled & (gap > 0)
    np.testing.assert_allclose(states.gap[apart], gap[apart], atol=1e-4)
    overlap = settled & (gap == 0)
    assert overlap.sum() > 500 and np.abs(states.gap[overlap]).max() < 1.0
    assert (states.gap[overlap] == 0).mean() > 0.99


def _synthetic(position: np.ndarray, lane: np.ndarray, speed: np.ndarray, n_lanes: int, steps: int,
               changes: dict[int, tuple[int, int]] | None = None) -> pd.DataFrame:
    """The noise-free trajectory table of cars at constant speed on a ring (lane changes: step -> (car, lane))."""
    return recordings_frame([drive_ring(position, lane, speed, n_lanes, steps, changes=changes)],
                            meta_with(n_lanes=n_lanes))


def test_a_pair_that_meets_again_shares_one_block() -> None:
    # car0 follows car1 in lane 0; car2 cuts in between them at step 100 and leaves at step 200.
    clean = _synthetic(np.array([0.0, 60.0, 30.0]), np.array([0, 0, 1]), np.full(3, 3.0), 2, 300,
                       {100: (2, 0), 200: (2, 1)})
    meta = meta_with(n_lanes=2)
    states = scene_states(clean, meta)
    ahead = (clean["vehicle_id"] == "car0").to_numpy()
    block = states.block[ahead, 1]  # car0's same-lane leader
    steps = clean.loc[ahead, "step"].to_numpy()
    assert (clean.loc[ahead, "nb_lS"].to_numpy()[(steps > 101) & (steps < 200)] == "car2").all()
    before, after = block[steps < 100], block[steps > 202]
    assert len(set(before)) == 1 and set(before) == set(after)
    np.testing.assert_allclose(states.gap[ahead, 1], clean.loc[ahead, "o_dp_lS"], atol=1e-4)


def test_passing_a_car_alone_in_its_lane_keeps_the_pooling_exact() -> None:
    # Lane 1 holds one slow car; two cars in lane 0 pass it. To them it is leader and follower at once, and the
    # gap to it as a leader jumps by the ring's length as they pass: those slots are left to the smoother.
    clean = _synthetic(np.array([0.0, 150.0, 20.0]), np.array([0, 0, 1]), np.array([4.0, 4.0, 2.0]), 2, 300)
    meta = meta_with(n_lanes=2)
    states = scene_states(clean, meta)
    first = (clean["vehicle_id"] == "car0").to_numpy()
    assert not states.settled[first][:, [0, 3]].any()  # the slow car, alone in lane 1, seen from car0
    np.testing.assert_allclose(states.speed, clean["o_v"], atol=1e-6)
    apart = states.settled & (_slot_values(clean, "dp") > 0)
    np.testing.assert_allclose(states.gap[apart], _slot_values(clean, "dp")[apart], atol=1e-4)


def test_pooling_a_noisy_ring_beats_the_per_vehicle_smoother_with_calibrated_stds() -> None:
    recording = ring_recording()
    clean = recordings_frame([recording], META)
    noisy = recordings_frame([recording], META, noise_std=0.05, seed=4)
    pooled, alone = smooth_trajectories(noisy, META), smooth_trajectories(noisy, META, PER_VEHICLE)
    # Measured (9 cars, 400 steps): rms errors own speed 0.022 / 0.012, dv 0.105 / 0.013 m/s, gaps 1.56 / 0.80 m
    # (alone / pooled); 96 / 98 % of the pooled dv / gap errors within 2 std, 74 / 70 % within 1.
    for kind, factor in (("v", 1.5), ("dv", 5.0), ("dp", 1.5)):
        names = ["o_v"] if kind == "v" else [f"o_{kind}_{s}" for s in SLOTS]
        errors = [np.sqrt(np.mean((out[names].to_numpy() - clean[names].to_numpy()) ** 2)) for out in (pooled, alone)]
        assert errors[0] < errors[1] / factor, (kind, errors)
    for kind in ("dv", "dp"):
        std = pooled[[f"sd_{kind}_{s}" for s in SLOTS]].to_numpy()
        err = np.abs(_slot_values(pooled, kind) - _slot_values(clean, kind))
        known = std > 0
        assert (err[known] < 2.0 * std[known]).mean() > 0.85 and (err[known] < std[known]).mean() < 0.85, kind


def test_a_neighbour_without_rows_is_left_to_the_per_vehicle_smoother() -> None:
    noisy = recordings_frame([ring_recording()], META, noise_std=0.05, seed=4)
    partial = noisy[noisy["vehicle_id"] != "car3"].reset_index(drop=True)
    states = scene_states(partial, META)
    names_car3 = (partial[list(NEIGHBOUR_COLUMNS)] == "car3").to_numpy()
    assert names_car3.any() and not states.settled[names_car3].any()
    pooled, alone = smooth_trajectories(partial, META), smooth_trajectories(partial, META, PER_VEHICLE)
    for kind in ("dv", "dp"):
        np.testing.assert_array_equal(_slot_values(pooled, kind)[names_car3], _slot_values(alone, kind)[names_car3])


def test_a_vehicle_alone_is_pooled_with_nobody() -> None:
    noisy = recordings_frame([ring_recording(steps=60)], META, noise_std=0.05, seed=1)
    alone = noisy[noisy["vehicle_id"] == "car0"].assign(**dict.fromkeys(NEIGHBOUR_COLUMNS, ""))
    states = scene_states(alone, META)
    assert not states.settled.any() and states.nobody.all() and np.isfinite(states.speed).all()
    pooled, by_itself = smooth_trajectories(alone, META), smooth_trajectories(alone, META, PER_VEHICLE)
    assert (pooled.index == alone.index).all()
    # its own speed is what the per-vehicle smoother makes of its rows alone ...
    np.testing.assert_allclose(pooled["o_v"], by_itself["o_v"], rtol=0, atol=1e-9)
    assert (pooled["sd_v"] > 0).all()  # with its uncertainty (the scene estimates the noise its own way)
    # ... and, named nobody, every slot is open road (the range, dv 0) or, right of lane 0, a wall: exact
    assert (alone["o_k"] == 0).all()
    open_road, wall = [s for s in SLOTS if not s.endswith("R")], [s for s in SLOTS if s.endswith("R")]
    assert (pooled[[f"o_dp_{s}" for s in open_road]] == RING_M).all().all()
    assert (pooled[[f"o_dp_{s}" for s in wall]] == 0.0).all().all()
    assert (pooled[[f"o_dv_{s}" for s in SLOTS]] == 0.0).all().all()
    assert (pooled[list(STATE_STD_COLUMNS)] == 0.0).all().all()
    untouched = ["step", "vehicle_id", "accel_observed_mps2", "lane_change_observed", *NEIGHBOUR_COLUMNS]
    pd.testing.assert_frame_equal(pooled[untouched], alone[untouched])


def test_scene_pooling_without_neighbour_columns_is_refused_and_the_smoother_does_without() -> None:
    noisy = recordings_frame([ring_recording(steps=60)], META, noise_std=0.05, seed=4).drop(
        columns=list(NEIGHBOUR_COLUMNS))
    with pytest.raises(ValueError, match="nb_lL"):
        scene_states(noisy, META)
    pd.testing.assert_frame_equal(smooth_trajectories(noisy, META), smooth_trajectories(noisy, META, PER_VEHICLE))
    assert SmootherConfig().scene


@pytest.fixture(scope="module")
def sumo_episode() -> tuple[list[Recording], TrajectoryMeta]:
    """One 1000-step SUMO episode of the shipped policy's default mix (12 agents with random characters, 9
    SUMO cars), with the safety layer."""
    policy = Policy.default()
    return record_recordings(policy, policy_env_config(policy), RolloutSpec(episodes=1, steps=1000, seed=2),
                             progress=False)


def _leader_gap_error(table: pd.DataFrame, clean: pd.DataFrame, rows: np.ndarray) -> float:
    """rms error (m) of the same-lane leader's gap over ``rows``."""
    return float(np.sqrt(np.mean((table["o_dp_lS"].to_numpy() - clean["o_dp_lS"].to_numpy())[rows] ** 2)))


def test_the_safety_cap_bounds_every_agent_leader_gap_and_pins_the_capped_ones(
        sumo_episode: tuple[list[Recording], TrajectoryMeta]) -> None:
    recs, meta = sumo_episode
    clean = recordings_frame(recs, meta)
    # The bound inverted from the agents' own accelerations holds on SUMO's states to round-off, and with
    # equality on the steps the cap held the car.
    rows = _Rows.of(clean, meta.dt_s)
    gaps = _Gaps.of(rows, clean[list(OBS_PHYS_COLUMNS)].to_numpy())
    speeds = _Speeds.of(rows, gaps, clean[list(OBS_PHYS_COLUMNS)].to_numpy())
    fit, gaps, state = _fitted(speeds, gaps, meta, None, reject=False)
    caps = _CapRows.of(clean, gaps, meta)
    implied, bounded = caps.implied(fit, speeds, gaps, state.keep_gap, meta)
    true_gap = gaps.observed
    assert bounded.sum() > 1000
    assert (implied[bounded] - true_gap[bounded]).max() < 1e-6
    assert np.mean(np.abs(implied[bounded] - true_gap[bounded]) < 1e-6) > 0.01
    # Noise-free, pooling with the cap stays exact; with noise, the cap pins the gaps of the steps it held an
    # agent (measured at 0.02: 0.009 m rms there against 0.23 m without it, 0.234 against 0.245 m over all the
    # agents' leader gaps).
    pooled = smooth_trajectories(clean, meta)
    apart = clean["o_dp_lS"].to_numpy() > 0
    np.testing.assert_allclose(pooled["o_dp_lS"][apart], clean["o_dp_lS"][apart], atol=1e-4)
    cap = acceleration_cap(clean[list(OBS_PHYS_COLUMNS)].to_numpy(), meta.dt_s, SafetyConfig(**meta.safety),
                           lane_change=clean["lane_change_observed"].to_numpy(), sensing_range_m=meta.sensing_range_m)
    agent = clean["is_agent"].to_numpy(dtype=bool)
    held = agent & (np.abs(clean["accel_observed_mps2"].to_numpy() - cap) < 1e-6)
    assert held.sum() > 100
    noisy = recordings_frame(recs, meta, noise_std=0.02, seed=1)
    uncapped = TrajectoryMeta(**{**meta.__dict__, "safety": None})
    with_cap, without = smooth_trajectories(noisy, meta), smooth_trajectories(noisy, uncapped)
    assert _leader_gap_error(with_cap, clean, held) < 0.1 * _leader_gap_error(without, clean, held)
    assert _leader_gap_error(with_cap, clean, agent) < _leader_gap_error(without, clean, agent)
