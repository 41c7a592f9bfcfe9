"""Environments: the PettingZoo ParallelEnv of all agents and the Gymnasium Env of one ego agent."""

from character_rl.env.core import EnvConfig
from character_rl.env.gym_env import RoundaboutEnv
from character_rl.env.parallel_env import RoundaboutParallelEnv

__all__ = ["EnvConfig", "RoundaboutEnv", "RoundaboutParallelEnv"]
