"""character-rl: learning drivers with characters in real SUMO traffic."""

import gymnasium as _gymnasium

__version__ = "0.1.0"

if "character_rl/Roundabout-v0" not in _gymnasium.registry:
    _gymnasium.register(id="character_rl/Roundabout-v0", entry_point="character_rl.env.gym_env:RoundaboutEnv")
