"""Environments: the PettingZoo ParallelEnv of all agents, the Gymnasium Env of one ego agent and `make_vec`, a
Gymnasium vector env of several; ``EnvConfig.backend`` says where each env's SUMO runs (``env/backend.py``)."""

from character_rl.env.config import EnvConfig
from character_rl.env.gym_env import RoundaboutEnv
from character_rl.env.parallel_env import RoundaboutParallelEnv
from character_rl.env.vector import make_vec

__all__ = ["EnvConfig", "RoundaboutEnv", "RoundaboutParallelEnv", "make_vec"]
