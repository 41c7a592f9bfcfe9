"""Driving a scenario with a policy and recording what every vehicle did, step by step.

`drive` plays one episode on either world (the ring or a roundabout with trips): the learning agents act with a
deterministic policy (proto-actions from [n, 18] inputs), SUMO drives the rest. The `Recording` keeps every
vehicle's physical observation at every step (NaN while a vehicle is not on the road: before it enters, between
two trips, after it leaves), where it is, and what an observer needs to model the world's rules; the behaviour
figure and the trajectory files are computed from it. Vehicles that enter during the episode get their column
when they first appear.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from character_rl.env.config import EnvConfig
from character_rl.env.core import RingTraffic
from character_rl.env.layout import ACTION_DIM, N_NEIGHBOURS, OBS_DIM
from character_rl.env.network import make_traffic
from character_rl.rl.policy import ActFn, torch_threads


@dataclass
class Recording:
    """One episode: vehicles in a fixed order (of first sight), observations [T+1, V, 14] (m, m/s),
    proto-actions [T, V, 2] (NaN for SUMO's vehicles and absent agents).

    ``neighbours`` [T+1, V, 6]: who each vehicle's six neighbours were, as positions in ``vehicle_ids`` (-1: a
    wall, nobody within the sensing range, or an absent vehicle). Where the vehicles were: ``lane_code`` [T+1, V]
    (codes into ``lane_ids``; 0 = absent) and ``lane_position_m`` [T+1, V]; ``trip`` [T+1, V] the agents' trip
    number (0: no trips, as on the ring, and for SUMO's vehicles); ``walls`` [T+1, V, 2] no lane on the right /
    left (:meth:`RingTraffic.all_vehicle_walls`); ``lane_change`` [T, V] each vehicle's lane
    change from t to t + 1 along the lanes' continuation (0 where absent at either). The world's rules, per
    agent and step (False elsewhere): ``lane_closed`` [T, V, 2] a change to the right / left would have been
    refused by a rule besides the safety layer's gap check (:meth:`RingTraffic.lane_closed`), ``accel_held``
    [T, V] SUMO realised less than the layer's command (right of way, a slower lane ahead), ``lane_by_world``
    [T, V] SUMO changed the agent's lane for its route (:meth:`RingTraffic.world_flags`). A trip's last
    observation and the next trip's first are of different trips, so no row joins them. Fields after ``dt_s``
    are None where not known (the FCD reader's: see :mod:`character_rl.trajectories.fcd`).
    """

    vehicle_ids: list[str]
    is_agent: np.ndarray
    characters: np.ndarray  # [V, 3], NaN for background vehicles
    v_target_mps: np.ndarray  # [V]
    obs_phys: np.ndarray
    proto: np.ndarray
    dt_s: float
    neighbours: np.ndarray | None = None
    lane_ids: list[str] | None = None
    lane_code: np.ndarray | None = None
    lane_position_m: np.ndarray | None = None
    trip: np.ndarray | None = None
    walls: np.ndarray | None = None
    lane_change: np.ndarray | None = None
    lane_closed: np.ndarray | None = None
    accel_held: np.ndarray | None = None
    lane_by_world: np.ndarray | None = None


# Per-vehicle arrays of a recording: (time steps beyond T, trailing shape, dtype, fill).
_FIELDS: dict[str, tuple[int, tuple[int, ...], type, object]] = {
    "obs_phys": (1, (OBS_DIM,), np.float64, np.nan),
    "proto": (0, (ACTION_DIM,), np.float64, np.nan),
    "neighbours": (1, (N_NEIGHBOURS,), np.int64, -1),
    "lane_code": (1, (), np.int64, 0),
    "lane_position_m": (1, (), np.float64, np.nan),
    "trip": (1, (), np.int64, 0),
    "walls": (1, (2,), np.bool_, False),
    "lane_closed": (0, (2,), np.bool_, False),
    "accel_held": (0, (), np.bool_, False),
    "lane_by_world": (0, (), np.bool_, False),
}


class _Tape:
    """The per-vehicle arrays of :data:`_FIELDS` for ``steps`` steps, a column per vehicle, grown as vehicles
    appear (the capacity doubles, so a busy roundabout costs a few copies per episode)."""

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.ids: list[str] = []
        self.column: dict[str, int] = {}
        self.arrays = {name: self._new(name, 16) for name in _FIELDS}

    def _new(self, name: str, width: int) -> np.ndarray:
        extra, shape, dtype, fill = _FIELDS[name]
        return np.full((self.steps + extra, width, *shape), fill, dtype=dtype)

    def columns(self, ids: list[str]) -> np.ndarray:
        """The columns of ``ids``, new ones added."""
        for vid in ids:
            if vid not in self.column:
                self.column[vid] = len(self.ids)
                self.ids.append(vid)
        width = self.arrays["obs_phys"].shape[1]
        if len(self.ids) > width:
            for name, old in self.arrays.items():
                self.arrays[name] = grown = self._new(name, max(2 * width, len(self.ids)))
                grown[:, :width] = old
        return np.array([self.column[v] for v in ids], dtype=np.int64)

    def see(self, t: int, core: RingTraffic) -> None:
        """Everything the road shows after step ``t`` (t = 0: after the reset)."""
        ids, obs = core.all_vehicle_observations()
        cols = self.columns(ids)
        a = self.arrays
        a["obs_phys"][t, cols] = obs
        who = core.all_vehicle_neighbours()
        a["neighbours"][t, cols] = np.where(who >= 0, cols[who], -1)
        a["lane_code"][t, cols], a["lane_position_m"][t, cols] = core.all_vehicle_lanes()
        a["walls"][t, cols] = core.all_vehicle_walls()

    def trimmed(self) -> dict[str, np.ndarray]:
        return {name: array[:, : len(self.ids)] for name, array in self.arrays.items()}


class TripNumbers:
    """Each learning agent's trip number as a recording numbers its snapshots (``Recording.trip``; 0 on the ring: no
    trips): the reset's (:meth:`RingTraffic.agent_trips`); after a step, the snapshot shows the trip each agent drove
    in it (the car of a trip that ended in the step is still seen), and the next snapshots the next trip's."""

    def __init__(self, core: RingTraffic) -> None:
        self._index = {a: i for i, a in enumerate(core.agent_ids)}
        self.now = core.agent_trips()  # [n_agents]: of the car each agent has on the road, or will have next

    def after_step(self, acting: Sequence[str], ended: np.ndarray) -> np.ndarray:
        """[n_agents] the trip numbers of the snapshot after a step driven by the agents ``acting`` (in the step's
        rows), of whom those whose trip ``ended`` [len(acting)] go on to their next trip."""
        shown = self.now.copy()
        self.now[[self._index[a] for a, done in zip(acting, ended.tolist(), strict=True) if done]] += 1
        return shown


def drive(config: EnvConfig, act: ActFn, characters: np.ndarray, v_target_mps: np.ndarray, seed: int,
          steps: int | None = None, core: RingTraffic | None = None,
          on_step: Callable[[int], object] | None = None) -> Recording:
    """Play one episode of ``steps`` (default: the config's T) with ``act`` for the agents; record everything.

    Pass an open ``core`` to reuse its SUMO session (libsumo allows one per process); ``on_step(1)`` is called
    after every step (e.g. a progress bar's ``update``). ``act`` runs on one torch thread: on a row per agent,
    one is the fastest, and more only spin against whatever else the machine runs.
    """
    steps = config.episode_steps if steps is None else steps
    own = core is None
    core = core or make_traffic(config)
    try:
        with torch_threads(1):
            core.reset(seed, characters, v_target_mps)
            tape = _Tape(steps)
            tape.see(0, core)
            agent_cols = tape.columns(core.agent_ids)
            trips = TripNumbers(core)
            tape.arrays["trip"][0, agent_cols] = trips.now
            x = core.policy_inputs(core.observations()[1])
            for t in range(steps):
                if not core.alive.any():
                    break
                driving = core.agent_ids_driving()
                acting = tape.columns(driving)
                a = np.asarray(act(x), dtype=np.float64).reshape(-1, ACTION_DIM)
                r = core.step(a)
                tape.arrays["proto"][t, acting] = a
                tape.arrays["lane_closed"][t, acting] = core.lane_closed(r)
                held, by_world, ended = core.world_flags(r)
                tape.arrays["accel_held"][t, acting], tape.arrays["lane_by_world"][t, acting] = held, by_world
                tape.see(t + 1, core)
                tape.arrays["trip"][t + 1, agent_cols] = trips.after_step(driving, ended)
                x = core.next_inputs(r)
                if on_step is not None:
                    on_step(1)
            return _recording(config, core, tape, agent_cols)
    finally:
        if own:
            core.close()


def _recording(config: EnvConfig, core: RingTraffic, tape: _Tape, agent_cols: np.ndarray) -> Recording:
    """The episode's :class:`Recording`, with every vehicle's lane changes from its lanes."""
    a = tape.trimmed()
    n_veh = len(tape.ids)
    is_agent = np.zeros(n_veh, dtype=bool)
    is_agent[agent_cols] = True
    chars = np.full((n_veh, 3), np.nan)
    chars[agent_cols] = core.characters
    vt = np.full(n_veh, config.v_target_mps)
    vt[agent_cols] = core.v_target
    lane_ids = core.lane_ids()
    lane_change = lane_changes(a["lane_code"], lane_ids, core.lane_change_between)
    return Recording(list(tape.ids), is_agent, chars, vt, a["obs_phys"], a["proto"], config.step_length_s,
                     a["neighbours"], lane_ids, a["lane_code"], a["lane_position_m"], a["trip"], a["walls"],
                     lane_change, a["lane_closed"], a["accel_held"], a["lane_by_world"])


def lane_changes(lane_code: np.ndarray, lane_ids: list[str], between: Callable[[str, str], int]) -> np.ndarray:
    """[T, V] every vehicle's lane change from step t to t + 1, from its lane codes [T+1, V] (into ``lane_ids``;
    0: absent, then no change) and the world's ``between(lane id before, lane id after)``, asked once per pair."""
    before, after = lane_code[:-1], lane_code[1:]
    change = np.zeros(before.shape, dtype=np.int64)
    moved = (before != after) & (before > 0) & (after > 0)
    pairs, which = np.unique(before[moved] * len(lane_ids) + after[moved], return_inverse=True)
    per_pair = [between(lane_ids[p // len(lane_ids)], lane_ids[p % len(lane_ids)]) for p in pairs.tolist()]
    change[moved] = np.array(per_pair, dtype=np.int64)[which]
    return change
