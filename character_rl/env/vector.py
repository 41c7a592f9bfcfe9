"""`make_vec`: n single-agent envs as one Gymnasium vector env, for trainers outside this package.

Each :class:`~character_rl.env.gym_env.RoundaboutEnv` runs its engine (SUMO and the env's kernels) in a child
process of its own (``backend="subprocess"``), so any number live in one Python process and this process's libsumo
stays free (for an in-process evaluation env, say). Env ``i`` gets ``config.seed + i``, so that unseeded resets
play different episodes; ``reset(seed=s)`` seeds env ``i`` with ``s + i``, as Gymnasium does. See
docs/vector_envs.md (an SB3 example).
"""

from __future__ import annotations

import functools
from dataclasses import replace
from typing import Any

from gymnasium.vector import AutoresetMode, SyncVectorEnv

from character_rl.env.config import EnvConfig
from character_rl.env.gym_env import OtherPolicy, RoundaboutEnv


def make_vec(n: int, config: EnvConfig | None = None, *, other_policy: OtherPolicy | None = None,
             backend: str = "subprocess", autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
             **overrides: Any) -> SyncVectorEnv:
    """``n`` (>= 1) :class:`RoundaboutEnv` of ``config`` (its fields overridden by ``overrides``, e.g.
    ``episode_steps=500``) stepped in turn by a :class:`gymnasium.vector.SyncVectorEnv`; ``other_policy`` drives
    every env's other learning agents, as in :class:`RoundaboutEnv`. ``backend`` is each env's
    (:data:`~character_rl.env.backend.BACKENDS`; "auto" runs the first env's engine in this process when libsumo
    is free here). ``autoreset_mode``: Gymnasium's (its default, ``NEXT_STEP``: the step after an episode's end
    resets that env; ``SAME_STEP``: the ending step already returns the next episode's first observation, the
    last one in ``info["final_obs"]``)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n: must be an integer >= 1 (the number of envs), got {n!r}")
    base = replace(config or EnvConfig(), backend=backend, **overrides)
    makers = [functools.partial(RoundaboutEnv, replace(base, seed=base.seed + i), other_policy) for i in range(n)]
    return SyncVectorEnv(makers, autoreset_mode=autoreset_mode)
