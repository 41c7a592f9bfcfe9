"""`RoundaboutParallelEnv`: every learning agent at once, as a PettingZoo ParallelEnv.

Observation per agent: Box(18) = [six-neighbour observation (14, scaled to [-1, 1]), c scaled to [-1, 1],
v*/v_max]; Box(20) with ``route_inputs``, the two route inputs last (env/route.py). Action per agent: Box(2) in
[-1, 1] = (acceleration proto-action, lane proto-action).
Characters and target velocities come from ``reset(options={"characters": {...}, "target_velocity": {...}})``
or are drawn from C with the reset seed.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Mapping, MutableMapping
from dataclasses import replace
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from character_rl.env.config import EnvConfig
from character_rl.env.layout import ACTION_DIM, OBS_NAMES, REWARD_TERM_NAMES
from character_rl.env.network import world_info
from character_rl.env.remote import RemoteTraffic, make_core
from character_rl.env.step_result import StepResult

AgentID = str


def obs_info(obs_phys_row: np.ndarray) -> dict[str, float]:
    """The 14 physical observation values of one agent keyed by the SPEC's names (m, m/s; k as lane index)."""
    return dict(zip(OBS_NAMES, obs_phys_row.tolist(), strict=True))


def step_info(result: StepResult, i: int) -> dict[str, Any]:
    """The ``info`` dict of agent row ``i`` after a step."""
    info: dict[str, Any] = {
        "obs_physical": obs_info(result.obs_phys[i]),
        "accel_commanded": float(result.accel_commanded[i]),
        "accel_applied": float(result.accel_applied[i]),
        "accel_realised": float(result.accel_realised[i]),
        "lane_change": {
            "requested": int(result.lane_requested[i]),
            "executed": int(result.lane_executed[i]),
            "refused": bool(result.lane_refused[i]),
        },
        "safety_interventions": {
            "accel_capped": bool(result.accel_capped[i]),
            "lane_refused": bool(result.lane_refused[i]),  # an unsafe gap, or no lane that way
            "backstop_accel": bool(result.backstop_accel[i]),
            "backstop_lane": bool(result.backstop_lane[i]),
        },
        "reward_terms": dict(zip(REWARD_TERM_NAMES, result.terms[i].tolist(), strict=True)),
        "crashed": bool(result.crashed[i]),
    }
    if result.world is not None:
        info.update(world_info(result.world, i))
    if result.clipped[i]:
        info["warning"] = "action outside [-1, 1] was clipped"
    return info


class StepInfo(MutableMapping[str, Any]):
    """One agent's ``info`` after a step (the dict of :func:`step_info`), built on first use.

    Building 21 nested info dicts costs more than a SUMO step, and most training loops never read them, so
    each agent gets this stand-in: it reads, writes, iterates and compares as that dict; ``dict(info)`` is
    a plain dict, and pickling or copying it gives one.
    """

    __slots__ = ("_data", "_result", "_row")

    def __init__(self, result: StepResult, row: int) -> None:
        self._result = result
        self._row = row
        self._data: dict[str, Any] | None = None

    def _dict(self) -> dict[str, Any]:
        if self._data is None:
            self._data = step_info(self._result, self._row)
        return self._data

    def __getitem__(self, key: str) -> Any:
        return self._dict()[key]

    def __setitem__(self, key: str, value: Any) -> None:
        self._dict()[key] = value

    def __delitem__(self, key: str) -> None:
        del self._dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._dict())

    def __len__(self) -> int:
        return len(self._dict())

    def __repr__(self) -> str:
        return repr(self._dict())

    def __reduce__(self) -> tuple[type, tuple[dict[str, Any]]]:
        return dict, (self._dict(),)


def step_infos(result: StepResult, agents: list[str]) -> dict[str, StepInfo]:
    """Every agent's ``info`` after a step (``agents`` in the rows' order); warns when an action was clipped."""
    if result.n_clipped:
        warnings.warn("action outside [-1, 1] was clipped to the action space", stacklevel=3)
    return {agent: StepInfo(result, i) for i, agent in enumerate(agents)}


def _parse_per_agent(options: Mapping[str, Any], key: str, agents: list[str], width: int) -> dict[str, np.ndarray]:
    """``options[key]`` as {agent: array of ``width``}, with clear errors for unknown agents and bad shapes."""
    given = options.get(key) or {}
    if not isinstance(given, Mapping):
        raise ValueError(f"options[{key!r}]: expected a dict {{agent_id: value}}, got {type(given).__name__}")
    out = {}
    for agent, value in given.items():
        if agent not in agents:
            raise ValueError(f"options[{key!r}]: unknown agent id {agent!r}; agents are {agents[0]}..{agents[-1]}")
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
        if arr.shape != (width,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"options[{key!r}][{agent!r}]: expected {width} finite number(s), got {value!r}")
        out[agent] = arr
    return out


class RoundaboutParallelEnv(ParallelEnv[AgentID, np.ndarray, np.ndarray]):
    """All learning agents on the ring (PettingZoo parallel API); SUMO background vehicles drive alongside."""

    metadata = {"name": "character_rl_roundabout_v0", "render_modes": ["human"], "is_parallelizable": True}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **overrides: Any) -> None:
        if render_mode not in (None, "human"):
            raise ValueError(f"render_mode: one of None, 'human'; got {render_mode!r}")
        self.config = replace(config or EnvConfig(), **overrides)
        self.render_mode = render_mode
        self.core = make_core(self.config, gui=render_mode == "human")  # this process's, or a child's (remote.py)
        self.possible_agents = list(self.core.agent_ids)
        self.agents: list[str] = []
        self._agent_set: frozenset[str] = frozenset()  # of agents, to check an action dict's keys quickly
        self._obs_space = spaces.Box(-1.0, 1.0, shape=(self.config.policy_input_dim,), dtype=np.float32)
        self._act_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self._np_random = np.random.default_rng(self.config.seed)
        self._next_seed: int | None = None
        self._last_obs: dict[str, np.ndarray] = {}

    @property
    def backend(self) -> str:
        """Where this env's SUMO runs: ``config.backend`` resolved ("libsumo", "traci" or "subprocess")."""
        return "subprocess" if isinstance(self.core, RemoteTraffic) else self.core.sim.backend.value

    def observation_space(self, agent: AgentID) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: AgentID) -> spaces.Box:
        return self._act_space

    # ---- reset ------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """Place everyone at random; characters from ``options`` or drawn from C with the seed."""
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
        episode_seed = int(self._np_random.integers(2**31 - 1))
        options = options or {}
        unknown = set(options) - {"characters", "target_velocity"}
        if unknown:
            warnings.warn(f"reset options: ignoring unknown key(s) {sorted(unknown)}; known: characters, "
                          "target_velocity", stacklevel=2)
        space = self.config.character_space
        chars = space.sample(self._np_random, len(self.possible_agents))
        for agent, c in _parse_per_agent(options, "characters", self.possible_agents, 3).items():
            if not space.contains(c):
                raise ValueError(f"options['characters'][{agent!r}]: {c.tolist()} is outside "
                                 f"{space.describe()}")
            chars[self.possible_agents.index(agent)] = c
        v_target = np.full(len(self.possible_agents), self.config.v_target_mps)
        for agent, v in _parse_per_agent(options, "target_velocity", self.possible_agents, 1).items():
            if not 0 < v[0] <= self.config.v_max_mps:
                raise ValueError(f"options['target_velocity'][{agent!r}]: must be in (0, {self.config.v_max_mps}], "
                                 f"got {v[0]}")
            v_target[self.possible_agents.index(agent)] = v[0]
        self.core.reset(episode_seed, chars, v_target)
        self._set_agents(list(self.possible_agents))
        phys, scaled = self.core.observations()
        x = self.core.policy_inputs(scaled)
        obs = {a: x[i] for i, a in enumerate(self.agents)}
        self._last_obs = obs
        infos = {a: {"obs_physical": obs_info(phys[i]), "character": chars[i].tolist(),
                     "target_velocity": float(v_target[i])} for i, a in enumerate(self.agents)}
        return obs, infos

    # ---- step -------------------------------------------------------------------------------------------
    def step(self, actions: dict[AgentID, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        """One 0.1 s step of every alive agent; crashed agents terminate, all truncate after T steps."""
        if not self.agents:
            raise RuntimeError("step() called with no alive agents: call reset() first")
        before = self.agents
        driving = self.core.agent_ids_driving()
        result = self.core.step(self._proto_actions(actions, driving))
        truncated = self.core.truncated
        obs = dict(zip(driving, result.inputs, strict=True))
        rew = dict(zip(driving, result.reward.tolist(), strict=True))
        term = dict(zip(driving, result.crashed.tolist(), strict=True))
        trunc = dict.fromkeys(before, truncated)
        infos: dict[str, Any] = step_infos(result, driving)
        if len(driving) != len(before) or result.world is not None:
            self._between_trips(before, driving, result, obs, rew, term, infos)
        if truncated:
            self._set_agents([])
        elif result.n_crashed:
            self._set_agents([a for a in before if not term[a]])
        return obs, rew, term, trunc, infos

    def _between_trips(self, before: list[str], driving: list[str], result: StepResult, obs: dict, rew: dict,
                       term: dict, infos: dict) -> None:
        """On a roundabout: an agent between two trips (off the road, its action ignored) keeps its last
        observation, earns 0 and its info says ``trip.acted`` False; one whose new trip reached the road in this
        step gets that trip's first observation."""
        nxt = self.core.agent_ids_driving()
        obs.update(zip(nxt, self.core.next_inputs(result), strict=True))
        for a in before:
            if a not in rew:
                obs.setdefault(a, self._last_obs[a])
                rew[a], term[a] = 0.0, False
                infos[a] = {"trip": {"acted": False, "on_road": a in nxt}}
        self._last_obs = obs

    def _set_agents(self, agents: list[AgentID]) -> None:
        self.agents, self._agent_set = agents, frozenset(agents)

    def _proto_actions(self, actions: dict[AgentID, np.ndarray], driving: list[AgentID]) -> np.ndarray:
        """The driving agents' actions as one [n, 2] array (of ``driving``, the alive agents on the road), with a
        clear error naming any bad agent."""
        if actions.keys() != self._agent_set:
            extra = set(actions) - set(self.agents)
            if extra:
                raise ValueError(f"actions: unknown or finished agent id(s) {sorted(extra)}")
            raise ValueError(f"actions: no action for agent(s) {[a for a in self.agents if a not in actions]}")
        try:
            proto = np.array(list(map(actions.__getitem__, driving)), dtype=np.float64) if driving else \
                np.zeros((0, ACTION_DIM))  # a roundabout's agents all between trips
        except ValueError:  # ragged shapes: found and named below
            proto = np.empty(0)
        if proto.shape != (len(driving), ACTION_DIM):
            for a in self.agents:
                act = np.asarray(actions[a], dtype=np.float64)
                if act.shape != (ACTION_DIM,):
                    raise ValueError(f"actions[{a!r}]: expected shape ({ACTION_DIM},), got {act.shape}")
        return proto  # RingTraffic.step rejects NaN and inf, naming the agents

    def render(self) -> None:
        """sumo-gui shows the simulation live when ``render_mode='human'``; nothing to do per call."""

    def close(self) -> None:
        self.core.close()
