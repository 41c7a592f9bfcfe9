"""Compiled twins (numba) of the per-step math of :class:`~character_rl.env.core.RingTraffic`.

The numpy functions of :mod:`~character_rl.env.observation`, ``safety``, ``reward`` and ``action`` are the
documented reference; on a few dozen vehicles each numpy call costs its fixed overhead, so these kernels do
the same math in plain loops, one call per phase: :func:`ring_observations` / :func:`lane_observations`,
:func:`command` (proto-actions -> safety layer -> the speed sent to SUMO), :func:`merges` (the merge rule of
:mod:`~character_rl.env.merges`) and :func:`outcome` (what the step did, rewards, scaled observations). Each
thin wrapper allocates its outputs and passes them to the compiled ``_..._into`` twin. Same operations in the
same order, so bit-identical to the reference (the weighted reward sum within 1e-12); ``tests/test_kernel.py``
and ``tests/test_merges.py`` check it. Compiled once per machine (``cache=True``); the
configuration arrives as one float vector (:func:`pack_constants`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from character_rl.env.action import EDGE_TOLERANCE, lane_bin_constants
from character_rl.env.layout import (
    FOLLOWER_LEFT,
    FOLLOWER_RIGHT,
    FOLLOWER_SAME,
    I_DP,
    I_DV,
    I_K,
    I_V,
    LEADER_LEFT,
    LEADER_RIGHT,
    LEADER_SAME,
    N_REWARD_TERMS,
    OBS_DIM,
)
from character_rl.env.reward import RewardConfig
from character_rl.env.safety import SafetyConfig

_DV = I_DV.start
_DP = I_DP.start
# Columns of outcome's float64 array after the observation's: the reward terms, the reward, accel_realised.
REWARD_COLUMN = OBS_DIM + N_REWARD_TERMS
ACCEL_REALISED_COLUMN = REWARD_COLUMN + 1
OUTCOME_COLUMNS = ACCEL_REALISED_COLUMN + 1

# Slots of the constants vector (see pack_constants).
(DT_S, V_MAX, A_MIN, A_MAX, LANE_BIN_SCALE, LANE_BIN_SHIFT, LANE_W, N_LANES, SENSING_M, SAFETY_ON, TAU_B,
 TAU_B_SQ, TWO_B, EMERGENCY_DECEL, MIN_GAP_M, LEAD_GAP_MIN_M, FOLLOW_GAP_MIN_M, HEADWAY_S, S0_M, T_STAR_S,
 IDM_BRAKING_DIVISOR, R2_FLOOR, R3_SCALE, R_FAIL, CRASH_PENALTY, BACKSTOP_TOLERANCE, N_CONSTANTS) = range(27)


def pack_constants(
    reward: RewardConfig,
    safety: SafetyConfig,
    *,
    dt_s: float,
    v_max_mps: float,
    lane_change_W: int,
    n_lanes: int,
    sensing_range_m: float,
    backstop_tolerance_mps2: float,
) -> np.ndarray:
    """The float64 constants vector of :func:`command` and :func:`outcome`. Derived constants are computed
    exactly as the reference computes them, so the kernels round like it."""
    c = np.zeros(N_CONSTANTS)
    W = lane_change_W
    c[DT_S], c[V_MAX], c[A_MIN], c[A_MAX] = dt_s, v_max_mps, reward.a_min_mps2, reward.a_max_mps2
    (c[LANE_BIN_SCALE], c[LANE_BIN_SHIFT]), c[LANE_W] = lane_bin_constants(W), W
    c[N_LANES], c[SENSING_M], c[SAFETY_ON] = n_lanes, sensing_range_m, safety.enabled
    tau_b = safety.reaction_time_s * safety.decel_mps2
    c[TAU_B], c[TAU_B_SQ], c[TWO_B] = tau_b, tau_b**2, 2.0 * safety.decel_mps2
    c[EMERGENCY_DECEL], c[MIN_GAP_M] = safety.emergency_decel_mps2, safety.min_gap_m
    c[LEAD_GAP_MIN_M], c[FOLLOW_GAP_MIN_M] = safety.lead_gap_min_m, safety.follow_gap_min_m
    c[HEADWAY_S], c[S0_M], c[T_STAR_S] = safety.lane_change_headway_s, reward.s0_m, reward.t_star_s
    c[IDM_BRAKING_DIVISOR] = 2.0 * math.sqrt(abs(reward.a_min_mps2 * reward.a_max_mps2))
    c[R2_FLOOR], c[R3_SCALE], c[R_FAIL] = reward.r2_floor, reward.r3_scale, reward.r_fail
    c[CRASH_PENALTY], c[BACKSTOP_TOLERANCE] = reward.crash_penalty, backstop_tolerance_mps2
    c.flags.writeable = False
    return c


# ---- observation ----------------------------------------------------------------------------------------
@njit(cache=True)
def group_rows(lane: np.ndarray, n_lanes: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows grouped by lane (any key 0..n_lanes-1), each group in ascending row order; start [n_lanes + 1] of
    each group). Compiled: for the other kernels."""
    start = np.zeros(n_lanes + 1, dtype=np.int64)
    for k in lane:
        start[k + 1] += 1
    for k in range(n_lanes):
        start[k + 1] += start[k]
    rows, filled = np.empty(lane.shape[0], dtype=np.int64), start[:-1].copy()
    for j, k in enumerate(lane):
        rows[filled[k]] = j
        filled[k] += 1
    return rows, start


def ring_observations(position_m: np.ndarray, lane: np.ndarray, speed_mps: np.ndarray, length_m: np.ndarray,
                      ring_length_m: float, n_lanes: int, sensing_range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`character_rl.env.observation.ring_neighbours` (inputs already checked): the observations
    [N, 14] (m, m/s) and the six neighbours' rows [N, 6] (-1: a wall or nobody in range)."""
    obs, neighbours = np.empty((position_m.shape[0], OBS_DIM)), np.empty((position_m.shape[0], 6), dtype=np.int64)
    _ring_observations_into(position_m, lane, speed_mps, length_m, ring_length_m, n_lanes, sensing_range_m, obs,
                            neighbours)
    return obs, neighbours


@njit(cache=True)
def _ring_observations_into(position_m: np.ndarray, lane: np.ndarray, speed_mps: np.ndarray, length_m: np.ndarray,
                            ring_length_m: float, n_lanes: int, sensing_range_m: float, obs: np.ndarray,
                            neighbours: np.ndarray) -> None:
    """:func:`ring_observations`, written into ``obs`` and ``neighbours``.

    Each vehicle scans the vehicles of its three lanes in ascending row order, so that of several at the
    same distance the first is taken, as numpy's argmin does; the scan is written with conditional
    assignments rather than branches, which random positions would mispredict.
    """
    n = position_m.shape[0]
    ring = ring_length_m
    p = np.empty(n)
    for i in range(n):
        p[i] = np.mod(position_m[i], ring)
    rows, start = group_rows(lane, n_lanes)
    for i in range(n):
        obs[i, I_V] = speed_mps[i]
        obs[i, I_K] = lane[i]
        for side in range(3):  # the L/S/R blocks: lane + 1, lane, lane - 1
            target = lane[i] + 1 - side
            missing = target < 0 or target >= n_lanes
            lead_d, lead, follow_d, follow = np.inf, 0, np.inf, 0  # nobody: an infinite distance
            group = (start[target], start[target + 1]) if not missing else (0, 0)
            for j in rows[group[0]:group[1]]:
                forward = p[j] - p[i]
                forward = forward + ring if forward < 0 else forward
                forward = 0.0 if forward >= ring else forward  # -tiny mod L rounds to L
                if j == i:  # the ego is nobody's neighbour
                    continue
                closer = forward < lead_d  # a car alongside (0) leads
                lead_d, lead = (forward, j) if closer else (lead_d, lead)
                backward = ring - forward if forward > 0 else np.inf
                closer = backward < follow_d
                follow_d, follow = (backward, j) if closer else (follow_d, follow)
            for col, d, other, own_length in ((side, lead_d, lead, False), (3 + side, follow_d, follow, True)):
                gap = max(d - (length_m[i] if own_length else length_m[other]), 0.0)
                blank = missing or gap > sensing_range_m
                obs[i, _DP + col] = 0.0 if missing else min(gap, sensing_range_m)
                obs[i, _DV + col] = 0.0 if blank else speed_mps[other] - speed_mps[i]
                neighbours[i, col] = -1 if blank else other


def lane_observations(lane_code: np.ndarray, lane_position_m: np.ndarray, speed_mps: np.ndarray,
                      length_m: np.ndarray, code_offset_m: np.ndarray, code_lane: np.ndarray, ring_length_m: float,
                      n_lanes: int, sensing_range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ring_observations` ([N, 14], [N, 6]) of vehicles given by lane (a code, as SUMO reads come)
    and lane position (m): ``code_offset_m[code]`` is the ring position (m) where that lane's edge starts,
    ``code_lane[code]`` its lane index, as :meth:`~character_rl.scenario.ring.RingGeometry.ring_position`
    has them."""
    obs, neighbours = np.empty((lane_code.shape[0], OBS_DIM)), np.empty((lane_code.shape[0], 6), dtype=np.int64)
    _lane_observations_into(lane_code, lane_position_m, speed_mps, length_m, code_offset_m, code_lane,
                            ring_length_m, n_lanes, sensing_range_m, obs, neighbours)
    return obs, neighbours


@njit(cache=True)
def _lane_observations_into(lane_code: np.ndarray, lane_position_m: np.ndarray, speed_mps: np.ndarray,
                            length_m: np.ndarray, code_offset_m: np.ndarray, code_lane: np.ndarray,
                            ring_length_m: float, n_lanes: int, sensing_range_m: float, obs: np.ndarray,
                            neighbours: np.ndarray) -> None:
    """:func:`lane_observations`, written into ``obs`` and ``neighbours`` (see :func:`_command_into`)."""
    n = lane_code.shape[0]
    position, lane = np.empty(n), np.empty(n, dtype=np.int64)
    for i in range(n):
        position[i] = np.mod(code_offset_m[lane_code[i]] + lane_position_m[i], ring_length_m)
        lane[i] = code_lane[lane_code[i]]
    _ring_observations_into(position, lane, speed_mps, length_m, ring_length_m, n_lanes, sensing_range_m, obs,
                            neighbours)


# ---- safety layer ---------------------------------------------------------------------------------------
@njit(cache=True)
def _krauss_cap(v: float, gap: float, dv_leader: float, c: np.ndarray) -> float:
    """:func:`character_rl.env.safety._krauss_cap` of one vehicle, with the sensing range given (m/s^2)."""
    if gap >= c[SENSING_M]:
        return np.inf
    g = max(gap - c[MIN_GAP_M], 0.0)
    v_l = max(v + dv_leader, 0.0)
    v_safe = -c[TAU_B] + math.sqrt(c[TAU_B_SQ] + v_l * v_l + c[TWO_B] * g)
    return max((v_safe - v) / c[DT_S], -c[EMERGENCY_DECEL])


@njit(cache=True)
def _secure(gap: float, least: float, v_back: float, v_front: float, c: np.ndarray) -> bool:
    """Whether ``gap`` (m) is at least the least gap plus the Krauss secure gap, capped at the sensing range."""
    braking = (v_back * v_back - v_front * v_front) / c[TWO_B]
    need = least + max(c[HEADWAY_S] * v_back + braking, 0.0)
    return gap >= min(need, c[SENSING_M])


@njit(cache=True)
def _feasible(o: np.ndarray, d: int, leader: int, follower: int, c: np.ndarray) -> bool:
    """:func:`character_rl.env.safety._feasible` of one vehicle's observation ``o`` and lane change ``d``."""
    if d == 0:
        return True
    target = np.rint(o[I_K]) + d
    if target < 0 or target >= c[N_LANES]:
        return False
    if not c[SAFETY_ON]:
        return True
    v = max(o[I_V], 0.0)
    v_l = max(v + o[_DV + leader], 0.0)
    v_f = max(v + o[_DV + follower], 0.0)
    return (_secure(o[_DP + leader], c[LEAD_GAP_MIN_M], v, v_l, c)
            and _secure(o[_DP + follower], c[FOLLOW_GAP_MIN_M], v_f, v, c))


@njit(cache=True)
def _lane_bin(a: float, c: np.ndarray) -> int:
    """:func:`character_rl.env.action.post_process` of one proto-action already in [-1, 1]."""
    w = c[LANE_W]
    a = min(max(a, -w), w)
    return int(min(max(np.floor(c[LANE_BIN_SCALE] * (a + c[LANE_BIN_SHIFT]) + EDGE_TOLERANCE), -w), w))


def command(obs: np.ndarray, proto: np.ndarray, c: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Proto-actions [n, 2] of n vehicles observing ``obs`` [n, 14] -> three packed arrays, one row per
    quantity (one array each per dtype), the number of proto-actions with a NaN or inf and the number
    clipped: ``real`` [3, n] float64 (accel_commanded, v_command, accel_applied), ``lanes`` [3, n] int64
    (lane_requested, lane_change, target_lane), ``flags`` [3, n] bool (accel_capped, lane_refused, clipped).

    The proto-actions are clipped to [-1, 1] (``clipped``: a value was outside); the safety layer
    (:func:`character_rl.env.safety.apply_safety`) acts on the commands and lets ``lane_change`` through;
    ``v_command`` is the speed (m/s) to send, the speed after the capped acceleration within [0, v_max],
    and ``accel_applied`` its acceleration (m/s^2); ``target_lane`` the lane index to ask SUMO for, -1 for
    none. A row with a NaN or inf gets zeros (and no lane change).
    """
    n = obs.shape[0]
    real, lanes, flags = np.empty((3, n)), np.empty((3, n), dtype=np.int64), np.empty((3, n), dtype=np.bool_)
    n_bad, n_clipped = _command_into(obs, proto, c, real, lanes, flags)
    return real, lanes, flags, n_bad, n_clipped


@njit(cache=True)
def _command_into(obs: np.ndarray, proto: np.ndarray, c: np.ndarray, real: np.ndarray, lanes: np.ndarray,
                  flags: np.ndarray) -> tuple[int, int]:
    """:func:`command`, written into the arrays given (numba hands a returned array back to Python at several
    times the cost of a passed one); returns the numbers of rows with a NaN or inf and clipped."""
    accel_cmd, v_cmd, applied = real[0], real[1], real[2]
    asked, executed, target = lanes[0], lanes[1], lanes[2]
    capped, refused, clipped = flags[0], flags[1], flags[2]
    dt = c[DT_S]
    n_bad = n_clipped = 0
    for i in range(obs.shape[0]):
        o = obs[i]
        a, b = proto[i, 0], proto[i, 1]
        if not (math.isfinite(a) and math.isfinite(b)):
            n_bad += 1
            accel_cmd[i] = v_cmd[i] = applied[i] = 0.0
            asked[i] = executed[i] = 0
            target[i] = -1
            capped[i] = refused[i] = clipped[i] = False
            continue
        clipped[i] = abs(a) > 1.0 or abs(b) > 1.0
        n_clipped += clipped[i]
        a, b = min(max(a, -1.0), 1.0), min(max(b, -1.0), 1.0)
        accel_cmd[i] = c[A_MIN] + (a + 1.0) * 0.5 * (c[A_MAX] - c[A_MIN])
        d = _lane_bin(b, c)
        leader, follower = (LEADER_LEFT, FOLLOWER_LEFT) if d == 1 else (LEADER_RIGHT, FOLLOWER_RIGHT)
        executed[i] = d if _feasible(o, d, leader, follower, c) else 0
        asked[i], refused[i] = d, d != executed[i]
        target[i] = int(o[I_K]) + executed[i] if executed[i] != 0 else -1
        cap = np.inf
        if c[SAFETY_ON]:
            cap = _krauss_cap(o[I_V], o[_DP + LEADER_SAME], o[_DV + LEADER_SAME], c)
            if executed[i] != 0:
                cap = min(cap, _krauss_cap(o[I_V], o[_DP + leader], o[_DV + leader], c))
        capped[i] = accel_cmd[i] > cap
        v_cmd[i] = min(max(o[I_V] + (cap if capped[i] else accel_cmd[i]) * dt, 0.0), c[V_MAX])
        applied[i] = (v_cmd[i] - o[I_V]) / dt
    return n_bad, n_clipped


# ---- merge rule -----------------------------------------------------------------------------------------
@njit(cache=True)
def _ahead(front: float, back: float, period: float) -> float:
    """:func:`character_rl.env.merges._ahead_m` of one pair (``period`` <= 0: none)."""
    d = front - back
    return np.mod(d + 0.5 * period, period) - 0.5 * period if period > 0 else d


@njit(cache=True)
def _too_close(ahead: float, v_back: float, v_front: float, length_front: float, c: np.ndarray) -> bool:
    """:func:`character_rl.env.merges._too_close` of one pair."""
    braking = (v_back**2 - v_front**2) / c[TWO_B]
    return ahead - length_front < max(c[LEAD_GAP_MIN_M], c[FOLLOW_GAP_MIN_M]) + max(c[HEADWAY_S] * v_back + braking,
                                                                                    0.0)


def merges(position_m: np.ndarray, speed_mps: np.ndarray, length_m: np.ndarray, sides: np.ndarray,
           lane_change: np.ndarray, c: np.ndarray, period_m: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The merge rule of one step with the constants of :func:`pack_constants`: (which approved ``lane_change``
    [n] the rule refuses, :func:`character_rl.env.merges.resolve_merges`; then, given the changes left,
    :func:`~character_rl.env.merges.merge_blocked` [n, 2]). ``sides`` [n, 2]: the keys of each vehicle's right
    and left lanes (-1: none)."""
    refused, blocked = np.zeros(lane_change.shape[0], dtype=np.bool_), np.zeros(sides.shape, dtype=np.bool_)
    _merges_into(position_m, speed_mps, length_m, sides, lane_change, c, period_m or 0.0, refused, blocked)
    return refused, blocked


@njit(cache=True)
def _merges_into(position: np.ndarray, speed: np.ndarray, length: np.ndarray, sides: np.ndarray,
                 lane_change: np.ndarray, c: np.ndarray, period: float, refused: np.ndarray,
                 blocked: np.ndarray) -> None:
    """:func:`merges`, written into ``refused`` and ``blocked``."""
    target = np.full(lane_change.shape[0], -1, dtype=np.int64)
    for i in range(lane_change.shape[0]):
        if lane_change[i] != 0:
            target[i] = sides[i, 1] if lane_change[i] > 0 else sides[i, 0]
    _resolve_merges_into(position, speed, length, target, c, period, refused)
    for i in range(target.shape[0]):
        if refused[i]:
            target[i] = -1
    _merge_blocked_into(position, speed, length, sides, target, c, period, blocked)


def ring_merge_frame(lane_code: np.ndarray, lane_position_m: np.ndarray, code_offset_m: np.ndarray,
                     code_lane: np.ndarray, rows: np.ndarray, ring_length_m: float, n_lanes: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(ring positions m [n], right and left lane indices [n, 2], -1 for none) of the vehicles at ``rows`` of a
    snapshot (lane codes and lane positions, as :func:`lane_observations` takes them)."""
    position, sides = np.empty(rows.shape[0]), np.empty((rows.shape[0], 2), dtype=np.int64)
    _ring_merge_frame_into(lane_code, lane_position_m, code_offset_m, code_lane, rows, ring_length_m, n_lanes,
                           position, sides)
    return position, sides


@njit(cache=True)
def _ring_merge_frame_into(lane_code: np.ndarray, lane_position: np.ndarray, code_offset: np.ndarray,
                           code_lane: np.ndarray, rows: np.ndarray, ring_length: float, n_lanes: int,
                           position: np.ndarray, sides: np.ndarray) -> None:
    """:func:`ring_merge_frame`, written into ``position`` and ``sides``."""
    for i in range(rows.shape[0]):
        code = lane_code[rows[i]]
        position[i] = np.mod(code_offset[code] + lane_position[rows[i]], ring_length)
        k = code_lane[code]
        sides[i, 0] = k - 1 if k > 0 else -1
        sides[i, 1] = k + 1 if k < n_lanes - 1 else -1


@njit(cache=True)
def _front_to_back(x: np.ndarray, period: float) -> np.ndarray:
    """:func:`character_rl.env.merges._front_to_back`: indices front first, ties by index."""
    if period > 0:
        up = np.sort(np.mod(x, period))
        widest, rear = -1.0, up[0]
        for k in range(up.shape[0]):
            space = (up[k + 1] if k + 1 < up.shape[0] else up[0] + period) - up[k]
            if space > widest:
                widest, rear = space, up[(k + 1) % up.shape[0]]
        x = np.mod(x - rear, period)
    return np.argsort(-x, kind="mergesort")


@njit(cache=True)
def _resolve_merges_into(position: np.ndarray, speed: np.ndarray, length: np.ndarray, target: np.ndarray,
                         c: np.ndarray, period: float, refused: np.ndarray) -> None:
    """:func:`resolve_merges`, written into ``refused``."""
    if not c[SAFETY_ON]:
        return
    for key in np.unique(target):
        if key < 0:
            continue
        rows = np.flatnonzero(target == key)
        if rows.shape[0] < 2:
            continue
        done = np.empty(rows.shape[0], dtype=np.int64)
        n_done = 0
        for j in _front_to_back(position[rows], period):
            row = int(rows[j])
            close = False
            for k in range(n_done):
                f = int(done[k])
                ahead = _ahead(position[f], position[row], period)
                if ahead >= 0 and _too_close(ahead, speed[row], speed[f], length[f], c):
                    close = True
                    break
            if close:
                refused[row] = True
            else:
                done[n_done] = row
                n_done += 1


@njit(cache=True)
def _merge_blocked_into(position: np.ndarray, speed: np.ndarray, length: np.ndarray, side_lanes: np.ndarray,
                        merged: np.ndarray, c: np.ndarray, period: float, blocked: np.ndarray) -> None:
    """:func:`merge_blocked`, written into ``blocked``."""
    if not c[SAFETY_ON]:
        return
    for m in np.flatnonzero(merged >= 0):
        for i in range(merged.shape[0]):
            if i == m or not (side_lanes[i, 0] == merged[m] or side_lanes[i, 1] == merged[m]):
                continue
            ahead = _ahead(position[m], position[i], period)
            if ahead >= 0 and _too_close(ahead, speed[i], speed[m], length[m], c):
                for side in range(2):
                    if side_lanes[i, side] == merged[m]:
                        blocked[i, side] = True


# ---- outcome --------------------------------------------------------------------------------------------
@njit(cache=True)
def _reward_terms(now: np.ndarray, nxt: np.ndarray, lane_exec: int, failed: bool, crashed: bool,
                  v_target: float, c: np.ndarray, out: np.ndarray) -> None:
    """:func:`character_rl.env.reward.reward_terms` of one vehicle, written into ``out`` [4]."""
    sensing = c[SENSING_M]
    v_next = nxt[I_V]
    out[0] = 1.0 - abs(v_next - v_target) / v_target
    gap = np.inf if nxt[_DP + FOLLOWER_SAME] >= sensing else nxt[_DP + FOLLOWER_SAME]
    dv_f = nxt[_DV + FOLLOWER_SAME]
    s_star = c[S0_M] + max(0.0, (v_next + dv_f) * (c[T_STAR_S] + dv_f / c[IDM_BRAKING_DIVISOR]))
    ratio = s_star / gap if gap > 0 else 0.0
    out[1] = max(c[R2_FLOOR], min(0.0, 1.0 - ratio * ratio)) if gap > 0 else c[R2_FLOOR]
    lead_now, lead_next = now[_DP + LEADER_SAME] / sensing, nxt[_DP + LEADER_SAME] / sensing
    out[2] = c[R3_SCALE] * abs(float(lane_exec)) * lead_now * min(0.0, lead_next - lead_now)
    out[3] = c[R_FAIL] * (1.0 if failed else 0.0) + c[CRASH_PENALTY] * (1.0 if crashed else 0.0)


@njit(cache=True)
def _scale_into(o: np.ndarray, c: np.ndarray, out: np.ndarray) -> None:
    """:func:`character_rl.env.observation.scale_observation` of one observation, written into ``out``."""
    n_lanes = c[N_LANES]
    for k in range(OBS_DIM):
        if k == I_K:
            x = 2.0 * o[k] / (n_lanes - 1) - 1.0 if n_lanes > 1 else 0.0
        else:
            x = o[k] / (c[V_MAX] if k < _DP else c[SENSING_M])
        out[k] = min(max(x, -1.0), 1.0)


def outcome(obs_all: np.ndarray, rows: np.ndarray, obs_now: np.ndarray, applied: np.ndarray,
            lane_change: np.ndarray, refused: np.ndarray, collided: np.ndarray, characters: np.ndarray,
            v_target: np.ndarray, c: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """What one step did to n agents -> three packed arrays (one per dtype, see :func:`command`) and the
    number that crashed: ``real`` [n, 20] float64 (columns: obs_phys 0-13, terms (R1, R2, R3, r_fail)
    14-17, reward 18, accel_realised 19), ``lane_executed`` [n] int64, ``flags`` [3, n] bool (crashed,
    backstop_accel, backstop_lane). The scaled observations (float32) go into the first 14 columns of
    ``inputs`` [n, >= 14], the agents' policy inputs, whose other columns the caller has filled.

    ``rows``: their rows in ``obs_all`` after the step, -1 for one no longer on the road (it keeps its
    observation ``obs_now`` and counts as crashed, like one in ``collided``). ``applied``, ``lane_change``,
    ``refused``: :func:`command`'s accel_applied, lane_change, lane_refused; ``characters`` [n, 3],
    ``v_target`` [n] (m/s). ``lane_executed`` is the lane change that happened; the reward is
    c . (R1, R2, R3) + the r_fail term.
    """
    n = rows.shape[0]
    real, lane_exec, flags = np.empty((n, OUTCOME_COLUMNS)), np.empty(n, dtype=np.int64), np.empty((3, n), np.bool_)
    crashed = _outcome_into(obs_all, rows, obs_now, applied, lane_change, refused, collided, characters, v_target,
                            c, real, inputs, lane_exec, flags)
    return real, lane_exec, flags, crashed


@njit(cache=True)
def _outcome_into(obs_all: np.ndarray, rows: np.ndarray, obs_now: np.ndarray, applied: np.ndarray,
                  lane_change: np.ndarray, refused: np.ndarray, collided: np.ndarray, characters: np.ndarray,
                  v_target: np.ndarray, c: np.ndarray, real: np.ndarray, inputs: np.ndarray, lane_exec: np.ndarray,
                  flags: np.ndarray) -> int:
    """:func:`outcome`, written into the arrays given (see :func:`_command_into`); returns the crash count."""
    obs, terms = real[:, :OBS_DIM], real[:, OBS_DIM:REWARD_COLUMN]
    reward, accel_real = real[:, REWARD_COLUMN], real[:, ACCEL_REALISED_COLUMN]
    crashed, backstop_accel, backstop_lane = flags[0], flags[1], flags[2]
    n_crashed = 0
    for i in range(rows.shape[0]):
        present = rows[i] >= 0
        obs[i] = obs_all[rows[i]] if present else obs_now[i]
        crashed[i] = collided[i] or not present
        n_crashed += crashed[i]
        accel_real[i] = (obs[i, I_V] - obs_now[i, I_V]) / c[DT_S]
        lane_exec[i] = int(obs[i, I_K] - obs_now[i, I_K])
        backstop_accel[i] = present and abs(accel_real[i] - applied[i]) > c[BACKSTOP_TOLERANCE]
        backstop_lane[i] = present and lane_change[i] != 0 and lane_exec[i] != lane_change[i]
        _reward_terms(obs_now[i], obs[i], lane_exec[i], refused[i], crashed[i], v_target[i], c, terms[i])
        ch = characters[i]
        reward[i] = ch[0] * terms[i, 0] + ch[1] * terms[i, 1] + ch[2] * terms[i, 2] + terms[i, 3]
        _scale_into(obs[i], c, inputs[i])
    return n_crashed
