"""The engine under both env classes: learning agents and SUMO traffic on a ring, one step at a time.

Per step: proto-actions -> (acceleration, lane change) -> safety layer -> SUMO -> new state -> the
six-neighbour observations -> the reward terms. The math is that of the numpy functions in action.py,
observation.py, safety.py and reward.py, computed by the compiled kernels of :mod:`character_rl.env.kernel`
(one call before SUMO's step, two after it). What changes only when an agent leaves or the set of vehicles
changes (the alive agents' ids and rows, vehicle lengths, the c and v* part of the policy inputs) is kept
between steps. The PettingZoo and Gymnasium classes only translate to and from their dict / single-agent APIs
(``parallel_env`` builds the info dicts). ``benchmarks/env_step.py`` measures a step against raw libsumo.
"""

from __future__ import annotations

import numpy as np

from character_rl.env import kernel
from character_rl.env.backend import in_process_backend, release_libsumo
from character_rl.env.config import EnvConfig
from character_rl.env.layout import (
    ACTION_DIM,
    I_K,
    I_V,
    OBS_DIM,
    ROUTE_COLUMNS,
    policy_input,
)
from character_rl.env.observation import scale_observation
from character_rl.env.route import RING_ROUTE_INPUTS
from character_rl.env.step_result import StepResult
from character_rl.scenario import load
from character_rl.scenario.population import (
    AGENT_VTYPE,
    RUNTIME_VTYPE_BASES,
    place_on_ring,
)
from character_rl.scenario.ring import RingScenario, route_id
from character_rl.sim.session import LaneTable, SumoSession, VehicleStates

BACKSTOP_TOLERANCE_MPS2 = 0.05  # a realised acceleration further than this from the applied one (m/s^2) = backstop
Command = tuple[np.ndarray, np.ndarray, np.ndarray, int, int]  # kernel.command's (real, lanes, flags, n_bad, n_clipped)
_NOISY_COLUMNS = [i for i in range(OBS_DIM) if i != I_K]  # what sensor noise touches: all but the lane index


class RingTraffic:
    """Learning agents (``agent_0..``) and SUMO background vehicles on a ring scenario, via one SumoSession.

    ``characters`` [n_agents, 3] and ``v_target`` [n_agents] (m/s) are set by :meth:`reset` and fixed for the
    episode; ``alive`` [n_agents] says who is still driving.

    With ``config.observation_noise_std`` > 0 the agents perceive with sensor noise: Gaussian noise of that std
    on the 13 continuous scaled observation values of their policy inputs (and so of the envs' observations),
    clipped to [-1, 1], drawn afresh every step from the reset's seed; the lane index stays exact, and the
    reward, the safety layer and ``info`` use the true states.
    """

    def __init__(self, config: EnvConfig, *, gui: bool = False) -> None:
        self.config = config
        self.scenario = load(config.scenario)
        self.scenario.check(config)
        self.n_lanes, default_range_m = self._world_shape()
        sensing = config.sensing_range_m
        self.sensing_range_m = float(default_range_m if sensing is None else sensing)
        self.population = config.population()
        self.agent_ids = [f"agent_{i}" for i in range(config.n_agents)]
        self.sim = SumoSession(self.scenario.net, self.scenario.route_files, seed=config.seed,
                               step_length_s=config.step_length_s, gui=gui,
                               backend=in_process_backend(config.backend, gui, claimant=self))
        self.characters = np.zeros((config.n_agents, 3))
        self._perception_rng = np.random.default_rng(config.seed)  # re-seeded by every reset
        self.v_target = np.full(config.n_agents, config.v_target_mps)
        self.alive = np.ones(config.n_agents, dtype=bool)
        self.step_count = 0
        self._constants = kernel.pack_constants(
            config.reward, config.safety, dt_s=config.step_length_s, v_max_mps=config.v_max_mps,
            lane_change_W=config.lane_change_W, n_lanes=self.n_lanes, sensing_range_m=self.sensing_range_m,
            backstop_tolerance_mps2=BACKSTOP_TOLERANCE_MPS2)
        self._obs_phys_all = np.zeros((0, OBS_DIM))
        self._state: VehicleStates | None = None  # the last read of SUMO
        self._merge_blocked: np.ndarray | None = None  # of the step being made (StepResult.merge_blocked)
        self._vehicle_ids: list[str] = []
        self._index: dict[str, int] = {}
        self._lengths = np.zeros(0)
        self._code_offset_m, self._code_lane = np.zeros(0), np.zeros(0, dtype=np.int64)  # per lane code
        # Known between steps, refreshed only when an agent leaves or the vehicle snapshot changes:
        self._alive_idx = np.arange(config.n_agents)  # indices into agent_ids of the alive agents
        self._alive_ids = list(self.agent_ids)
        self._agent_rows = np.zeros(0, dtype=np.int64)  # their rows in the vehicle snapshot
        self._inputs = np.zeros((config.n_agents, config.policy_input_dim), dtype=np.float32)  # c, v* (and route)
        self._alive_characters = self.characters
        self._alive_v_target = self.v_target
        self._alive_inputs = self._inputs
        self._nobody = np.zeros(config.n_agents, dtype=bool)

    def _world_shape(self) -> tuple[int, float]:
        """The world's lane count (which scales ``k``) and default sensing range (m); the ring's geometry."""
        if not isinstance(self.scenario, RingScenario):
            raise ValueError(f"scenario: {self.scenario.path} is a roundabout, which the envs (RoundaboutParallelEnv, "
                             "RoundaboutEnv) and the trainer's collectors drive; this command drives rings only")
        self.geometry = self.scenario.geometry
        return self.geometry.n_lanes, self.geometry.length_m

    # ---- episode ----------------------------------------------------------------------------------------
    def reset(self, seed: int, characters: np.ndarray, v_target: np.ndarray) -> None:
        """Start an episode: SUMO reloaded with ``seed``, everyone placed at random, no overlaps.

        ``characters`` [n_agents, 3], ``v_target`` [n_agents] (m/s, > 0).
        """
        self._begin_episode(seed, characters, v_target)
        rng = np.random.default_rng(seed)
        placement = place_on_ring(self.population, self.geometry.length_m, self.n_lanes, rng)
        for vid, type_id, lane, pos in zip(placement.vehicle_ids, placement.type_ids, placement.lane,
                                           placement.position_m, strict=True):
            edge, lane_pos = self.geometry.locate(float(pos))
            self.sim.add_vehicle(vid, route_id(edge), type_id, int(lane), lane_pos, self.config.initial_speed_mps)
            if type_id == AGENT_VTYPE.id:
                self.sim.control(vid, backstop=self.config.sumo_checks_on)
        self._finish_reset(seed)

    def _begin_episode(self, seed: int, characters: np.ndarray, v_target: np.ndarray) -> None:
        """Check the episode's characters and v*, (re)start SUMO with ``seed`` and define the vTypes."""
        n = len(self.agent_ids)
        characters = np.array(characters, dtype=np.float64)
        v_target = np.array(v_target, dtype=np.float64)
        if characters.shape != (n, 3):
            raise ValueError(f"characters: expected shape ({n}, 3), got {characters.shape}")
        if v_target.shape != (n,) or not (v_target > 0).all():
            raise ValueError(f"v_target: expected {n} speeds > 0 m/s, got {v_target.tolist()}")
        if self.sim.api is None:
            self.sim.seed = seed
            self.sim.start()
        else:
            self.sim.reload(seed)
        self.characters, self.v_target = characters, v_target
        self._prepare_agent_vtype()
        for vtype in self.population.vtypes():
            self.sim.define_vtype(vtype, RUNTIME_VTYPE_BASES[vtype.car_follow_model])

    def _prepare_agent_vtype(self) -> None:  # SUMO's backstop follows the safety layer's own rule
        """Give the scenario's agent vType the safety layer's parameters."""
        self.sim.tune_vtype(self.population.agent_vtype)

    def _finish_reset(self, seed: int) -> None:
        """After placement: SUMO's first step, the first observations, every agent on the road."""
        self.sim.step()
        self.alive[:] = True
        self.step_count = 0
        self._inputs = policy_input(np.zeros((len(self.agent_ids), OBS_DIM)), self.characters, self.v_target,
                                    self.config.v_max_mps, self.config.character_space,
                                    RING_ROUTE_INPUTS if self.config.route_inputs else None)
        self._perception_rng = np.random.default_rng([seed, 31])
        self._vehicle_ids, self._index = [], {}  # a new episode's snapshot: nothing carried over
        self._observe()
        missing = [a for a in self.agent_ids if a not in self._index]
        if missing:
            raise RuntimeError(f"SUMO did not insert {missing}")
        self._refresh_agents()

    def _read_vehicles(self) -> tuple[VehicleStates, bool]:
        """Every vehicle's state from SUMO, and whether the set of vehicles changed (then ids and lengths follow)."""
        state = self.sim.vehicles()
        self._state = state
        changed = state.ids != self._vehicle_ids
        if changed:
            self._vehicle_ids, self._index = state.ids, state.index
            self._lengths = self.sim.vehicle_lengths(state.ids)
        return state, changed

    def _observe(self) -> bool:
        """Read every vehicle and compute all observations; True when the set of vehicles changed."""
        state, changed = self._read_vehicles()
        if len(state.lanes.edge) != len(self._code_lane):  # lanes seen for the first time
            self._learn_lanes(state.lanes)
        self._obs_phys_all, self._neighbours_all = kernel.lane_observations(
            state.lane_code, state.lane_position_m, state.speed_mps, self._lengths, self._code_offset_m,
            self._code_lane, self.geometry.length_m, self.n_lanes, self.sensing_range_m)
        return changed

    def _learn_lanes(self, lanes: LaneTable) -> None:
        """Ring offset (m) and lane index of every lane code (code 0, no lane, has no position: NaN)."""
        off_ring = sorted(set(lanes.edge[1:]) - set(self.geometry.edge_offset_m))
        if off_ring:
            raise RuntimeError(f"vehicles on edge(s) {off_ring}, which are not part of the ring of "
                               f"{self.scenario.path}")
        self._code_offset_m = np.array([np.nan] + [self.geometry.edge_offset_m[e] for e in lanes.edge[1:]])
        self._code_lane = np.array(lanes.index, dtype=np.int64)

    def _refresh_agents(self) -> None:
        """Recompute what depends on who is alive and on the snapshot's row order."""
        self._alive_idx = self._driving().nonzero()[0]
        self._alive_ids = [self.agent_ids[i] for i in self._alive_idx]
        self._agent_rows = np.array([self._index[a] for a in self._alive_ids], dtype=np.int64)
        self._alive_characters = self.characters[self._alive_idx]
        self._alive_v_target = self.v_target[self._alive_idx]
        self._alive_inputs = self._inputs[self._alive_idx]
        if self.config.route_inputs:
            self._alive_inputs[:, ROUTE_COLUMNS] = self._route_inputs(self._agent_rows)
        self._nobody = np.zeros(len(self._alive_idx), dtype=bool)  # collided, in a step without collisions

    def _driving(self) -> np.ndarray:
        """Which agents drive in the next step (bool [n_agents]): on the ring, the alive ones."""
        return self.alive

    def agent_rows(self) -> np.ndarray:
        """Rows of the alive agents in the current vehicle snapshot."""
        return self._agent_rows.copy()

    def observations(self) -> tuple[np.ndarray, np.ndarray]:
        """(physical [n, 14], scaled [n, 14]) observations of the alive agents."""
        phys = self._obs_phys_all[self._agent_rows]
        return phys, self.scale(phys)

    def scale(self, obs_phys: np.ndarray) -> np.ndarray:
        return scale_observation(obs_phys, self.config.v_max_mps, self.sensing_range_m, self.n_lanes)

    def policy_inputs(self, obs_scaled: np.ndarray) -> np.ndarray:
        """The policy inputs [n, 18] (float32; [n, 20] with route inputs) of the alive agents for their scaled
        observations [n, 14]; c and v* are the reset's. (After a step, :attr:`StepResult.inputs` holds them.)"""
        x = self._alive_inputs.copy()
        x[:, :OBS_DIM] = obs_scaled
        if self.config.route_inputs:
            x[:, ROUTE_COLUMNS] = self._route_inputs(self._agent_rows)
        self._perceive(x)
        return x

    def _route_inputs(self, rows: np.ndarray) -> np.ndarray:
        """The scaled route inputs [n, 2] of the vehicles at snapshot ``rows`` (env/route.py): on the ring, with no
        exits, +1 and +1."""
        return np.broadcast_to(RING_ROUTE_INPUTS, (len(rows), len(RING_ROUTE_INPUTS)))

    def _perceive(self, inputs: np.ndarray) -> None:
        """Add the configured sensor noise to the 13 continuous observation columns of ``inputs`` [n, 18], in
        place, clipped to [-1, 1] (the lane index and the route inputs stay exact, as in the recorder's noise
        model)."""
        std = self.config.observation_noise_std
        if std > 0:
            obs = inputs[:, _NOISY_COLUMNS]
            noisy = obs + self._perception_rng.normal(0.0, std, size=obs.shape)
            inputs[:, _NOISY_COLUMNS] = np.clip(noisy, -1.0, 1.0)

    def all_vehicle_observations(self) -> tuple[list[str], np.ndarray]:
        """Every vehicle's id and physical observation (agents and background), for recording."""
        return list(self._vehicle_ids), self._obs_phys_all.copy()

    def all_vehicle_neighbours(self) -> np.ndarray:
        """Who every vehicle's six neighbours are [n, 6]: rows of :meth:`all_vehicle_observations`, -1 for
        a wall or nobody within the sensing range."""
        return self._neighbours_all.copy()

    def all_vehicle_lanes(self) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's lane, a code into :meth:`lane_ids`, and lane position (m, front bumper), in the rows
        of :meth:`all_vehicle_observations`."""
        assert self._state is not None  # read by the reset
        return self._state.lane_code.copy(), self._state.lane_position_m.copy()

    def all_vehicle_walls(self) -> np.ndarray:
        """[N, 2] bool, rows of :meth:`all_vehicle_observations`: no lane on the vehicle's right / left (the road's
        edge, which its observation shows as a wall); on the ring the outermost lanes."""
        k = self._obs_phys_all[:, I_K]
        return np.stack([k <= 0, k >= self.n_lanes - 1], axis=1)

    def lane_ids(self) -> list[str]:
        """SUMO's lane id of every lane code seen in this session (code 0: no lane, "")."""
        assert self._state is not None
        return list(self._state.lanes)

    def lane_change_between(self, before: str, after: str) -> int:
        """The lane change (-1, 0, +1) that took a car from lane id ``before`` to ``after`` in one step: on the
        ring, the difference of the lane indices (the same all around)."""
        change = int(after.rpartition("_")[2]) - int(before.rpartition("_")[2])
        return max(-1, min(1, change))

    def lane_closed(self, result: StepResult) -> np.ndarray:
        """[n, 2] bool for the agents of ``result``: a change to the right / left at that step would have been
        refused by a rule besides the safety layer's gap check: the merge rule, or SUMO, which did not carry out
        the change the layer approved (its backstop, ``backstop_lane``)."""
        closed = result.merge_blocked.copy()
        by_sumo = np.flatnonzero(result.backstop_lane)
        closed[by_sumo, (result.lane_approved[by_sumo] > 0).astype(np.int64)] = True
        return closed

    def world_flags(self, result: StepResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Three [n] bool arrays for the agents of ``result``: SUMO realised less acceleration than the safety
        layer's command (held), SUMO changed the agent's lane for its route, the agent's trip ended; none
        happens on the ring."""
        n = len(result.lane_executed)
        return np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)

    def agent_trips(self) -> np.ndarray:
        """[n_agents] the number of each agent's current trip (0 on the ring: no trips)."""
        return np.zeros(len(self.agent_ids), dtype=np.int64)

    # ---- one step ---------------------------------------------------------------------------------------
    def step(self, proto: np.ndarray) -> StepResult:
        """Apply proto-actions [n_alive, 2] of the alive agents for one step of ``step_length_s``."""
        proto = self._check_shape(proto)
        obs_now = self._obs_phys_all[self._agent_rows]
        command_real, command_lanes, command_flags, n_bad, n_clipped = self._command(obs_now, proto)
        if n_bad:
            finite = np.isfinite(proto).all(axis=1).tolist()
            bad = [a for a, ok in zip(self._alive_ids, finite, strict=True) if not ok]
            raise ValueError(f"action: NaN or inf in the action of {bad}")
        lane_change = command_lanes[1]
        self.sim.drive(self._alive_ids, command_real[1], command_lanes[2])
        collided = self.sim.step()
        crashed_now = self._collided(collided) if collided else self._nobody
        self.step_count += 1
        changed = self._observe()
        rows = self._rows_after() if changed else self._agent_rows
        inputs = self._alive_inputs.copy()
        outcome_real, lane_executed, outcome_flags, n_crashed = kernel.outcome(
            self._obs_phys_all, rows, self._lane_reference(obs_now, rows), command_real[2], lane_change,
            command_flags[1], crashed_now, self._alive_characters, self._alive_v_target, self._constants, inputs)
        if self.config.route_inputs:
            on_road = rows >= 0
            inputs[on_road, ROUTE_COLUMNS] = self._route_inputs(rows[on_road])
        self._perceive(inputs)
        result = StepResult(inputs, n_crashed, n_clipped, command_real, command_lanes, command_flags, outcome_real,
                            lane_executed, outcome_flags, merge_blocked=self._merge_blocked)
        self._after_step(result, changed)
        return result

    def _command(self, obs_now: np.ndarray, proto: np.ndarray) -> Command:
        """Proto-actions -> the safety layer's commands (:func:`~character_rl.env.kernel.command`), merges
        resolved (:meth:`_resolve_merges`)."""
        return self._resolve_merges(obs_now, proto, kernel.command(obs_now, proto, self._constants))[0]

    def _command_refusing(self, obs_now: np.ndarray, proto: np.ndarray, refuse: np.ndarray,
                          asked: np.ndarray) -> Command:
        """The kernel's commands with the lane requests ``asked`` of the ``refuse`` rows played as "keep" and
        reported as requested and refused (so they earn r_fail)."""
        played = proto.copy()
        played[refuse, 1] = 0.0
        real, lanes, flags, n_bad, _ = kernel.command(obs_now, played, self._constants)
        lanes[0][refuse] = asked[refuse]
        flags[1][refuse] = True
        flags[2] = (np.abs(proto) > 1.0).any(axis=1)
        return real, lanes, flags, n_bad, int(flags[2].sum())

    def _resolve_merges(self, obs_now: np.ndarray, proto: np.ndarray, command: Command,
                        refused_before: np.ndarray | None = None) -> tuple[Command, np.ndarray | None]:
        """Refuse the approved lane changes that would merge too close behind another agent's change into the
        same lane (:func:`~character_rl.env.merges.resolve_merges`, compiled) and keep what an observer needs to
        model it (:attr:`StepResult.merge_blocked`). ``refused_before``: rows whose requests ``command`` already played
        as "keep" (:meth:`_command_refusing`), which a replay must refuse again. Returns the commands and the
        rows refused by the rule (None: no approved change to judge)."""
        self._merge_blocked = None
        lanes = command[1]
        if command[3] or not lanes[1].any():
            return command, None
        rows = self._agent_rows
        position, sides, period = self._merge_frame(rows)
        late, self._merge_blocked = kernel.merges(position, obs_now[:, I_V], self._lengths[rows], sides, lanes[1],
                                                  self._constants, period)
        if late.any():
            refuse = late if refused_before is None else late | refused_before
            command = self._command_refusing(obs_now, proto, refuse, lanes[0])
        return command, late

    def _merge_frame(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, float | None]:
        """(position along the lane m [n], keys of the right and left lanes [n, 2] (-1: none), the period of
        the positions m or None) of the vehicles at ``rows``, for the merge rule: on the ring, ring positions
        and lane indices."""
        state = self._state
        assert state is not None  # read by the reset
        position, sides = kernel.ring_merge_frame(state.lane_code, state.lane_position_m, self._code_offset_m,
                                                  self._code_lane, rows, self.geometry.length_m, self.n_lanes)
        return position, sides, self.geometry.length_m

    def _lane_reference(self, obs_now: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """The observations before the step whose lane index ``k``, subtracted from the new one, is the agent's
        executed lane change (on the ring: ``obs_now`` itself, every lane having the same index all around)."""
        return obs_now

    def _after_step(self, result: StepResult, changed: bool) -> None:
        """Take the crashed agents out (on a world with trips: end and start trips)."""
        if changed or result.n_crashed:
            self.alive[self._alive_idx[result.crashed]] = False
            self._refresh_agents()

    def next_inputs(self, result: StepResult) -> np.ndarray:
        """The policy inputs [n, 18] of the agents of :meth:`agent_ids_driving` after ``result`` (the uncrashed)."""
        return result.inputs[~result.crashed]

    def agent_ids_driving(self) -> list[str]:
        """The agents whose proto-actions the next :meth:`step` takes, in its rows' order."""
        return list(self._alive_ids)

    def _check_shape(self, proto: np.ndarray) -> np.ndarray:
        """The proto-actions [n_alive, 2] as a float64 array, checked for shape (the kernel finds NaN / inf)."""
        proto = np.ascontiguousarray(proto, dtype=np.float64)
        if proto.shape != (len(self._alive_ids), ACTION_DIM):
            raise ValueError(f"action: expected shape ({len(self._alive_ids)}, {ACTION_DIM}) for the alive agents, "
                             f"got {proto.shape}")
        return proto

    def _collided(self, collided: list[str]) -> np.ndarray:
        """Which alive agents are among the ``collided`` vehicles (bool [n_alive]); they are taken off the road."""
        hit = set(collided)
        crashed = np.array([a in hit for a in self._alive_ids], dtype=bool)
        for i in np.flatnonzero(crashed):
            self.sim.remove_vehicle(self._alive_ids[i])
        return crashed

    def _rows_after(self) -> np.ndarray:
        """Rows in the new vehicle snapshot of the agents alive before the step; -1 for one that left."""
        return np.array([self._index.get(a, -1) for a in self._alive_ids], dtype=np.int64)

    @property
    def truncated(self) -> bool:
        return self.step_count >= self.config.episode_steps

    def close(self) -> None:
        self.sim.close()
        release_libsumo(self)
