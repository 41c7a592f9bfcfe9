"""The 14-number observation of every vehicle on a closed multi-lane ring (SPEC §3, appendix G.2).

:func:`ring_observations` gives it in physical units (m/s, m, lane index), :func:`scale_observation` maps it to
the policy's [-1, 1] and :func:`unscale_observation` back. In each of its three lanes a vehicle's leader is the
nearest vehicle ahead (alongside counts as ahead) and its follower the nearest behind, positions modulo the
ring's length; nobody within the sensing range is open road (gap = range, dv = 0) and a missing lane is a wall
(gap 0, dv 0). ``RingTraffic`` runs the compiled twins in :mod:`character_rl.env.kernel`, held bit-identical
to these by ``tests/test_kernel.py``. The rules in full: ``docs/math.md``.
"""

from __future__ import annotations

import functools

import numpy as np

from character_rl.env.layout import I_DP, I_DV, I_K, I_V, OBS_DIM, check_lanes

# Lane offsets in the order of the layout's L/S/R blocks: left = lane + 1, same, right = lane - 1.
_LANE_OFFSETS = np.array([1, 0, -1])
_IS_LEADER = np.array([True, False])[:, None, None]  # the [leaders, followers] axis of the neighbour blocks


def _check_ring_inputs(
    arrays: tuple[np.ndarray, ...],
    lane: np.ndarray,
    ring_length_m: float,
    n_lanes: int,
    sensing_range_m: float,
) -> None:
    if not ring_length_m > 0:
        raise ValueError(f"ring_length_m must be > 0, got {ring_length_m}")
    if not sensing_range_m > 0:
        raise ValueError(f"sensing_range_m must be > 0, got {sensing_range_m}")
    check_lanes(n_lanes)
    shapes = {a.shape for a in arrays}
    if len(shapes) != 1 or lane.ndim != 1:
        raise ValueError(f"position_m, lane, speed_mps and length_m need one shape [N], got {sorted(shapes)}")
    if lane.size and (lane.min() < 0 or lane.max() >= n_lanes):
        raise ValueError(f"lane must lie in 0..{n_lanes - 1}, got {lane.min()}..{lane.max()}")


@functools.cache
def _missing_lanes(n_lanes: int) -> np.ndarray:
    """[3, n_lanes] bool: whether the lane at each offset (left, same, right) of each lane is off the road."""
    target = np.arange(n_lanes)[None, :] + _LANE_OFFSETS[:, None]
    missing = (target < 0) | (target >= n_lanes)
    missing.flags.writeable = False  # shared by every call
    return missing


def ring_observations(
    position_m: np.ndarray,
    lane: np.ndarray,
    speed_mps: np.ndarray,
    length_m: np.ndarray,
    ring_length_m: float,
    n_lanes: int,
    sensing_range_m: float,
) -> np.ndarray:
    """Physical observations [N, 14] of N vehicles on a ring (front-bumper positions in m, lanes, m/s, m)."""
    return ring_neighbours(position_m, lane, speed_mps, length_m, ring_length_m, n_lanes, sensing_range_m)[0]


def ring_neighbours(
    position_m: np.ndarray,
    lane: np.ndarray,
    speed_mps: np.ndarray,
    length_m: np.ndarray,
    ring_length_m: float,
    n_lanes: int,
    sensing_range_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ring_observations` [N, 14] and who the six neighbours are: their rows [N, 6] in the slot order
    of the observation's dv/dp blocks, -1 for a wall or nobody within the sensing range.

    Dense [2, 3, N, N] neighbour search: N is a few dozen vehicles, so numpy's per-call cost dominates and
    the search is kept to a few dozen array operations.
    """
    p = np.asarray(position_m, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    length = np.asarray(length_m, dtype=np.float64)
    lane = np.asarray(lane).astype(np.int64, copy=False)
    _check_ring_inputs((p, lane, v, length), lane, ring_length_m, n_lanes, sensing_range_m)
    n = p.shape[0]
    if n == 0:
        return np.empty((0, OBS_DIM), dtype=np.float64), np.empty((0, 6), dtype=np.int64)

    # forward[i, j]: distance from i's front bumper forward to j's, in [0, L); backward = the other way round.
    p = np.mod(p, ring_length_m)
    forward = p[None, :] - p[:, None]
    forward = np.where(forward < 0, forward + ring_length_m, forward)
    forward[forward >= ring_length_m] = 0.0  # -tiny mod L rounds to L
    backward = np.where(forward > 0, ring_length_m - forward, np.inf)  # the ego and cars alongside: inf
    forward.flat[:: n + 1] = np.inf  # the ego is nobody's leader

    # [2, 3, N, N]: distances to every candidate in the lane looked at; leaders then followers, each L/S/R.
    in_lane = (lane[None, :] - lane[:, None]) == _LANE_OFFSETS[:, None, None]
    dist = np.where(in_lane, np.array((forward, backward))[:, None], np.inf)
    nearest = dist.argmin(axis=3)  # [2, 3, N]
    flat = dist.reshape(-1, n)
    nearest_dist = flat[np.arange(flat.shape[0]), nearest.ravel()].reshape(nearest.shape)
    # leader gap: minus the leader's length; follower gap: minus the ego's own length.
    gap = np.maximum(nearest_dist - np.where(_IS_LEADER, length[nearest], length), 0.0)
    dv = v[nearest] - v
    lane_missing = _missing_lanes(n_lanes)[:, lane]  # [3, N]
    blank = lane_missing | (gap > sensing_range_m)  # a wall, or nobody there (inf) / beyond the range
    gap = np.where(lane_missing, 0.0, np.minimum(gap, sensing_range_m))
    dv[blank] = 0.0

    obs = np.empty((n, OBS_DIM), dtype=np.float64)
    obs[:, I_V] = v
    obs[:, I_DV] = dv.reshape(6, n).T
    obs[:, I_DP] = gap.reshape(6, n).T
    obs[:, I_K] = lane
    return obs, np.where(blank, -1, nearest).reshape(6, n).T


def _scale_factors(obs: np.ndarray, v_max_mps: float, sensing_range_m: float) -> np.ndarray:
    """Per-index divisors of the v, dv and dp entries of ``obs`` [..., 14] (the lane index is handled apart)."""
    if obs.shape[-1:] != (OBS_DIM,):
        raise ValueError(f"observation must have shape [..., {OBS_DIM}], got {obs.shape}")
    return _divisors(v_max_mps, sensing_range_m)


@functools.cache
def _divisors(v_max_mps: float, sensing_range_m: float) -> np.ndarray:
    if not v_max_mps > 0:
        raise ValueError(f"v_max_mps must be > 0, got {v_max_mps}")
    if not sensing_range_m > 0:
        raise ValueError(f"sensing_range_m must be > 0, got {sensing_range_m}")
    factors = np.full(OBS_DIM, sensing_range_m, dtype=np.float64)  # the dp block
    factors[I_V] = factors[I_DV] = v_max_mps
    factors[I_K] = 1.0
    factors.flags.writeable = False  # shared by every call with these scales
    return factors


def scale_observation(obs_phys: np.ndarray, v_max_mps: float, sensing_range_m: float, n_lanes: int) -> np.ndarray:
    """Scaled observation [..., 14] as float32 in [-1, 1]: v, dv by v_max; gaps by the range; k to [-1, 1].

    The lane index k maps to ``2k/(n_lanes-1) - 1`` (0 on a one-lane road). Values beyond the scale (a
    speed above v_max) are clipped to [-1, 1].
    """
    check_lanes(n_lanes)
    obs = np.asarray(obs_phys, dtype=np.float64)
    scaled = obs / _scale_factors(obs, v_max_mps, sensing_range_m)
    scaled[..., I_K] = 2.0 * obs[..., I_K] / (n_lanes - 1) - 1.0 if n_lanes > 1 else 0.0
    return np.minimum(np.maximum(scaled, -1.0), 1.0).astype(np.float32)  # np.clip, without its overhead


def unscale_observation(obs_scaled: np.ndarray, v_max_mps: float, sensing_range_m: float, n_lanes: int) -> np.ndarray:
    """Inverse of :func:`scale_observation` (float64, physical units; k is not rounded to an integer)."""
    check_lanes(n_lanes)
    scaled = np.asarray(obs_scaled, dtype=np.float64)
    obs = scaled * _scale_factors(scaled, v_max_mps, sensing_range_m)
    obs[..., I_K] = (scaled[..., I_K] + 1.0) * 0.5 * (n_lanes - 1)
    return obs
