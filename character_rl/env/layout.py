"""The fixed layouts every layer shares: the 14-number observation, the 18-number policy input, C.

Observation (SPEC §3, appendix G.2): own speed, the relative speeds ``v_x - v`` of the leaders and followers
in the left, same and right lanes, the six bumper-to-bumper gaps in the same order, then the lane index
(0 = rightmost); :data:`OBS_NAMES` names them, ``docs/math.md`` tabulates units and scales. Policy input:
``[o (14, scaled), c scaled to [-1, 1] (3), v*/v_max (1)]``, and with route inputs (``EnvConfig.route_inputs``)
two more, :data:`ROUTE_INPUT_NAMES` (:mod:`character_rl.env.route`). Action: ``[acceleration, lane]`` proto-actions in
[-1, 1]. Reward terms, in this order everywhere: ``(R1, R2, R3, r_fail)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OBS_NAMES: tuple[str, ...] = (
    "v",
    "dv_lL", "dv_lS", "dv_lR", "dv_fL", "dv_fS", "dv_fR",
    "dp_lL", "dp_lS", "dp_lR", "dp_fL", "dp_fS", "dp_fR",
    "k",
)  # fmt: skip
OBS_DIM = len(OBS_NAMES)
OBS_INDEX: dict[str, int] = {name: i for i, name in enumerate(OBS_NAMES)}
I_V = 0
I_DV = slice(1, 7)
I_DP = slice(7, 13)
I_K = 13
# Offsets inside the dv / dp blocks: leader then follower, each left, same, right.
N_NEIGHBOURS = I_DP.stop - I_DP.start  # the six neighbour slots, in this order:
LEADER_LEFT, LEADER_SAME, LEADER_RIGHT, FOLLOWER_LEFT, FOLLOWER_SAME, FOLLOWER_RIGHT = range(N_NEIGHBOURS)

POLICY_INPUT_DIM = OBS_DIM + 3 + 1  # without route inputs
ROUTE_INPUT_NAMES: tuple[str, ...] = ("exit_distance", "exit_lane")  # after v*/v_max, with route inputs
ROUTE_INPUT_DIM = len(ROUTE_INPUT_NAMES)
ROUTE_COLUMNS = slice(POLICY_INPUT_DIM, POLICY_INPUT_DIM + ROUTE_INPUT_DIM)  # of a policy input with route inputs
ACTION_DIM = 2
REWARD_TERM_NAMES: tuple[str, ...] = ("R1", "R2", "R3", "r_fail")
N_REWARD_TERMS = len(REWARD_TERM_NAMES)


def policy_input_dim(route_inputs: bool) -> int:
    """The numbers in a policy input: 18, or 20 with route inputs."""
    return POLICY_INPUT_DIM + (ROUTE_INPUT_DIM if route_inputs else 0)


def check_lanes(n_lanes: int) -> None:
    """One ValueError unless the road has at least one lane."""
    if n_lanes < 1:
        raise ValueError(f"n_lanes must be >= 1, got {n_lanes}")


@dataclass(frozen=True)
class CharacterSpace:
    """The box C of characters: c_k in [low_k, high_k] for k = 1..3 (dimensionless weights); training and
    random episodes draw characters uniformly in it.

    ``axis = k`` (1..3) makes the space a line through the box, C_k = {c : c_k in [low_k, high_k], the other two
    = ``others``}: draws vary c_k alone (Figure 7 read as a reward ablation, SPEC §9). ``others`` (default 0, an
    edge of the box) is the small fixed weight that keeps the other terms from leaving behaviour free. The
    network still sees all three weights, scaled by the box's bounds, so ``others`` must lie inside the other
    two's bounds.
    """

    low: tuple[float, float, float] = (0.0, 0.0, 0.0)
    high: tuple[float, float, float] = (2.0, 2.0, 2.0)
    axis: int | None = None
    others: float = 0.0

    def __post_init__(self) -> None:
        if len(self.low) != 3 or len(self.high) != 3:
            raise ValueError("character_space: low and high need 3 values each (c1, c2, c3)")
        for k, (lo, hi) in enumerate(zip(self.low, self.high, strict=True), start=1):
            if not lo < hi:
                raise ValueError(f"character_space: c{k} needs low < high, got [{lo}, {hi}]")
        if self.axis is None:
            if self.others != 0.0:
                raise ValueError(f"character_space.others: holds the weights off an axis, so it needs axis = 1, 2 "
                                 f"or 3; got others = {self.others} without one")
            return
        if self.axis not in (1, 2, 3) or isinstance(self.axis, bool):
            raise ValueError(f"character_space.axis: must be 1, 2 or 3 (the weight that varies) or absent, "
                             f"got {self.axis!r}")
        for k in self.fixed_components:
            if not self.low[k] <= self.others <= self.high[k]:
                raise ValueError(f"character_space.others: with axis = {self.axis}, c{k + 1} is held at "
                                 f"{self.others:g}, which needs low <= others <= high, got [{self.low[k]}, "
                                 f"{self.high[k]}]")

    def describe(self) -> str:
        """The space in words for messages: "C = [[0, 0, 0], [2, 2, 2]]", or on an axis "C_1 = {c1 in [0, 2], c2 = c3
        = 0}"."""
        if self.axis is None:
            return f"C = [{list(self.low)}, {list(self.high)}]"
        k = self.axis - 1
        others = " = ".join(f"c{j + 1}" for j in self.fixed_components)
        return f"C_{self.axis} = {{c{self.axis} in [{self.low[k]:g}, {self.high[k]:g}], {others} = {self.others:g}}}"

    @property
    def fixed_components(self) -> tuple[int, ...]:
        """Indices (0-based) of the weights held at ``others``: the two off the axis, none without one."""
        return () if self.axis is None else tuple(k for k in range(3) if k != self.axis - 1)

    @property
    def low_array(self) -> np.ndarray:
        return np.asarray(self.low, dtype=np.float64)

    @property
    def high_array(self) -> np.ndarray:
        return np.asarray(self.high, dtype=np.float64)

    def contains(self, c: np.ndarray, atol: float = 1e-9) -> np.ndarray:
        """Whether each row of ``c`` ([..., 3]) lies inside C."""
        c = np.asarray(c, dtype=np.float64)
        inside = np.all((c >= self.low_array - atol) & (c <= self.high_array + atol), axis=-1)
        fixed = list(self.fixed_components)
        return inside & np.all(np.abs(c[..., fixed] - self.others) <= atol, axis=-1) if fixed else inside

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` characters drawn uniformly from C, shape [n, 3] (on an axis, the other weights ``others``)."""
        c = rng.uniform(self.low_array, self.high_array, size=(n, 3))
        c[:, list(self.fixed_components)] = self.others
        return c

    def scale(self, c: np.ndarray) -> np.ndarray:
        """Map c from C to [-1, 1] per component (the network's view of c)."""
        lo, hi = self.low_array, self.high_array
        return 2.0 * (np.asarray(c, dtype=np.float64) - lo) / (hi - lo) - 1.0

    def unscale(self, c_scaled: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`scale`."""
        lo, hi = self.low_array, self.high_array
        return lo + (np.asarray(c_scaled, dtype=np.float64) + 1.0) * 0.5 * (hi - lo)


def policy_input(
    obs_scaled: np.ndarray, c: np.ndarray, v_target_mps: np.ndarray, v_max_mps: float, space: CharacterSpace,
    route: np.ndarray | None = None,
) -> np.ndarray:
    """The 18-number policy input ``[o, scaled c, v*/v_max]`` for a batch ([n, 14], [n, 3], [n]) as float32;
    with ``route`` ([n, 2] scaled route inputs, :func:`character_rl.env.route.scale_route_inputs`) the 20-number
    one, the route inputs last."""
    obs_scaled = np.atleast_2d(obs_scaled)
    if obs_scaled.ndim != 2 or obs_scaled.shape[1] != OBS_DIM:
        raise ValueError(f"obs_scaled: expected [n, {OBS_DIM}] scaled observations (an env's observations are "
                         f"already the [n, {POLICY_INPUT_DIM}] policy input), got shape {obs_scaled.shape}")
    n = obs_scaled.shape[0]
    out = np.empty((n, policy_input_dim(route is not None)), dtype=np.float32)
    out[:, :OBS_DIM] = obs_scaled
    out[:, OBS_DIM : OBS_DIM + 3] = space.scale(np.broadcast_to(c, (n, 3)))
    out[:, POLICY_INPUT_DIM - 1] = np.broadcast_to(np.asarray(v_target_mps, dtype=np.float64), (n,)) / v_max_mps
    if route is not None:
        out[:, ROUTE_COLUMNS] = np.broadcast_to(route, (n, ROUTE_INPUT_DIM))
    return out
