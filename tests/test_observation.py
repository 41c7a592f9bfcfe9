"""Observations on small hand-drawn rings, checked number by number, and the scaling round trip."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from character_rl.env.layout import OBS_DIM, OBS_INDEX
from character_rl.env.observation import ring_neighbours, ring_observations, scale_observation, unscale_observation

# A 100 m ring with 3 lanes, lane 2 empty.   A, B in lane 0; C, D in lane 1 (D just past the seam).
#   name   pos   lane  speed  length
RING = {
    "A": (10.0, 0, 3.0, 5.0),
    "B": (30.0, 0, 4.0, 5.0),
    "C": (95.0, 1, 2.0, 4.0),
    "D": (12.0, 1, 5.0, 5.0),
}
# Worked out by hand from the definitions in the module docstring; order = layout.OBS_NAMES.
#            v  dv_lL dv_lS dv_lR dv_fL dv_fS dv_fR dp_lL dp_lS dp_lR dp_fL dp_fS dp_fR  k
EXPECTED = {
    "A": [3, 2, 1, 0, -1, 1, 0, 0, 15, 0, 10, 75, 0, 0],
    "B": [4, -2, -1, 0, 1, -1, 0, 61, 75, 0, 13, 15, 0, 0],
    "C": [2, 0, 3, 1, 0, 3, 2, 100, 12, 10, 100, 79, 61, 1],
    "D": [5, 0, -3, -1, 0, -3, -2, 100, 79, 13, 100, 12, 0, 1],
}


def _observe(vehicles: dict, ring_length_m: float = 100.0, n_lanes: int = 3, sensing_range_m: float = 100.0):
    pos, lane, speed, length = (np.array(column) for column in zip(*vehicles.values(), strict=True))
    return ring_observations(pos, lane, speed, length, ring_length_m, n_lanes, sensing_range_m)


def test_hand_drawn_ring_matches_hand_computed_observations() -> None:
    obs = _observe(RING)
    np.testing.assert_allclose(obs, np.array(list(EXPECTED.values()), dtype=float))


# Who the neighbours are (rows of RING; -1: a wall or nobody), slots lL lS lR fL fS fR, worked out by hand.
EXPECTED_NEIGHBOURS = {
    "A": [3, 1, -1, 2, 1, -1],
    "B": [2, 0, -1, 3, 0, -1],
    "C": [-1, 3, 0, -1, 3, 1],
    "D": [-1, 2, 1, -1, 2, 0],
}


def test_hand_drawn_ring_has_hand_found_neighbours() -> None:
    pos, lane, speed, length = (np.array(column) for column in zip(*RING.values(), strict=True))
    obs, who = ring_neighbours(pos, lane, speed, length, 100.0, 3, 100.0)
    np.testing.assert_allclose(obs, np.array(list(EXPECTED.values()), dtype=float))  # the hand-computed table
    np.testing.assert_array_equal(who, np.array(list(EXPECTED_NEIGHBOURS.values())))
    _, near = ring_neighbours(pos, lane, speed, length, 100.0, 3, 50.0)
    assert near[0, 4] == -1 and near[1, 0] == -1  # B behind A at 75 m, C ahead of B at 61 m: out of range


def test_overlapping_neighbour_in_next_lane_gives_zero_gap() -> None:
    # D's front is 2 m ahead of A's front, D is 5 m long: D overlaps A, so A sees gap 0 to its left leader.
    obs = _observe(RING)
    assert obs[0, OBS_INDEX["dp_lL"]] == 0.0
    assert obs[3, OBS_INDEX["dp_fR"]] == 0.0  # and D sees A as a right follower at gap 0


def test_gaps_beyond_sensing_range_read_as_open_road() -> None:
    obs = _observe(RING, sensing_range_m=50.0)
    a, b = obs[0], obs[1]
    assert a[OBS_INDEX["dp_fS"]] == 50.0 and a[OBS_INDEX["dv_fS"]] == 0.0  # B behind A at 75 m
    assert b[OBS_INDEX["dp_lL"]] == 50.0 and b[OBS_INDEX["dv_lL"]] == 0.0  # C ahead of B at 61 m
    assert a[OBS_INDEX["dp_lS"]] == 15.0 and a[OBS_INDEX["dv_lS"]] == 1.0  # within range: unchanged
    assert a[OBS_INDEX["dp_lR"]] == 0.0  # a missing lane stays a wall


def test_vehicle_alone_in_its_lane_sees_open_road_both_ways() -> None:
    obs = _observe({"solo": (40.0, 2, 3.0, 5.0), "other": (60.0, 1, 1.0, 5.0)}, n_lanes=4)
    solo = obs[0]
    for name in ("dp_lS", "dp_fS", "dp_lL", "dp_fL"):
        assert solo[OBS_INDEX[name]] == 100.0
    for name in ("dv_lS", "dv_fS", "dv_lL", "dv_fL"):
        assert solo[OBS_INDEX[name]] == 0.0
    # The one car of the right lane is both its leader (15 m gap) and its follower (75 m gap).
    assert solo[OBS_INDEX["dp_lR"]] == 15.0 and solo[OBS_INDEX["dp_fR"]] == 75.0
    assert solo[OBS_INDEX["dv_lR"]] == -2.0 and solo[OBS_INDEX["dv_fR"]] == -2.0


def test_car_alongside_is_a_leader_and_not_a_follower() -> None:
    obs = _observe({"ego": (50.0, 0, 3.0, 5.0), "side": (50.0, 1, 4.0, 5.0)}, n_lanes=2)
    ego = obs[0]
    assert ego[OBS_INDEX["dp_lL"]] == 0.0 and ego[OBS_INDEX["dv_lL"]] == 1.0
    assert ego[OBS_INDEX["dp_fL"]] == 100.0 and ego[OBS_INDEX["dv_fL"]] == 0.0


def test_positions_are_taken_modulo_the_ring_length() -> None:
    shifted = {name: (pos + 100.0 * (i - 1), *rest) for i, (name, (pos, *rest)) in enumerate(RING.items())}
    np.testing.assert_allclose(_observe(shifted), _observe(RING))


def test_single_lane_road_has_walls_left_and_right() -> None:
    obs = _observe({"x": (0.0, 0, 2.0, 5.0), "y": (50.0, 0, 3.0, 5.0)}, n_lanes=1)
    for name in ("dp_lL", "dp_lR", "dp_fL", "dp_fR", "dv_lL", "dv_lR", "dv_fL", "dv_fR"):
        assert (obs[:, OBS_INDEX[name]] == 0.0).all()
    np.testing.assert_allclose(obs[:, OBS_INDEX["dp_lS"]], [45.0, 45.0])


def test_no_vehicles_gives_an_empty_batch() -> None:
    empty = np.array([])
    assert ring_observations(empty, empty.astype(int), empty, empty, 100.0, 3, 100.0).shape == (0, OBS_DIM)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"lane": np.array([0, 3])}, "lane"),
        ({"lane": np.array([-1, 0])}, "lane"),
        ({"speed_mps": np.array([1.0])}, "speed_mps"),
        ({"ring_length_m": 0.0}, "ring_length_m"),
        ({"sensing_range_m": -1.0}, "sensing_range_m"),
        ({"n_lanes": 0}, "n_lanes"),
    ],
)
def test_bad_ring_input_names_the_field(kwargs: dict, field: str) -> None:
    args = {
        "position_m": np.array([0.0, 10.0]),
        "lane": np.array([0, 1]),
        "speed_mps": np.array([1.0, 2.0]),
        "length_m": np.array([5.0, 5.0]),
        "ring_length_m": 100.0,
        "n_lanes": 3,
        "sensing_range_m": 100.0,
    }
    with pytest.raises(ValueError, match=field):
        ring_observations(**(args | kwargs))


def _reference_observation(i, pos, lane, speed, length, ring_length, n_lanes, sensing_range) -> np.ndarray:
    """One vehicle's observation by brute force, straight from the docstring's definitions."""
    obs = np.zeros(OBS_DIM)
    obs[0], obs[13] = speed[i], lane[i]
    for side, offset in enumerate((1, 0, -1)):
        target = lane[i] + offset
        if not 0 <= target < n_lanes:
            continue  # wall: gap 0, dv 0
        others = [j for j in range(len(pos)) if j != i and lane[j] == target]
        ahead = [((pos[j] - pos[i]) % ring_length, j) for j in others]
        behind = [((pos[i] - pos[j]) % ring_length, j) for j in others if (pos[i] - pos[j]) % ring_length > 0]
        for block, candidates, own in ((0, ahead, False), (3, behind, True)):
            gap, dv = sensing_range, 0.0
            if candidates:
                dist, j = min(candidates)
                gap = max(dist - (length[i] if own else length[j]), 0.0)
                dv = speed[j] - speed[i]
            if gap > sensing_range:
                gap, dv = sensing_range, 0.0
            obs[1 + block + side], obs[7 + block + side] = dv, gap
    return obs


@settings(max_examples=60)
@given(
    n=st.integers(1, 12),
    n_lanes=st.integers(1, 4),
    sensing_range=st.sampled_from([20.0, 60.0, 200.0]),
    data=st.data(),
)
def test_matches_brute_force_reference(n: int, n_lanes: int, sensing_range: float, data: st.DataObject) -> None:
    # Positions on a 0.5 m grid so that ties (cars alongside) happen.
    pos = data.draw(hnp.arrays(float, n, elements=st.integers(0, 399).map(lambda k: k * 0.5)))
    lane = data.draw(hnp.arrays(int, n, elements=st.integers(0, n_lanes - 1)))
    speed = data.draw(hnp.arrays(float, n, elements=st.floats(0, 10)))
    length = data.draw(hnp.arrays(float, n, elements=st.sampled_from([4.0, 5.0, 12.0])))
    obs = ring_observations(pos, lane, speed, length, 200.0, n_lanes, sensing_range)
    expected = [_reference_observation(i, pos, lane, speed, length, 200.0, n_lanes, sensing_range) for i in range(n)]
    np.testing.assert_allclose(obs, np.array(expected), atol=1e-9)


def test_scale_observation_hand_computed() -> None:
    scaled = scale_observation(np.array(EXPECTED["C"], dtype=float), 10.0, 100.0, 3)
    expected = [0.2, 0, 0.3, 0.1, 0, 0.3, 0.2, 1, 0.12, 0.1, 1, 0.79, 0.61, 0.0]
    assert scaled.dtype == np.float32
    np.testing.assert_allclose(scaled, expected, rtol=1e-6)


def test_scale_maps_lane_index_to_unit_interval() -> None:
    obs = np.zeros((3, OBS_DIM))
    obs[:, 13] = [0, 1, 2]
    np.testing.assert_allclose(scale_observation(obs, 10.0, 100.0, 3)[:, 13], [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(scale_observation(obs[:1], 10.0, 100.0, 1)[:, 13], [0.0])


def test_scale_clips_speeds_beyond_v_max() -> None:
    obs = np.zeros(OBS_DIM)
    obs[0], obs[2] = 12.0, -15.0
    scaled = scale_observation(obs, 10.0, 100.0, 3)
    assert scaled[0] == 1.0 and scaled[2] == -1.0


def test_scale_rejects_bad_input_naming_it() -> None:
    with pytest.raises(ValueError, match="v_max_mps"):
        scale_observation(np.zeros(OBS_DIM), 0.0, 100.0, 3)
    with pytest.raises(ValueError, match="observation must have shape"):
        unscale_observation(np.zeros((2, 13)), 10.0, 100.0, 3)


@settings(max_examples=100)
@given(
    obs=hnp.arrays(float, (4, OBS_DIM), elements=st.floats(-1, 1)),
    n_lanes=st.integers(1, 5),
)
def test_unscale_inverts_scale(obs: np.ndarray, n_lanes: int) -> None:
    obs[:, 0] = np.abs(obs[:, 0]) * 10.0  # speed in [0, v_max]
    obs[:, 1:7] *= 10.0  # dv in [-v_max, v_max]
    obs[:, 7:13] = np.abs(obs[:, 7:13]) * 80.0  # gaps in [0, range]
    obs[:, 13] = np.round((obs[:, 13] + 1.0) * 0.5 * (n_lanes - 1))  # lane index
    back = unscale_observation(scale_observation(obs, 10.0, 80.0, n_lanes), 10.0, 80.0, n_lanes)
    np.testing.assert_allclose(back, obs, atol=1e-5)
