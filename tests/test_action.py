"""The post-processor g and the acceleration proto-action map, on hand-computed bins and edges."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from character_rl.env.action import acceleration_from_proto, lane_bin_centres, post_process, proto_from_acceleration


def _edges(W: int) -> list[tuple[float, int]]:
    """Each inner bin edge a = (2w-1) W / (2W+1) with the bin w it opens (computed exactly, then rounded)."""
    return [(float(Fraction((2 * w - 1) * W, 2 * W + 1)), w) for w in range(-W + 1, W + 1)]


def test_w1_bins_hand_computed() -> None:
    a = np.array([-1.0, -0.5, -0.34, -1 / 3, 0.0, 0.33, 1 / 3, 0.5, 1.0])
    np.testing.assert_array_equal(post_process(a), [-1, -1, -1, 0, 0, 0, 1, 1, 1])


@pytest.mark.parametrize("W", [1, 2, 3])
def test_bin_edges_belong_to_the_upper_bin(W: int) -> None:
    for edge, w in _edges(W):
        assert post_process(edge, W) == w, f"edge {edge} of W={W}"
        assert post_process(edge - 1e-6, W) == w - 1, f"just below edge {edge} of W={W}"


def test_lane_bin_centres_hand_computed_and_midway_between_edges() -> None:
    np.testing.assert_allclose(lane_bin_centres(1), [-2 / 3, 0.0, 2 / 3], atol=1e-15)
    for W in (1, 2, 3):
        bounds = [-W] + [edge for edge, _ in _edges(W)] + [W]
        np.testing.assert_allclose(lane_bin_centres(W), np.convolve(bounds, [0.5, 0.5], "valid"), atol=1e-12)
        np.testing.assert_array_equal(post_process(np.array(lane_bin_centres(W)), W), np.arange(-W, W + 1))


def test_w2_and_w3_hand_computed() -> None:
    # W = 2: edges at -6/5, -2/5, 2/5, 6/5.
    np.testing.assert_array_equal(
        post_process(np.array([-2.0, -1.3, -1.0, 0.0, 0.5, 1.3, 2.0]), 2), [-2, -2, -1, 0, 1, 2, 2]
    )
    # W = 3: edges at -15/7, -9/7, -3/7, 3/7, 9/7, 15/7 (2.1429).
    np.testing.assert_array_equal(
        post_process(np.array([-3.0, -2.0, 0.4, 0.45, 2.1, 2.2, 3.0]), 3), [-3, -2, 0, 1, 2, 3, 3]
    )


def test_out_of_range_proto_is_clipped_first() -> None:
    np.testing.assert_array_equal(post_process(np.array([-7.0, 1.5, 40.0])), [-1, 1, 1])
    assert post_process(-3.5, 3) == -3


def test_scalar_in_gives_python_int_out() -> None:
    out = post_process(0.9)
    assert out == 1 and type(out) is int
    assert type(post_process(np.float32(-0.9))) is int
    assert post_process(np.array([0.9])).dtype == np.int64


@pytest.mark.parametrize("W", [0, -1, 1.5, True, "2"])
def test_bad_w_is_rejected_naming_w(W: object) -> None:
    with pytest.raises(ValueError, match="W must be an integer >= 1"):
        post_process(0.0, W)  # type: ignore[arg-type]


def test_nan_proto_is_rejected() -> None:
    with pytest.raises(ValueError, match="proto"):
        post_process(np.array([0.0, np.nan]))


@given(a=st.floats(allow_nan=False, allow_infinity=True), W=st.integers(1, 6))
def test_output_is_always_one_of_the_2w_plus_1_actions(a: float, W: int) -> None:
    assert post_process(a, W) in range(-W, W + 1)


@given(a=st.floats(-1, 1), b=st.floats(-1, 1), W=st.integers(1, 6))
def test_post_processor_is_monotone(a: float, b: float, W: int) -> None:
    lo, hi = sorted((a * W, b * W))
    assert post_process(lo, W) <= post_process(hi, W)


def test_acceleration_from_proto_is_linear_and_clipped() -> None:
    proto = np.array([-1.0, -0.5, 0.0, 1.0, 3.0])
    np.testing.assert_allclose(acceleration_from_proto(proto, -3.0, 1.0), [-3.0, -2.0, -1.0, 1.0, 1.0])
    out = acceleration_from_proto(0.5, -1.0, 1.0)
    assert out == 0.5 and type(out) is float


def test_proto_from_acceleration_inverts_without_clipping() -> None:
    np.testing.assert_allclose(proto_from_acceleration(np.array([-3.0, -1.0, 1.0]), -3.0, 1.0), [-1.0, 0.0, 1.0])
    # The safety layer braking at -9 m/s^2 lies far outside the [-1, 1] m/s^2 bounds.
    assert proto_from_acceleration(-9.0, -1.0, 1.0) == -9.0


@given(proto=st.floats(-1, 1))
def test_acceleration_round_trip(proto: float) -> None:
    back = proto_from_acceleration(acceleration_from_proto(proto, -1.5, 2.0), -1.5, 2.0)
    assert back == pytest.approx(proto, abs=1e-12)


def test_bad_acceleration_bounds_are_rejected() -> None:
    with pytest.raises(ValueError, match="a_min_mps2"):
        acceleration_from_proto(0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="a_min_mps2"):
        proto_from_acceleration(0.0, 2.0, -1.0)
