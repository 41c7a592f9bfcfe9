"""Driving a scenario with a policy and recording what every vehicle did, step by step.

`drive` plays one episode: the learning agents act with a deterministic policy (proto-actions from
[n, 18] inputs), SUMO drives the background. The `Recording` keeps every vehicle's physical observation at
every step (NaN once a vehicle is gone) and the agents' commanded proto-actions; the behaviour figure and
the trajectory files are computed from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from character_rl.env.core import EnvConfig, RingTraffic
from character_rl.env.layout import ACTION_DIM, N_NEIGHBOURS, OBS_DIM
from character_rl.rl.policy import ActFn, torch_threads


@dataclass
class Recording:
    """One episode: vehicles in a fixed order, observations [T+1, V, 14] (m, m/s), proto-actions [T, V, 2];
    ``neighbours`` [T+1, V, 6]: who each vehicle's six neighbours were, as positions in ``vehicle_ids``
    (-1: a wall or nobody within the sensing range, and for absent vehicles), None when not known;
    ``merge_blocked`` [T, V, 2]: the agents' :attr:`~character_rl.env.step_result.StepResult.merge_blocked`
    (False for background vehicles), None when not known."""

    vehicle_ids: list[str]
    is_agent: np.ndarray
    characters: np.ndarray  # [V, 3], NaN for background vehicles
    v_target_mps: np.ndarray  # [V]
    obs_phys: np.ndarray
    proto: np.ndarray  # NaN for background vehicles and absent agents
    dt_s: float
    neighbours: np.ndarray | None = None
    merge_blocked: np.ndarray | None = None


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
    core = core or RingTraffic(config)
    try:
        with torch_threads(1):
            core.reset(seed, characters, v_target_mps)
            ids, obs0 = core.all_vehicle_observations()
            order = {vid: i for i, vid in enumerate(ids)}
            n_veh = len(ids)
            obs = np.full((steps + 1, n_veh, OBS_DIM), np.nan)
            proto = np.full((steps, n_veh, ACTION_DIM), np.nan)
            neighbours = np.full((steps + 1, n_veh, N_NEIGHBOURS), -1, dtype=np.int64)
            blocked = np.zeros((steps, n_veh, 2), dtype=bool)
            obs[0], neighbours[0] = obs0, core.all_vehicle_neighbours()
            agent_rows = np.array([order[a] for a in core.agent_ids])
            x = core.policy_inputs(core.observations()[1])
            for t in range(steps):
                if not core.alive.any():
                    break
                alive_rows = agent_rows[core.alive]
                a = np.asarray(act(x), dtype=np.float64).reshape(-1, 2)
                r = core.step(a)
                proto[t, alive_rows] = a
                blocked[t, alive_rows] = r.merge_blocked
                now_ids, now_obs = core.all_vehicle_observations()
                rows = np.array([order[v] for v in now_ids], dtype=np.int64)
                obs[t + 1, rows] = now_obs
                now_neighbours = core.all_vehicle_neighbours()
                neighbours[t + 1, rows] = np.where(now_neighbours >= 0, rows[now_neighbours], -1)
                x = r.inputs[~r.crashed]
                if on_step is not None:
                    on_step(1)
            is_agent = np.zeros(n_veh, dtype=bool)
            is_agent[agent_rows] = True
            chars = np.full((n_veh, 3), np.nan)
            chars[agent_rows] = core.characters
            vt = np.full(n_veh, config.v_target_mps)
            vt[agent_rows] = core.v_target
            return Recording(list(ids), is_agent, chars, vt, obs, proto, config.step_length_s, neighbours, blocked)
    finally:
        if own:
            core.close()
