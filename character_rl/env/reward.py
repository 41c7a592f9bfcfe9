"""The character-weighted reward R = c1*R1 + c2*R2 + c3*R3 + r_fail (appendix G.4, SPEC §5).

All terms are vectorised numpy functions. ``reward_terms`` computes the four stored terms
``(R1, R2, R3, r_fail)`` of n vehicles from their physical observations at t and t+1; ``total_reward``
weights them with the characters. The terms do not depend on c, so a transition can be relabelled with
any other character.

``RingTraffic.step`` computes the same terms with the compiled twin in :mod:`character_rl.env.kernel`;
``tests/test_kernel.py`` checks the two agree, so a change to the math here needs the same change there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from character_rl.env.layout import FOLLOWER_SAME, I_DP, I_DV, I_V, LEADER_SAME, N_REWARD_TERMS

_DV_FS = I_DV.start + FOLLOWER_SAME
_DP_FS = I_DP.start + FOLLOWER_SAME
_DP_LS = I_DP.start + LEADER_SAME


@dataclass(frozen=True)
class RewardConfig:
    """Constants of the reward terms (SPEC §5)."""

    s0_m: float = 2.0  # IDM minimum gap in s*
    t_star_s: float = 1.0  # IDM time headway in s*
    a_min_mps2: float = -1.0  # acceleration bounds: s*'s braking term, and the range the proto-action maps to
    a_max_mps2: float = 1.0
    r2_floor: float = -5.0  # R2 never falls below this (a near-zero gap stays finite)
    r3_scale: float = 130.0  # R3 multiplier
    r_fail: float = -0.1  # penalty of an infeasible lane change
    crash_penalty: float = -10.0  # penalty of a collision

    def __post_init__(self) -> None:
        for name in ("s0_m", "t_star_s", "r3_scale"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"reward.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("r2_floor", "r_fail", "crash_penalty"):
            if not getattr(self, name) <= 0:
                raise ValueError(f"reward.{name} must be <= 0, got {getattr(self, name)}")
        if not self.a_min_mps2 < 0 < self.a_max_mps2:
            raise ValueError(
                f"reward.a_min_mps2 must be < 0 < reward.a_max_mps2, got [{self.a_min_mps2}, {self.a_max_mps2}]"
            )


def velocity_term(v_next: np.ndarray, v_target: np.ndarray) -> np.ndarray:
    """R1 = 1 - |v_{t+1} - v*| / v* (speeds in m/s, v* > 0)."""
    v_target = np.asarray(v_target, dtype=np.float64)
    if not (v_target > 0).all():
        raise ValueError(f"v_target must be > 0 m/s, got {v_target}")
    return 1.0 - np.abs(np.asarray(v_next, dtype=np.float64) - v_target) / v_target


def follower_safety_term(
    gap_next: np.ndarray, v_follower_next: np.ndarray, dv_follower_next: np.ndarray, config: RewardConfig
) -> np.ndarray:
    """R2 = max(floor, min(0, 1 - (s*/gap)^2)) on the same-lane follower at t+1.

    ``gap_next``: bumper gap to the follower (m; ``inf`` = no follower -> 0, 0 -> the floor);
    ``v_follower_next``: its speed, ``dv_follower_next``: its speed minus the ego's (m/s). The IDM desired
    gap is s* = s0 + max(0, v_f * (t* + dv_f / (2 sqrt(|a_min a_max|)))).
    """
    gap = np.asarray(gap_next, dtype=np.float64)
    v_f = np.asarray(v_follower_next, dtype=np.float64)
    braking = np.asarray(dv_follower_next, dtype=np.float64) / (
        2.0 * math.sqrt(abs(config.a_min_mps2 * config.a_max_mps2))
    )
    s_star = config.s0_m + np.maximum(0.0, v_f * (config.t_star_s + braking))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        r2 = np.minimum(0.0, 1.0 - (s_star / gap) ** 2)
    return np.where(gap > 0, np.maximum(config.r2_floor, r2), config.r2_floor)


def lane_change_term(
    lane_change: np.ndarray, gap_lead: np.ndarray, gap_lead_next: np.ndarray, config: RewardConfig
) -> np.ndarray:
    """R3 = r3_scale * |a^d| * dp_lS,t * min(0, dp_lS,t+1 - dp_lS,t): less front space after a lane change.

    Gaps are the same-lane leader gaps at t and t+1, already divided by the sensing range.
    """
    gap = np.asarray(gap_lead, dtype=np.float64)
    shrink = np.minimum(0.0, np.asarray(gap_lead_next, dtype=np.float64) - gap)
    return config.r3_scale * np.abs(np.asarray(lane_change, dtype=np.float64)) * gap * shrink


def total_reward(c: np.ndarray, r1: np.ndarray, r2: np.ndarray, r3: np.ndarray, r_fail: np.ndarray) -> np.ndarray:
    """R = c1*R1 + c2*R2 + c3*R3 + r_fail, with c of shape [..., 3] broadcast against the terms."""
    c = np.asarray(c, dtype=np.float64)
    if c.shape[-1:] != (3,):
        raise ValueError(f"c must have shape [..., 3], got {c.shape}")
    return c[..., 0] * r1 + c[..., 1] * r2 + c[..., 2] * r3 + r_fail


def reward_terms(
    obs_phys_next: np.ndarray,
    obs_phys: np.ndarray,
    lane_change_executed: np.ndarray,
    failed: np.ndarray,
    crashed: np.ndarray,
    v_target: np.ndarray,
    sensing_range_m: float,
    config: RewardConfig,
) -> np.ndarray:
    """The stored terms [n, 4] = (R1, R2, R3, r_fail term) of n vehicles over one step t -> t+1.

    ``obs_phys``/``obs_phys_next``: physical observations [n, 14] at t and t+1; a follower gap at the
    sensing range (m) means no follower. ``failed``/``crashed``: bool [n], an infeasible lane change asked
    for / a collision; the last term is ``r_fail * failed + crash_penalty * crashed``.
    """
    if not sensing_range_m > 0:
        raise ValueError(f"sensing_range_m must be > 0, got {sensing_range_m}")
    now = np.atleast_2d(np.asarray(obs_phys, dtype=np.float64))
    nxt = np.atleast_2d(np.asarray(obs_phys_next, dtype=np.float64))
    if now.shape != nxt.shape:
        raise ValueError(f"obs_phys and obs_phys_next need the same shape, got {now.shape} and {nxt.shape}")
    v_next = nxt[:, I_V]
    follower_gap = np.where(nxt[:, _DP_FS] >= sensing_range_m, np.inf, nxt[:, _DP_FS])
    terms = np.empty((now.shape[0], N_REWARD_TERMS), dtype=np.float64)
    terms[:, 0] = velocity_term(v_next, v_target)
    terms[:, 1] = follower_safety_term(follower_gap, v_next + nxt[:, _DV_FS], nxt[:, _DV_FS], config)
    terms[:, 2] = lane_change_term(
        lane_change_executed, now[:, _DP_LS] / sensing_range_m, nxt[:, _DP_LS] / sensing_range_m, config
    )
    failed = np.asarray(failed, dtype=np.float64)
    terms[:, 3] = config.r_fail * failed + config.crash_penalty * np.asarray(crashed, dtype=np.float64)
    return terms
