"""`RoundaboutEnv`: one ego agent as a Gymnasium Env; the other vehicles follow a given policy or SUMO.

Registered as ``character_rl/Roundabout-v0``. Observation Box(18) and action Box(2) as in
:mod:`character_rl.env.parallel_env`. ``other_policy`` maps a [n, 18] array of the other learning agents'
inputs to [n, 2] proto-actions; without it the other vehicles are SUMO-driven background traffic (on a
roundabout: its SUMO flows alone). On a roundabout an episode is one trip of the ego: it ends truncated when the
ego's trip ends at its exit (a time limit of the ego's task, not a crash), or after ``episode_steps``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np

from character_rl.env.config import EnvConfig
from character_rl.env.layout import ACTION_DIM
from character_rl.env.parallel_env import RoundaboutParallelEnv
from character_rl.scenario import kind_of
from character_rl.scenario.population import BACKGROUND_VTYPE, BackgroundGroup

OtherPolicy = Callable[[np.ndarray], np.ndarray]
EGO = "agent_0"


class RoundaboutEnv(gym.Env[np.ndarray, np.ndarray]):
    """The ego ``agent_0`` on the ring; reset options ``character`` ([c1, c2, c3]) and ``target_velocity``."""

    metadata = {"render_modes": ["human"]}

    def __init__(self, config: EnvConfig | None = None, other_policy: OtherPolicy | None = None,
                 render_mode: str | None = None, **overrides: Any) -> None:
        config = replace(config or EnvConfig(), **overrides)
        roundabout = kind_of(config.scenario) == "roundabout"
        if other_policy is None and config.n_agents > 1 and roundabout:
            config = replace(config, n_agents=1)  # the roundabout's flows are its SUMO-driven traffic
        elif other_policy is None and config.n_agents > 1:
            sumo_driven = BackgroundGroup(count=config.n_agents - 1, vtype=BACKGROUND_VTYPE)
            config = replace(config, n_agents=1, background=(sumo_driven, *config.background))
        self.other_policy = other_policy
        self.parallel = RoundaboutParallelEnv(config, render_mode=render_mode)
        self.render_mode = render_mode
        self.observation_space = self.parallel.observation_space(EGO)
        self.action_space = self.parallel.action_space(EGO)
        self._obs: dict[str, np.ndarray] = {}
        self._trip_over = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"character", "target_velocity"}
        if unknown:
            warnings.warn(f"reset options: ignoring unknown key(s) {sorted(unknown)}; known: character, "
                          "target_velocity", stacklevel=2)
        parallel_options = {}
        if "character" in options:
            parallel_options["characters"] = {EGO: options["character"]}
        if "target_velocity" in options:
            parallel_options["target_velocity"] = {EGO: options["target_velocity"]}
        self._obs, infos = self.parallel.reset(seed=seed, options=parallel_options)
        self._trip_over = False
        return self._obs[EGO], infos[EGO]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action: expected shape ({ACTION_DIM},), got {action.shape}")
        if EGO not in self.parallel.agents or self._trip_over:
            raise RuntimeError("step() after the episode ended: call reset()")
        actions = {EGO: action}
        others = [a for a in self.parallel.agents if a != EGO]
        if others and self.other_policy is not None:
            x = np.stack([self._obs[a] for a in others])
            chosen = np.asarray(self.other_policy(x), dtype=np.float64).reshape(len(others), ACTION_DIM)
            actions.update(zip(others, chosen, strict=True))
        obs, rew, term, trunc, infos = self.parallel.step(actions)
        self._obs = {a: obs[a] for a in self.parallel.agents}
        info = dict(infos[EGO])
        self._trip_over = bool(info.get("trip", {}).get("ended", False))
        return obs[EGO], rew[EGO], term[EGO], trunc[EGO] or self._trip_over, info

    def render(self) -> None:
        self.parallel.render()

    def close(self) -> None:
        self.parallel.close()
