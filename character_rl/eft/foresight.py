"""Foresight (SPEC §10): the kinematic model D on the ring, what a world offers foresight, and an ego's observation
one or more steps ahead.

Pure math on arrays, apart from SUMO. A state is every vehicle's front-bumper position along the ring (m), lane
index, speed (m/s) and length (m). The kinematic model D advances it one step of ``dt`` with accelerations
``a`` (m/s^2) and lane changes ``a^d`` in {-1, 0, +1}::

    v' = clip(v + a dt, 0, v_max),   x' = (x + v' dt) mod L,   lane' = clip(lane + a^d, 0, n_lanes - 1)

The position moves with the new speed, as SUMO's default (Euler) update does; SPEC §10's ``x + v dt`` read
with v the speed after the step. At constant speed both readings agree. D alone has no safety layer: a
predicted lane change into an occupied lane is carried out (the paper's model). With ``Ring.safety`` (the env's
packed constants) the other vehicles' predicted proto-actions pass the env's own safety layer first
(:func:`character_rl.env.kernel.command`: the acceleration cap behind the leader, lane changes only where
feasible), as their real ones will.

:func:`foresee` predicts, for each ego, the world one to ``horizon`` steps ahead: every other vehicle takes the
action the shared actor gives it for its own observation and the character the ego assumes for it (a vehicle the
ego has no character for keeps its speed and lane), the ego takes the null action (a = 0, keep lane), D moves
everyone, and the ego's observation is rebuilt from the predicted state by the env's own neighbour search
(:func:`character_rl.env.kernel.ring_observations`, the compiled twin of
:func:`character_rl.env.observation.ring_neighbours`). Each ego has a world of its own, because its own null
action, and in ``fce`` its assumed characters, differ from the other egos'.

The ring is one :class:`World`; the lane graph of a roundabout with arms is the other
(:class:`~character_rl.eft.network_world.LaneGraphWorld`): :func:`foresee` and the agents see a world only
through its ``observe``, ``step`` (D) and ``scale``, and a state only through ``copies``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np

from character_rl.env import kernel
from character_rl.env.action import acceleration_from_proto, post_process
from character_rl.env.layout import ACTION_DIM, I_K, I_V, OBS_DIM, CharacterSpace, policy_input
from character_rl.env.observation import scale_observation
from character_rl.rl.policy import ActFn

S = TypeVar("S", bound="WorldState")


class WorldState(Protocol):
    """A state of every vehicle, in one world ([N] arrays) or several (leading axes)."""

    def copies(self: S, n_worlds: int) -> S:
        """``n_worlds`` copies of a single world as [n_worlds, ...]."""
        ...


class World(Protocol[S]):
    """What foresight needs of a world: its observation of a state, its D, its scaling, and the constants of the
    proto-action's map (m/s, s, m/s^2) and of the safety layer (``safety``: the env's packed constants, or None)."""

    @property
    def v_max_mps(self) -> float: ...
    @property
    def dt_s(self) -> float: ...
    @property
    def a_min_mps2(self) -> float: ...
    @property
    def a_max_mps2(self) -> float: ...
    @property
    def safety(self) -> np.ndarray | None: ...

    def observe(self, state: S) -> np.ndarray:
        """Physical observations [..., N, 14] of every vehicle of every world of ``state``."""
        ...

    def step(self, state: S, accel_mps2: np.ndarray, lane_change: np.ndarray) -> S:
        """D: the state one step later, for accelerations (m/s^2) and lane changes (-1, 0, +1) [..., N]."""
        ...

    def scale(self, obs_phys: np.ndarray) -> np.ndarray:
        """The policy's [-1, 1] view (float32) of physical observations [..., 14]."""
        ...


@dataclass(frozen=True, kw_only=True)
class WorldConstants:
    """The constants of D and of the observation every world of foresight has: the lane count that scales ``k``,
    sensing range (m), speed limit (m/s), step (s), acceleration bounds (m/s^2) of the proto-action's map;
    ``safety``: the env's constants (:func:`character_rl.env.kernel.pack_constants`) to predict through its safety
    layer, or None."""

    n_lanes: int
    sensing_range_m: float
    v_max_mps: float
    dt_s: float
    a_min_mps2: float
    a_max_mps2: float
    safety: np.ndarray | None = None

    def scale(self, obs_phys: np.ndarray) -> np.ndarray:
        """The policy's [-1, 1] view (float32) of physical observations [..., 14], as the env scales them."""
        return scale_observation(obs_phys, self.v_max_mps, self.sensing_range_m, self.n_lanes)


@dataclass(frozen=True, kw_only=True)
class Ring(WorldConstants):
    """The ring of circumference ``length_m`` (m) and the constants of D and of the observation."""

    length_m: float

    def observe(self, state: RingState) -> np.ndarray:
        """Physical observations [..., N, 14] of every vehicle of every world of ``state`` ([..., N])."""
        n = state.position_m.shape[-1]
        x, lane, v = (np.ascontiguousarray(a.reshape(-1, n)) for a in (state.position_m, state.lane, state.speed_mps))
        out = np.empty((x.shape[0], n, OBS_DIM))
        for w in range(x.shape[0]):
            out[w] = kernel.ring_observations(x[w], lane[w], v[w], state.length_m, self.length_m, self.n_lanes,
                                              self.sensing_range_m)[0]
        return out.reshape(*state.position_m.shape, OBS_DIM)

    def step(self, state: RingState, accel_mps2: np.ndarray, lane_change: np.ndarray) -> RingState:
        """D on the ring: :func:`kinematic_step`."""
        return kinematic_step(state, accel_mps2, lane_change, self)


@dataclass(frozen=True)
class RingState:
    """Vehicles on the ring: ``position_m`` (front bumper, m, in [0, L)), ``lane`` (int64), ``speed_mps``, each
    [..., N] (leading axes: several worlds), and ``length_m`` [N] (m), the same in every world."""

    position_m: np.ndarray
    lane: np.ndarray
    speed_mps: np.ndarray
    length_m: np.ndarray

    def copies(self, n_worlds: int) -> RingState:
        """``n_worlds`` copies of a single world [N] as [n_worlds, N]."""
        def repeat(a: np.ndarray) -> np.ndarray:
            return np.repeat(a[None], n_worlds, axis=0)

        return RingState(repeat(self.position_m), repeat(self.lane), repeat(self.speed_mps), self.length_m)


def kinematic_step(state: RingState, accel_mps2: np.ndarray, lane_change: np.ndarray, ring: Ring) -> RingState:
    """D (module docstring): the state one step of ``ring.dt_s`` later, for accelerations ``accel_mps2`` (m/s^2)
    and lane changes ``lane_change`` (-1, 0, +1), both shaped like the state's arrays."""
    speed = np.clip(state.speed_mps + accel_mps2 * ring.dt_s, 0.0, ring.v_max_mps)
    position = np.mod(state.position_m + speed * ring.dt_s, ring.length_m)
    position = np.where(position >= ring.length_m, 0.0, position)  # -tiny mod L rounds to L
    lane = np.clip(state.lane + np.asarray(lane_change, dtype=np.int64), 0, ring.n_lanes - 1)
    return RingState(position, lane, speed, state.length_m)


@dataclass(frozen=True)
class Foresight:
    """What :func:`foresee` predicts: each ego's physical observation ``horizon`` steps ahead [E, 14], and the
    proto-actions [E, N, 2] it predicted for every vehicle at the first step (NaN: the null action, for the ego
    itself and for vehicles it has no character for)."""

    observation: np.ndarray
    proto: np.ndarray


def predicted_actions(obs_phys: np.ndarray, assumed: np.ndarray, v_target_mps: np.ndarray, act: ActFn,
                      world: World[S], space: CharacterSpace) -> np.ndarray:
    """Proto-actions [E, N, 2] of every vehicle of E worlds: the actor's output for its observation ``obs_phys``
    ([E, N, 14] physical, or [N, 14] shared by all worlds), the character ``assumed`` [E, N, 3] and its target
    speed ``v_target_mps`` [N] (m/s); NaN where a row of ``assumed`` has a NaN (no character: the null action).
    Worlds that share the observations and the characters (``oracle``, ``inferred`` at the first step) are
    evaluated once."""
    n_worlds, n = assumed.shape[:2]
    if obs_phys.ndim == 2 and np.array_equal(assumed, np.broadcast_to(assumed[:1], assumed.shape), equal_nan=True):
        return np.repeat(predicted_actions(obs_phys[None], assumed[:1], v_target_mps, act, world, space), n_worlds, 0)
    obs = np.broadcast_to(obs_phys, (n_worlds, n, OBS_DIM)).reshape(-1, OBS_DIM)
    chars = assumed.reshape(-1, 3)
    modelled = np.isfinite(chars).all(axis=1)
    proto = np.full((n_worlds * n, ACTION_DIM), np.nan)
    if modelled.any():
        x = policy_input(world.scale(obs[modelled]), chars[modelled], np.tile(v_target_mps, n_worlds)[modelled],
                         world.v_max_mps, space)
        proto[modelled] = act(x)
    return proto.reshape(n_worlds, n, ACTION_DIM)


def actions_of(proto: np.ndarray, world: World[S], obs_phys: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(accelerations m/s^2, lane changes) of proto-actions [..., 2]; a NaN row is the null action (0, keep).
    With ``world.safety`` and the vehicles' physical observations ``obs_phys`` [..., 14] (broadcast to the
    proto-actions' shape), the env's safety layer caps the accelerations and refuses infeasible lane changes."""
    null = ~np.isfinite(proto).all(axis=-1)
    clean = np.where(null[..., None], 0.0, proto)
    if world.safety is not None and obs_phys is not None:
        obs = np.ascontiguousarray(np.broadcast_to(obs_phys, (*proto.shape[:-1], OBS_DIM)).reshape(-1, OBS_DIM))
        real, lanes = kernel.command(obs, np.ascontiguousarray(clean.reshape(-1, ACTION_DIM)), world.safety)[:2]
        accel, lane = real[2].reshape(null.shape), lanes[1].reshape(null.shape)
    else:
        accel = acceleration_from_proto(clean[..., 0], world.a_min_mps2, world.a_max_mps2)
        lane = post_process(clean[..., 1])
    return np.where(null, 0.0, accel), np.where(null, 0, lane)


def foresee(state: S, obs_phys: np.ndarray, egos: np.ndarray, assumed: np.ndarray, v_target_mps: np.ndarray,
            act: ActFn, world: World[S], space: CharacterSpace, horizon: int = 1) -> Foresight:
    """Each ego's observation ``horizon`` steps ahead (module docstring).

    ``state`` [N] and ``obs_phys`` [N, 14]: every vehicle now (physical units); ``egos`` [E]: the egos' rows;
    ``assumed`` [E, N, 3]: the character each ego assumes for each vehicle (NaN: none, the vehicle keeps its speed
    and lane); ``v_target_mps`` [N] (m/s). The egos' own rows of ``assumed`` are not used: an ego takes the null
    action."""
    if horizon < 1:
        raise ValueError(f"horizon: must be an integer >= 1 (steps of D), got {horizon}")
    egos = np.asarray(egos, dtype=np.int64)
    n_worlds = len(egos)
    assumed = np.asarray(assumed, dtype=np.float64)
    worlds, seen, first = state.copies(n_worlds), obs_phys, None
    for _ in range(horizon):
        proto = predicted_actions(seen, assumed, v_target_mps, act, world, space)
        proto[np.arange(n_worlds), egos] = np.nan  # the ego itself: the null action
        first = proto if first is None else first
        accel, lane = actions_of(proto, world, seen)
        worlds = world.step(worlds, accel, lane)
        seen = world.observe(worlds)
    assert first is not None
    return Foresight(seen[np.arange(n_worlds), egos], first)


def check_state(state: S, obs_phys: np.ndarray, world: World[S]) -> None:
    """A RuntimeError unless the observations rebuilt from ``state`` are the env's own ``obs_phys`` [N, 14] (within
    1e-9): the state read from the env (lanes, positions, lengths, routes) is the one its neighbour search saw."""
    rebuilt = world.observe(state)
    if rebuilt.shape != obs_phys.shape or not np.allclose(rebuilt, obs_phys, rtol=0.0, atol=1e-9):
        worst = np.unravel_index(np.nanargmax(np.abs(rebuilt - obs_phys)), obs_phys.shape)
        raise RuntimeError(f"eft: the state read from the env does not give back its observations (vehicle row "
                           f"{worst[0]}, index {worst[1]}: {rebuilt[worst]:g} against {obs_phys[worst]:g}); the "
                           "env's lanes, positions, routes or vehicle lengths are not what foresight assumes")


def state_of(obs_phys: np.ndarray, position_m: np.ndarray, length_m: np.ndarray) -> RingState:
    """The ring state [N] of vehicles whose physical observations [N, 14] (own speed, lane index), ring positions
    (m) and lengths (m) are given."""
    return RingState(np.asarray(position_m, dtype=np.float64), np.rint(obs_phys[:, I_K]).astype(np.int64),
                     np.ascontiguousarray(obs_phys[:, I_V], dtype=np.float64), np.asarray(length_m, dtype=np.float64))
