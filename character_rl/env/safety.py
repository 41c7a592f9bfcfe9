"""The safety layer ("ADAS", SPEC §6) as a pure function of the physical observation [n, 14].

The env applies it to every commanded action; the character estimator reuses it as its model of what an
observer sees. The acceleration is capped at SUMO's Krauss safe speed behind the leader (behind both leaders in
a step that changes lanes), never below the emergency deceleration; a lane change is feasible when the target
lane exists and both the gap to its leader and its follower's gap are at least a minimum plus the Krauss
secure gap, so nobody has to brake for it. Refused changes earn r_fail. With ``enabled=False`` there is no cap
and only missing lanes are refused. The formulas: ``docs/math.md``; the compiled twin in
:mod:`character_rl.env.kernel` is held equal to this by ``tests/test_kernel.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from character_rl.env.layout import (
    FOLLOWER_LEFT,
    FOLLOWER_RIGHT,
    I_DP,
    I_DV,
    I_K,
    I_V,
    LEADER_LEFT,
    LEADER_RIGHT,
    LEADER_SAME,
    check_lanes,
)

_DV0 = I_DV.start
_DP0 = I_DP.start


def _gather_plan() -> np.ndarray:
    """Observation columns [3, 2, 3] read by :func:`_neighbours`: for the same-lane leader, the target lane's
    leader and its follower (axis 0), their (gap, dv) (axis 1), for a lane change d = -1, 0, +1 (axis 2;
    d = 0 reads the right lane, whose values are then unused)."""
    plan = np.empty((3, 2, 3), dtype=np.intp)
    for d, (leader, follower) in ((-1, (LEADER_RIGHT, FOLLOWER_RIGHT)), (0, (LEADER_RIGHT, FOLLOWER_RIGHT)),
                                  (1, (LEADER_LEFT, FOLLOWER_LEFT))):
        for k, neighbour in enumerate((LEADER_SAME, leader, follower)):
            plan[k, :, d + 1] = (_DP0 + neighbour, _DV0 + neighbour)
    return plan


_GATHER_PLAN = _gather_plan()
_IS_EGO_BEHIND = np.array([True, False])[:, None]  # [new leader, new follower]: who is the car behind


@dataclass(frozen=True)
class SafetyConfig:
    """Parameters of the safety layer (SUMO passenger-car defaults: tau 1 s, decel 4.5, minGap 2.5 m)."""

    enabled: bool = True
    reaction_time_s: float = 1.0  # Krauss tau
    decel_mps2: float = 4.5  # Krauss b, the comfortable braking the safe speed assumes
    emergency_decel_mps2: float = 9.0  # the cap never asks for harder braking than this
    min_gap_m: float = 2.5  # bumper gap kept to the leader when stopped (SUMO minGap)
    lead_gap_min_m: float = 2.5  # least bumper gap to the target lane's leader for a lane change
    follow_gap_min_m: float = 2.5  # least bumper gap to the target lane's follower for a lane change
    lane_change_headway_s: float = 1.0  # time headway h of the lane-change secure gaps

    def __post_init__(self) -> None:
        for name in ("decel_mps2", "emergency_decel_mps2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"safety.{name} must be > 0 m/s^2, got {getattr(self, name)}")
        for name in (
            "reaction_time_s",
            "min_gap_m",
            "lead_gap_min_m",
            "follow_gap_min_m",
            "lane_change_headway_s",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"safety.{name} must be >= 0, got {getattr(self, name)}")
        if self.emergency_decel_mps2 < self.decel_mps2:
            raise ValueError(
                f"safety.emergency_decel_mps2 must be >= decel_mps2 ({self.decel_mps2}), "
                f"got {self.emergency_decel_mps2}"
            )


@dataclass(frozen=True)
class SafetyResult:
    """What the safety layer let through, per vehicle ([n] arrays)."""

    accel_mps2: np.ndarray  # applied acceleration, m/s^2
    lane_change: np.ndarray  # executed lane change in {-1, 0, +1} (int)
    accel_capped: np.ndarray  # bool: the command exceeded the cap and was lowered to it
    lane_refused: np.ndarray  # bool: a lane change was asked for and not executed


def _as_obs(obs_phys: np.ndarray) -> np.ndarray:
    obs = np.atleast_2d(np.asarray(obs_phys, dtype=np.float64))
    if obs.ndim != 2 or obs.shape[1] != I_K + 1:
        raise ValueError(f"obs_phys must have shape [n, {I_K + 1}], got {np.shape(obs_phys)}")
    return obs


def _as_direction(values: np.ndarray | int, n: int, name: str) -> np.ndarray:
    d = np.asarray(values)
    if d.shape != (n,):
        d = np.broadcast_to(d, (n,))
    if not ((d == -1) | (d == 0) | (d == 1)).all():
        raise ValueError(f"{name} must be -1, 0 or +1, got {np.unique(d)}")
    return d.astype(np.int64, copy=False)


def _no_vehicle(gap_m: np.ndarray, sensing_range_m: float | None) -> np.ndarray:
    """Where a gap at (or beyond) the sensing range stands for "nobody there"."""
    if sensing_range_m is None:
        return np.zeros(gap_m.shape, dtype=bool)
    return gap_m >= sensing_range_m


def _krauss_cap(
    v_mps: np.ndarray,
    gap_m: np.ndarray,
    dv_leader_mps: np.ndarray,
    dt_s: float,
    config: SafetyConfig,
    sensing_range_m: float | None = None,
) -> np.ndarray:
    """The largest acceleration (m/s^2) keeping the speed at or below the Krauss safe speed behind a leader.

    ``gap_m`` is the bumper gap to the leader, ``dv_leader_mps`` its speed minus the ego's (any shape that
    broadcasts against ``v_mps``).
    """
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    tau_b = config.reaction_time_s * config.decel_mps2
    g = np.maximum(gap_m - config.min_gap_m, 0.0)
    v_l = np.maximum(v_mps + dv_leader_mps, 0.0)
    v_safe = -tau_b + np.sqrt(tau_b**2 + v_l**2 + 2.0 * config.decel_mps2 * g)
    cap = np.maximum((v_safe - v_mps) / dt_s, -config.emergency_decel_mps2)
    return np.where(_no_vehicle(gap_m, sensing_range_m), np.inf, cap)


def _neighbours(obs: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """[3, 2, n]: (gap m, dv m/s) of the same-lane leader, then of the leader and the follower in the lane
    ``direction`` points to (the right lane where it is 0), in one gather."""
    return obs[np.arange(obs.shape[0]), _GATHER_PLAN[:, :, direction + 1]]


def _cap(obs: np.ndarray, executed: np.ndarray, leaders: np.ndarray, dt_s: float, config: SafetyConfig,
         sensing_range_m: float | None) -> np.ndarray:
    """Acceleration cap [n] behind the same-lane leader and, where ``executed`` != 0, the target lane's leader
    (``leaders``: rows 0 and 1 of :func:`_neighbours`)."""
    if not config.enabled:
        return np.full(obs.shape[0], np.inf)
    cap = _krauss_cap(obs[:, I_V], leaders[:, 0], leaders[:, 1], dt_s, config, sensing_range_m)
    return np.where(executed != 0, np.minimum(cap[0], cap[1]), cap[0])


def acceleration_cap(
    obs_phys: np.ndarray,
    dt_s: float,
    config: SafetyConfig,
    *,
    lane_change: np.ndarray | None = None,
    sensing_range_m: float | None = None,
) -> np.ndarray:
    """Acceleration cap [n] (m/s^2) behind the same-lane leader; +inf everywhere when the layer is disabled.

    ``lane_change``: the executed lane changes; where nonzero, the cap behind the target lane's leader also
    applies. With ``sensing_range_m`` given, a leader gap at the range means no leader (cap +inf); without it
    such a gap is taken as a real leader that far away (a loose cap for any range much longer than a braking
    distance).
    """
    obs = _as_obs(obs_phys)
    n = obs.shape[0]
    d = np.zeros(n, dtype=np.int64) if lane_change is None else _as_direction(lane_change, n, "lane_change")
    return _cap(obs, d, _neighbours(obs, d)[:2], dt_s, config, sensing_range_m)


def _secure_gap_m(v_back: np.ndarray, v_front: np.ndarray, config: SafetyConfig) -> np.ndarray:
    """Krauss secure gap (m) of a car at ``v_back`` behind one at ``v_front`` (m/s), beyond the least gap."""
    braking = (v_back**2 - v_front**2) / (2.0 * config.decel_mps2)
    return np.maximum(config.lane_change_headway_s * v_back + braking, 0.0)


def _feasible(obs: np.ndarray, d: np.ndarray, n_lanes: int, target_lane: np.ndarray, config: SafetyConfig,
              sensing_range_m: float | None) -> np.ndarray:
    """Lane-change feasibility [n] given ``target_lane``: rows 1 and 2 of :func:`_neighbours`."""
    target = np.rint(obs[:, I_K]) + d
    keep = d == 0
    feasible = keep | ((target >= 0) & (target < n_lanes))
    if not config.enabled:
        return feasible
    v = np.maximum(obs[:, I_V], 0.0)
    gap = target_lane[:, 0]  # [2, n]: the new leader's gap ahead of the ego, the ego's ahead of the new follower
    v_other = np.maximum(v + target_lane[:, 1], 0.0)  # the new leader's and the new follower's speeds
    v_back = np.where(_IS_EGO_BEHIND, v, v_other)
    v_front = np.where(_IS_EGO_BEHIND, v_other, v)
    least = np.array([[config.lead_gap_min_m], [config.follow_gap_min_m]])
    need = least + _secure_gap_m(v_back, v_front, config)
    if sensing_range_m is not None:
        need = np.minimum(need, sensing_range_m)  # a gap at the range: nobody there
    ok = gap >= need
    return feasible & (keep | (ok[0] & ok[1]))


def lane_change_feasible(
    obs_phys: np.ndarray,
    direction: np.ndarray | int,
    n_lanes: int,
    config: SafetyConfig,
    *,
    sensing_range_m: float | None = None,
) -> np.ndarray:
    """Whether each vehicle may change one lane in ``direction`` (-1 right, 0 keep, +1 left): bool [n].

    0 is always feasible, a missing lane never; otherwise the target lane's leader and follower gaps must be
    secure (module docstring). With ``sensing_range_m`` given, a gap at the range means nobody there.
    """
    check_lanes(n_lanes)
    obs = _as_obs(obs_phys)
    d = _as_direction(direction, obs.shape[0], "direction")
    return _feasible(obs, d, n_lanes, _neighbours(obs, d)[1:], config, sensing_range_m)


def apply_safety(
    obs_phys: np.ndarray,
    accel_mps2: np.ndarray,
    lane_change: np.ndarray,
    n_lanes: int,
    dt_s: float,
    config: SafetyConfig,
    *,
    sensing_range_m: float | None = None,
) -> SafetyResult:
    """Apply the layer to commanded accelerations (m/s^2) and lane changes ({-1, 0, +1}) of n vehicles.

    A refused lane change keeps the lane. An executed one caps the acceleration by the same-lane leader and
    by the target lane's leader, whichever is lower. The neighbours are gathered once for both checks.
    """
    check_lanes(n_lanes)
    obs = _as_obs(obs_phys)
    n = obs.shape[0]
    asked = _as_direction(lane_change, n, "lane_change")
    accel = np.asarray(accel_mps2, dtype=np.float64)
    if accel.shape != (n,):
        accel = np.broadcast_to(accel, (n,))
    neighbours = _neighbours(obs, asked)
    feasible = _feasible(obs, asked, n_lanes, neighbours[1:], config, sensing_range_m)
    executed = np.where(feasible, asked, 0)
    cap = _cap(obs, executed, neighbours[:2], dt_s, config, sensing_range_m)
    capped = accel > cap
    return SafetyResult(
        accel_mps2=np.where(capped, cap, accel),
        lane_change=executed,
        accel_capped=capped,
        lane_refused=asked != executed,
    )
