"""Lane changes of several agents into one lane in the same step (pure math, no SUMO).

The safety layer (:mod:`character_rl.env.safety`) judges each agent's lane change on its own observation,
taken before anyone moves, so two agents can each find a lane free and change into it side by side (one from
the left, one from the right, or one behind the other). SUMO changes lanes one car after another and refuses
(or, with its checks off, crashes) the second. The layer therefore resolves such merges front to back: a
change approved on the observation is executed unless an agent ahead of it, already executed into the same
lane, would stand closer than the lane change's secure gap (least gap plus the Krauss secure gap of the
back car behind the front one, as :func:`~character_rl.env.safety.lane_change_feasible` asks of a new
leader). The refused change earns r_fail like any other.

What an observer needs in order to model the rule, :func:`merge_blocked`, depends only on the changes that
were executed, which it sees: whether a change to the right or to the left would have been refused for
that reason. Rollouts record it and the estimator's observer model uses it (``docs/math.md``).

Positions are the vehicles' front bumpers along their lanes (m); lanes are integer keys (-1: none); on the
ring the positions wrap at ``period_m``.
"""

from __future__ import annotations

import numpy as np

from character_rl.env.safety import SafetyConfig


def _ahead_m(front_m: np.ndarray, back_m: np.ndarray, period_m: float | None) -> np.ndarray:
    """How far (m) each ``front`` is ahead of each ``back`` (broadcast), wrapped into [-period/2, period/2)."""
    d = front_m - back_m
    if period_m is None:
        return d
    return np.mod(d + 0.5 * period_m, period_m) - 0.5 * period_m


def _too_close(ahead_m: np.ndarray, v_back: np.ndarray, v_front: np.ndarray, length_front_m: np.ndarray,
               config: SafetyConfig) -> np.ndarray:
    """Whether a back car ``ahead_m`` behind a front one (front bumpers) is nearer than the secure gap."""
    gap = ahead_m - length_front_m
    braking = (v_back**2 - v_front**2) / (2.0 * config.decel_mps2)
    least = max(config.lead_gap_min_m, config.follow_gap_min_m)
    return gap < least + np.maximum(config.lane_change_headway_s * v_back + braking, 0.0)


def resolve_merges(position_m: np.ndarray, speed_mps: np.ndarray, length_m: np.ndarray, target: np.ndarray,
                   config: SafetyConfig, period_m: float | None = None) -> np.ndarray:
    """Which of the approved lane changes (``target``: the lane each agent changes into, -1 for none) are
    refused because an agent ahead changed into the same lane too close in front: bool [n].

    Front to back per lane (on a ring from the end of the widest space between the lane's incoming cars; at
    equal positions the lower row first); a refused car blocks nobody. With the safety layer off, nothing
    is refused. Arrays are [n] (m, m/s, m, lane key).
    """
    refused = np.zeros(len(target), dtype=bool)
    if not config.enabled:
        return refused
    incoming = np.flatnonzero(target >= 0)
    keys, counts = np.unique(target[incoming], return_counts=True)
    for key in keys[counts > 1].tolist():
        rows = incoming[target[incoming] == key]
        done: list[int] = []
        for j in _front_to_back(position_m[rows], period_m):
            row = int(rows[j])
            if done:
                front = np.array(done)
                ahead = _ahead_m(position_m[front], position_m[row], period_m)
                if ((ahead >= 0) & _too_close(ahead, speed_mps[row], speed_mps[front], length_m[front], config)).any():
                    refused[row] = True
                    continue
            done.append(row)
    return refused


def _front_to_back(position_m: np.ndarray, period_m: float | None) -> list[int]:
    """Order (indices) of cars by position, front first; on a ring cut at the widest space between them."""
    x = position_m
    if period_m is not None:
        up = np.sort(np.mod(x, period_m))
        spaces = np.diff(np.append(up, up[0] + period_m))
        rear = up[(int(np.argmax(spaces)) + 1) % len(up)]  # the car behind the widest space is the last one
        x = np.mod(x - rear, period_m)
    return [int(i) for i in np.lexsort((np.arange(len(x)), -x))]


def merge_blocked(position_m: np.ndarray, speed_mps: np.ndarray, length_m: np.ndarray, side_lanes: np.ndarray,
                  merged: np.ndarray, config: SafetyConfig, period_m: float | None = None) -> np.ndarray:
    """Whether a lane change of each vehicle to the right / to the left would have been refused by
    :func:`resolve_merges`, given the changes executed: bool [n, 2].

    ``side_lanes`` [n, 2]: the keys of each vehicle's right and left lanes (-1: none); ``merged`` [n]: the lane
    each vehicle changed into in this step (-1: none). A vehicle is blocked on a side when a car that changed
    into that lane stands ahead of it (or level, not itself) nearer than the secure gap.
    """
    n = len(merged)
    blocked = np.zeros((n, 2), dtype=bool)
    movers = np.flatnonzero(merged >= 0)
    if not config.enabled or movers.size == 0:
        return blocked
    ahead = _ahead_m(position_m[movers][None, :], position_m[:, None], period_m)  # [n, m]
    close = (ahead >= 0) & _too_close(ahead, speed_mps[:, None], speed_mps[movers][None, :],
                                      length_m[movers][None, :], config)
    close[movers, np.arange(movers.size)] = False  # nobody blocks itself
    for side in range(2):
        into = side_lanes[:, side][:, None] == merged[movers][None, :]
        blocked[:, side] = (close & into & (side_lanes[:, side] >= 0)[:, None]).any(axis=1)
    return blocked
