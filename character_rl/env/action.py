"""Proto-actions and the post-processor g (appendix D, SPEC §4).

The actor outputs two tanh values: the acceleration proto-action in [-1, 1], mapped linearly onto
[a_min, a_max] (m/s^2), and the lane proto-action in [-W, W], which the post-processor g turns into one of
the 2W+1 integer lane actions -W..W (for W = 1: -1 = one lane right, 0 = keep, +1 = one lane left).
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from typing import TypeVar, overload

import numpy as np

_Scalar = TypeVar("_Scalar", int, float)

# Proto-actions this close (in bins) below a bin edge go to the upper bin: round-off in computing an edge
# such as 1/3 must not flip the bin; real policy outputs are never that close by design.
EDGE_TOLERANCE = 1e-9


def _clip(x: np.ndarray, low: float, high: float) -> np.ndarray:
    """``np.clip`` without its Python-level dispatch, which costs more than clipping a few dozen numbers."""
    return np.minimum(np.maximum(x, low), high)


def _like_input(
    proto: np.ndarray | float, result: np.ndarray, kind: Callable[[np.ndarray], _Scalar]
) -> np.ndarray | _Scalar:
    """``result`` as a Python ``kind`` when ``proto`` was a scalar, else as the array."""
    if isinstance(proto, np.ndarray) or np.ndim(proto) > 0:
        return result
    return kind(result)


def lane_bin_constants(W: int) -> tuple[float, float]:
    """(scale, shift) of g: the lane action is floor(scale * (a + shift)), scale = (2W+1)/(2W), shift = W/(2W+1)."""
    return (2 * W + 1) / (2 * W), W / (2 * W + 1)


def lane_bin_centres(W: int = 1) -> tuple[float, ...]:
    """Centre of each of g's 2W+1 bins on the proto-action axis, for the lane actions -W..W in order."""
    scale, shift = lane_bin_constants(W)
    return tuple((k + 0.5) / scale - shift for k in range(-W, W + 1))


@overload
def post_process(proto: np.ndarray, W: int = 1) -> np.ndarray: ...
@overload
def post_process(proto: float, W: int = 1) -> int: ...
def post_process(proto: np.ndarray | float, W: int = 1) -> np.ndarray | int:
    """The post-processor g(a, W) = min(floor((2W+1)/(2W) * (a + W/(2W+1))), W) on a clipped to [-W, W].

    Vectorised: an array in gives an int64 array out, a scalar gives a Python int. For W = 1 the bins are
    [-1, -1/3) -> -1, [-1/3, 1/3) -> 0 and [1/3, 1] -> +1.
    """
    if isinstance(W, bool) or not isinstance(W, numbers.Integral) or W < 1:
        raise ValueError(f"W must be an integer >= 1, got {W!r}")
    a = _clip(np.asarray(proto, dtype=np.float64), -W, W)
    if np.isnan(a).any():
        raise ValueError("proto must not contain NaN")
    scale, shift = lane_bin_constants(W)
    bins = np.floor(scale * (a + shift) + EDGE_TOLERANCE)
    result = _clip(bins, -W, W).astype(np.int64)
    return _like_input(proto, result, int)


def _check_bounds(a_min_mps2: float, a_max_mps2: float) -> None:
    if not a_min_mps2 < a_max_mps2:
        raise ValueError(f"a_min_mps2 must be < a_max_mps2, got [{a_min_mps2}, {a_max_mps2}]")


@overload
def acceleration_from_proto(proto: np.ndarray, a_min_mps2: float, a_max_mps2: float) -> np.ndarray: ...
@overload
def acceleration_from_proto(proto: float, a_min_mps2: float, a_max_mps2: float) -> float: ...
def acceleration_from_proto(proto: np.ndarray | float, a_min_mps2: float, a_max_mps2: float) -> np.ndarray | float:
    """Acceleration (m/s^2) from the proto-action: [-1, 1] -> [a_min, a_max] linearly, clipped to [-1, 1]."""
    _check_bounds(a_min_mps2, a_max_mps2)
    a = _clip(np.asarray(proto, dtype=np.float64), -1.0, 1.0)
    return _like_input(proto, a_min_mps2 + (a + 1.0) * 0.5 * (a_max_mps2 - a_min_mps2), float)


@overload
def proto_from_acceleration(accel_mps2: np.ndarray, a_min_mps2: float, a_max_mps2: float) -> np.ndarray: ...
@overload
def proto_from_acceleration(accel_mps2: float, a_min_mps2: float, a_max_mps2: float) -> float: ...
def proto_from_acceleration(accel_mps2: np.ndarray | float, a_min_mps2: float, a_max_mps2: float) -> np.ndarray | float:
    """Inverse of :func:`acceleration_from_proto`, not clipped: accelerations outside the bounds (the safety
    layer braking harder) map outside [-1, 1]."""
    _check_bounds(a_min_mps2, a_max_mps2)
    accel = np.asarray(accel_mps2, dtype=np.float64)
    return _like_input(accel_mps2, 2.0 * (accel - a_min_mps2) / (a_max_mps2 - a_min_mps2) - 1.0, float)
