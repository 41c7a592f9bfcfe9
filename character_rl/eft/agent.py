"""Agents that think ahead (SPEC §10), driving a :class:`~character_rl.env.core.RingTraffic` on a ring or a
:class:`~character_rl.env.network.NetworkTraffic` on a roundabout with arms.

:class:`EftDriver` gives every learning agent a mode (:data:`~character_rl.eft.config.MODES`): ``none`` acts with
the policy on its observation; the others foresee (:func:`~character_rl.eft.foresight.foresee`) the world after
``EftConfig.horizon`` steps with their neighbours' characters taken as the true ones (``oracle``), the online
estimates (``inferred``, :mod:`~character_rl.eft.online`) or their own (``fce``), and act with their own character
on the predicted observation. Any subset of agents may think ahead; an agent predicts the others with the plain
policy (one level of thinking: nobody models the others' foresight). The world (the ring's D or the lane
graph's, :mod:`~character_rl.eft.network_world`) follows the env's engine; its state is read through the env's
accessors, and checked at every reset against the env's own observations.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from character_rl.eft.config import EftConfig, check_modes
from character_rl.eft.foresight import Foresight, Ring, RingState, World, WorldState, check_state, foresee, state_of
from character_rl.eft.network_world import LaneGraphWorld, NetworkState
from character_rl.eft.network_world import state_of as network_state_of
from character_rl.eft.online import OnlineInference, WorldRules
from character_rl.env import kernel
from character_rl.env.core import BACKSTOP_TOLERANCE_MPS2, RingTraffic
from character_rl.env.layout import policy_input, policy_input_dim
from character_rl.env.network import NetworkTraffic
from character_rl.env.step_result import StepResult
from character_rl.rl.policy import Policy
from character_rl.scenario.population import Population
from character_rl.scenario.ring import RingScenario
from character_rl.trajectories.drive import TripNumbers
from character_rl.trajectories.table import trajectory_meta


def vehicle_lengths(population: Population, ids: Sequence[str]) -> np.ndarray:
    """Length (m) of each vehicle of ``ids``, by the ids :func:`~character_rl.scenario.population.place_on_ring`
    gives: ``agent_i`` of the agents' vType, ``bg_k`` of the k-th background car's group's."""
    background = [g.vtype.length_m for g in population.background for _ in range(g.count)]
    lengths = []
    for vid in ids:
        if vid.startswith("agent_"):
            lengths.append(population.agent_vtype.length_m)
        elif vid.startswith("bg_") and vid[3:].isdigit() and int(vid[3:]) < len(background):
            lengths.append(background[int(vid[3:])])
        else:
            raise RuntimeError(f"eft: vehicle {vid!r} is none of the population's (agent_i, bg_k)")
    return np.array(lengths, dtype=np.float64)


def _safety_constants(core: RingTraffic) -> np.ndarray:
    """The env's packed constants (:func:`~character_rl.env.kernel.pack_constants`), for its safety layer."""
    c = core.config
    return kernel.pack_constants(c.reward, c.safety, dt_s=c.step_length_s, v_max_mps=c.v_max_mps,
                                 lane_change_W=c.lane_change_W, n_lanes=core.n_lanes,
                                 sensing_range_m=core.sensing_range_m, backstop_tolerance_mps2=BACKSTOP_TOLERANCE_MPS2)


def ring_of(core: RingTraffic, safety: bool = False) -> Ring:
    """The ring and constants of ``core``'s world (with ``safety``, its safety layer's); a ValueError for a world
    that is not a ring."""
    if not isinstance(core.scenario, RingScenario) or type(core) is not RingTraffic:
        raise ValueError(f"scenario: {core.scenario.path} is not a ring (its engine is {type(core).__name__})")
    return Ring(length_m=core.geometry.length_m, **_world_constants(core, safety))


def lane_graph_world_of(core: NetworkTraffic, safety: bool = False) -> LaneGraphWorld:
    """The lane graph and constants of ``core``'s roundabout (with ``safety``, its safety layer's)."""
    return LaneGraphWorld(graph=core.graph, **_world_constants(core, safety))


def _world_constants(core: RingTraffic, safety: bool) -> dict[str, Any]:
    """The :class:`~character_rl.eft.foresight.WorldConstants` of ``core``'s world, as keyword arguments."""
    c = core.config
    return {"n_lanes": core.n_lanes, "sensing_range_m": core.sensing_range_m, "v_max_mps": c.v_max_mps,
            "dt_s": c.step_length_s, "a_min_mps2": c.reward.a_min_mps2, "a_max_mps2": c.reward.a_max_mps2,
            "safety": _safety_constants(core) if safety else None}


def check_policy(policy: Policy) -> None:
    """One ValueError unless EFT can think ahead with ``policy``: its kinematic model D predicts the observations of
    the next step, not a route-input policy's route inputs (``Policy.route_inputs``), so such a policy is refused."""
    if policy.route_inputs:
        raise ValueError(f"policy: EFT takes a policy of {policy_input_dim(False)} inputs; this one takes "
                         f"{policy.actor.input_dim}, with route inputs (env.route_inputs), which EFT's kinematic model "
                         "does not predict: give a policy trained without route inputs")


class WorldReader(Protocol):
    """A world of foresight and how to read its state from the env's engine: :meth:`reset` with the vehicles of
    a new episode, :meth:`read` every vehicle now (in the rows of ``RingTraffic.all_vehicle_observations``)."""

    @property
    def world(self) -> World[Any]: ...

    def reset(self, ids: list[str]) -> None: ...

    def read(self, ids: list[str], obs: np.ndarray) -> WorldState: ...


class RingReader:
    """The ring of a :class:`RingTraffic`: ring positions from the lanes' edges, lengths from the population."""

    def __init__(self, core: RingTraffic, safety: bool) -> None:
        self.core, self.world = core, ring_of(core, safety)
        self._lengths = np.zeros(0)

    def reset(self, ids: list[str]) -> None:
        self._lengths = vehicle_lengths(self.core.population, ids)

    def read(self, ids: list[str], obs: np.ndarray) -> RingState:
        codes, lane_position = self.core.all_vehicle_lanes()
        lane_ids = self.core.lane_ids()
        edges = [lane_ids[c].rpartition("_")[0] for c in codes]
        return state_of(obs, self.core.geometry.ring_position(edges, lane_position), self._lengths)


class LaneGraphReader:
    """The lane graph of a :class:`NetworkTraffic`: lanes, positions, lengths, route hints and lane history as its
    search read them (:meth:`NetworkTraffic.lane_graph_state`); an agent whose trip has just ended (the env takes
    its car off before the next step) is not on the road."""

    def __init__(self, core: NetworkTraffic, safety: bool) -> None:
        self.core, self.world = core, lane_graph_world_of(core, safety)

    def reset(self, ids: list[str]) -> None:
        pass

    def read(self, ids: list[str], obs: np.ndarray) -> NetworkState:
        core = self.core
        lane, position, length, route, history = core.lane_graph_state()
        agent = {a: i for i, a in enumerate(core.agent_ids)}
        present = np.array([v not in agent or bool(core.on_road[agent[v]]) for v in ids], dtype=bool)
        return network_state_of(obs, ids, lane, position, length, route, history, core.sim.time_s, present)


def reader_of(core: RingTraffic, safety: bool = False) -> WorldReader:
    """The world of ``core``'s engine: the lane graph's on a roundabout, the ring's on a ring."""
    return LaneGraphReader(core, safety) if isinstance(core, NetworkTraffic) else RingReader(core, safety)


class EftDriver:
    """The agents of ``core`` acting in their ``modes`` (one per agent, :data:`~character_rl.eft.config.MODES`):
    :meth:`reset`, then per step :meth:`act` and :meth:`step`."""

    def __init__(self, core: RingTraffic, policy: Policy, modes: Sequence[str], config: EftConfig | None = None
                 ) -> None:
        self.config = config or EftConfig()
        self.reader = reader_of(core, self.config.safety)
        self.world = self.reader.world
        modes = list(modes)
        check_modes(modes)
        if len(modes) != len(core.agent_ids):
            raise ValueError(f"modes: one per learning agent ({len(core.agent_ids)}), got {len(modes)}")
        check_policy(policy)
        self.core, self.policy, self.modes = core, policy, np.array(modes)
        meta = trajectory_meta(core.config, core.sensing_range_m, core.n_lanes, str(core.scenario.path))
        self.online = (OnlineInference(policy, meta, self.config, core.lane_change_between) if "inferred" in modes
                       else None)
        self.last: Foresight | None = None  # the last step's foresight (None: nobody thought ahead)

    @property
    def ring(self) -> Ring:
        """The world's ring (a driver on a ring)."""
        if not isinstance(self.world, Ring):
            raise TypeError(f"eft: this driver's world is a {type(self.world).__name__}, not a ring")
        return self.world

    def reset(self, seed: int, characters: np.ndarray, v_target_mps: np.ndarray) -> np.ndarray:
        """Start an episode (:meth:`RingTraffic.reset`); returns the agents' policy inputs [n, 18]."""
        core = self.core
        core.reset(seed, characters, v_target_mps)
        ids, obs = core.all_vehicle_observations()
        self.reader.reset(ids)
        check_state(self.reader.read(ids, obs), obs, self.world)
        agent = {a: i for i, a in enumerate(core.agent_ids)}
        # by vehicle id: the agents' (the same id on every trip); SUMO's cars, also those inserted later, have no
        # character (NaN) and the env's v*
        self.truth = {a: core.characters[i] for a, i in agent.items()}
        self.v_target = {a: float(core.v_target[i]) for a, i in agent.items()}
        self._rows_of: list[str] = []  # the ids whose truth and v* rows are cached (_by_row)
        if self.online is not None:
            self._trips = TripNumbers(core)
            self.online.reset(core.agent_ids, core.characters, core.v_target, core.config.v_target_mps)
            self.online.record(ids, obs, *self._where(ids, self._trips.now))
            self._see()
        return core.policy_inputs(core.observations()[1])

    def _by_row(self, ids: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """The true characters [N, 3] (NaN: SUMO's cars) and target speeds [N] (m/s) of the vehicles ``ids`` (a
        snapshot's rows)."""
        if ids != self._rows_of:
            self._rows_of = list(ids)
            nan, v_default = np.full(3, np.nan), self.core.config.v_target_mps
            self._truth_rows = np.array([self.truth.get(v, nan) for v in ids], dtype=np.float64).reshape(len(ids), 3)
            self._v_target_rows = np.array([self.v_target.get(v, v_default) for v in ids], dtype=np.float64)
        return self._truth_rows, self._v_target_rows

    def state(self) -> tuple[list[str], np.ndarray, WorldState]:
        """Every vehicle now: ids, physical observations [N, 14] and the world's state, in the rows of
        :meth:`RingTraffic.all_vehicle_observations`."""
        ids, obs = self.core.all_vehicle_observations()
        return ids, obs, self.reader.read(ids, obs)

    def act(self, inputs: np.ndarray) -> np.ndarray:
        """Proto-actions [n, 2] of the driving agents (:meth:`RingTraffic.agent_ids_driving`) for their policy
        inputs ``inputs`` [n, 18]: the policy's for mode ``none``, on the foreseen observation for the others."""
        core = self.core
        index = np.array([core.agent_ids.index(a) for a in core.agent_ids_driving()], dtype=np.int64)
        thinking = self.modes[index] != "none"
        proto = np.empty((len(index), 2))
        if (~thinking).any():
            proto[~thinking] = self.policy.act(inputs[~thinking])
        self.last = None
        if not thinking.any():
            return proto
        thinking = np.flatnonzero(thinking)
        ids, obs, state = self.state()
        egos = core.agent_rows()[thinking]
        ego_index = index[thinking]
        self.last = foresee(state, obs, egos, self._assumed(ids, ego_index), self._by_row(ids)[1], self.policy.act,
                            self.world, self.policy.character_space, self.config.horizon)
        x = policy_input(self.world.scale(self.last.observation), core.characters[ego_index],
                         core.v_target[ego_index], self.world.v_max_mps, self.policy.character_space)
        proto[thinking] = self.policy.act(x)
        return proto

    def _assumed(self, ids: list[str], ego_index: np.ndarray) -> np.ndarray:
        """[E, N, 3]: the character each thinking agent assumes for each vehicle (NaN: none)."""
        inferred = self.online.characters(ids) if self.online is not None else None
        out = np.empty((len(ego_index), len(ids), 3))
        for e, i in enumerate(ego_index):
            mode = self.modes[i]
            if mode == "oracle":
                out[e] = self._by_row(ids)[0]
            elif mode == "inferred":
                assert inferred is not None
                out[e] = inferred
            else:  # fce: everyone like me
                out[e] = self.core.characters[i]
        return out

    def step(self, proto: np.ndarray) -> StepResult:
        """One env step with the proto-actions of :meth:`act`; the online observer records it (with what the
        world's rules did to the agents that drove in it, and the trip each vehicle is on) and re-estimates when
        due."""
        core = self.core
        acting = core.agent_ids_driving()
        result = core.step(proto)
        if self.online is not None:
            held, by_world, ended = core.world_flags(result)
            rules = WorldRules(acting, core.lane_closed(result), held, by_world)
            trips = self._trips.after_step(acting, ended)
            ids, obs = core.all_vehicle_observations()
            self.online.record(ids, obs, *self._where(ids, trips), rules)
            self._see()
            if self.online.due:
                self.online.update()
        return result

    def _where(self, ids: list[str], agent_trips: np.ndarray) -> tuple[list[str], np.ndarray]:
        """The lane id of every vehicle of ``ids`` (a snapshot's rows) and its trip number (an agent's of
        ``agent_trips`` [n_agents], 0 for SUMO's cars)."""
        core = self.core
        lane_ids = core.lane_ids()
        lanes = [lane_ids[code] for code in core.all_vehicle_lanes()[0].tolist()]
        agent = {a: i for i, a in enumerate(core.agent_ids)}
        trips = np.array([agent_trips[agent[v]] if v in agent else 0 for v in ids], dtype=np.int64)
        return lanes, trips

    def inferred_error(self) -> float:
        """Mean |estimate - truth| (C's units) over the agents' latest online estimates; NaN without any."""
        found = {} if self.online is None else self.online.estimates
        errors = [np.abs(c - self.truth[v]) for v, c in found.items() if v in self.truth]
        return float(np.mean(errors)) if errors else float("nan")

    def _see(self) -> None:
        """Tell the online observer whom the inferring agents see in their six neighbour slots now."""
        assert self.online is not None
        core = self.core
        driving = [core.agent_ids.index(a) for a in core.agent_ids_driving()]
        rows = core.agent_rows()[self.modes[driving] == "inferred"]
        ids = core.all_vehicle_observations()[0]
        who = core.all_vehicle_neighbours()[rows]
        self.online.see(ids[r] for r in np.unique(who[who >= 0]))


@dataclass(frozen=True)
class Episode:
    """One episode of :func:`drive_episode`: each agent's summed reward [n_agents] (over all its trips on a
    roundabout), the steps driven, the trips that ended at their exits (0 on a ring), and for ``inferred`` the mean
    |estimate - truth| over the agents' last estimates (NaN: none)."""

    reward: np.ndarray
    steps: int
    inferred_mae: float
    trips: int = 0


def drive_episode(driver: EftDriver, seed: int, characters: np.ndarray, v_target_mps: np.ndarray, steps: int,
                  on_step: Callable[[int], object] | None = None) -> Episode:
    """Drive one episode of ``steps`` with ``driver``'s agents; ``on_step(1)`` after every step. The reward of a
    step goes to the agents that drove in it (on a roundabout, an agent between two trips earns nothing)."""
    core = driver.core
    x = driver.reset(seed, characters, v_target_mps)
    total = np.zeros(len(core.agent_ids))
    done = trips = 0
    while done < steps and core.alive.any():
        acting = [core.agent_ids.index(a) for a in core.agent_ids_driving()]
        result = driver.step(driver.act(x))
        total[acting] += result.reward
        if result.world is not None:
            trips += int(result.world["trip_ended"].sum())
        x = core.next_inputs(result)
        done += 1
        if on_step is not None:
            on_step(1)
    return Episode(total, done, driver.inferred_error(), trips)
