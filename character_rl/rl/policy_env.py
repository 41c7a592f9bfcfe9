"""A trained policy as the user-facing jobs (rollout, infer, behaviour, accuracy, the demo) take it: loaded, and
driving in the env it was trained in (from its metadata), so that it meets its own traffic and scales."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from character_rl.config import from_dict
from character_rl.env.config import EnvConfig
from character_rl.rl.policy import Policy
from character_rl.scenario import kind_of
from character_rl.scenario import load as load_scenario


def load_policy(path: str | Path | None, scenario: str | Path | None = None) -> Policy:
    """The policy at ``path``, or the shipped default of the world of ``scenario`` (None: the ring's)."""
    if path is not None:
        return Policy.load(path)
    return Policy.default(kind_of(scenario) if scenario is not None else "ring")


def policy_env_config(policy: Policy, scenario: str | Path | None = None, n_agents: int | None = None,
                      steps: int | None = None) -> EnvConfig:
    """The env the policy was trained in (its traffic mix), optionally on another scenario or agent count.

    Its characters come from the policy's own C (an axis policy's runs stay on its axis). Training-only devices are
    switched off: sensor noise (the agents perceive the true states; add noise to
    recordings with ``--noise`` instead). On a roundabout the scenario's SUMO flows are the traffic, so the
    ring's background groups are left out.
    Another ``scenario`` must fit the policy's traffic (its ``check``; the count of learning agents is checked
    where it is final, as a characters file may set it), checked here, before any work or output.
    """
    raw = policy.metadata.get("config", {}).get("env")
    env = from_dict(EnvConfig, raw, "policy.env") if raw else EnvConfig()
    changes: dict[str, Any] = {"observation_noise_std": 0.0, "character_space": policy.character_space,
                               "route_inputs": policy.route_inputs,  # what its actor takes
                               "backend": EnvConfig().backend}  # where SUMO runs is this machine's, not the policy's
    if scenario is not None:
        changes["scenario"] = str(scenario)
        if kind_of(scenario) == "roundabout":
            changes["background"] = ()  # its SUMO flows are the traffic there
    if n_agents is not None:
        changes["n_agents"] = n_agents
    if steps is not None:
        changes["episode_steps"] = steps
    env = replace(env, **changes)
    if scenario is not None:
        load_scenario(env.scenario).check(env, "--scenario", agents=False)
    return env
