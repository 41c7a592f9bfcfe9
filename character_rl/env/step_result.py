"""What one step of :class:`~character_rl.env.core.RingTraffic` produced for its agents: views into the kernels'
packed arrays, made when read, and what the world and the merge rule add."""

from __future__ import annotations

import numpy as np

from character_rl.env import kernel
from character_rl.env.layout import OBS_DIM


class StepResult:
    """What one step produced for the n agents alive before it (arrays indexed like them).

    Holds the kernels' packed arrays (:func:`~character_rl.env.kernel.command` and
    :func:`~character_rl.env.kernel.outcome`); each field is a view into them, made when read.
    """

    __slots__ = ("_command_flags", "_command_lanes", "_command_real", "_lane_executed", "_merge_blocked",
                 "_outcome_flags", "_outcome_real", "inputs", "n_clipped", "n_crashed", "world")

    def __init__(self, inputs: np.ndarray, n_crashed: int, n_clipped: int, command_real: np.ndarray,
                 command_lanes: np.ndarray, command_flags: np.ndarray, outcome_real: np.ndarray,
                 lane_executed: np.ndarray, outcome_flags: np.ndarray,
                 world: dict[str, np.ndarray] | None = None, merge_blocked: np.ndarray | None = None) -> None:
        self.inputs = inputs  # [n, 18] float32 policy inputs at t+1 (scaled observation, the reset's c and v*)
        self.n_crashed, self.n_clipped = n_crashed, n_clipped
        self.world = world  # per-agent [n] arrays of what a world beyond the ring adds (env/network.py)
        self._command_real, self._command_lanes, self._command_flags = command_real, command_lanes, command_flags
        self._outcome_real, self._lane_executed, self._outcome_flags = outcome_real, lane_executed, outcome_flags
        self._merge_blocked = merge_blocked  # None: no agent changed lanes, nobody blocked

    @property
    def obs_scaled(self) -> np.ndarray:
        """[n, 14] float32 at t+1."""
        return self.inputs[:, :OBS_DIM]

    @property
    def obs_phys(self) -> np.ndarray:
        """[n, 14] at t+1 (m, m/s, lane index)."""
        return self._outcome_real[:, :OBS_DIM]

    @property
    def terms(self) -> np.ndarray:
        """[n, 4] reward terms (R1, R2, R3, r_fail)."""
        return self._outcome_real[:, OBS_DIM:kernel.REWARD_COLUMN]

    @property
    def reward(self) -> np.ndarray:
        """[n] c . (R1, R2, R3) + r_fail."""
        return self._outcome_real[:, kernel.REWARD_COLUMN]

    @property
    def accel_realised(self) -> np.ndarray:
        """[n] m/s^2 measured from the speed change."""
        return self._outcome_real[:, kernel.ACCEL_REALISED_COLUMN]

    @property
    def crashed(self) -> np.ndarray:
        """[n] bool: collided, or left the road."""
        return self._outcome_flags[0]

    @property
    def backstop_accel(self) -> np.ndarray:
        """[n] bool: SUMO changed the applied acceleration."""
        return self._outcome_flags[1]

    @property
    def backstop_lane(self) -> np.ndarray:
        """[n] bool: SUMO refused an approved lane change."""
        return self._outcome_flags[2]

    @property
    def lane_executed(self) -> np.ndarray:
        """[n] the lane change that happened (-1, 0, 1)."""
        return self._lane_executed

    @property
    def accel_commanded(self) -> np.ndarray:
        """[n] m/s^2 before the safety layer."""
        return self._command_real[0]

    @property
    def accel_applied(self) -> np.ndarray:
        """[n] m/s^2 after the safety layer and the speed bounds [0, v_max]."""
        return self._command_real[2]

    @property
    def lane_requested(self) -> np.ndarray:
        """[n] in {-1, 0, 1}."""
        return self._command_lanes[0]

    @property
    def lane_approved(self) -> np.ndarray:
        """[n] in {-1, 0, 1}: the lane change the safety layer let through, sent to SUMO."""
        return self._command_lanes[1]

    @property
    def accel_capped(self) -> np.ndarray:
        """[n] bool: the safety layer lowered the acceleration."""
        return self._command_flags[0]

    @property
    def lane_refused(self) -> np.ndarray:
        """[n] bool: the requested lane change was refused, by the safety layer or a missing lane."""
        return self._command_flags[1]

    @property
    def clipped(self) -> np.ndarray:
        """[n] bool: the proto-action was outside [-1, 1] and got clipped."""
        return self._command_flags[2]

    @property
    def merge_blocked(self) -> np.ndarray:
        """[n, 2] bool: a change to the right / left would have been refused at this step because another agent
        changed into that lane just ahead (:func:`~character_rl.env.merges.merge_blocked`)."""
        if self._merge_blocked is None:
            return np.zeros((len(self._lane_executed), 2), dtype=bool)
        return self._merge_blocked
