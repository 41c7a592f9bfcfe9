"""character-rl: learning drivers with characters in real SUMO traffic."""

import os as _os
import sys as _sys

import gymnasium as _gymnasium

from character_rl.sim.binaries import sumo_home as _sumo_home

__version__ = "0.1.0"

# SUMO's own Python tools (sumolib's XML validation, for one) look for SUMO_HOME; point it at the installed
# eclipse-sumo package so that no user ever has to set it.
_os.environ.setdefault("SUMO_HOME", str(_sumo_home()))

# Progress bars redraw ~10 times a second; into a log file (no terminal) that is hundreds of KB per command.
# There they redraw every 10 s instead (tqdm reads its defaults from TQDM_* variables; a user's own value wins).
if not _sys.stderr.isatty():
    _os.environ.setdefault("TQDM_MININTERVAL", "10")

if "character_rl/Roundabout-v0" not in _gymnasium.registry:
    _gymnasium.register(id="character_rl/Roundabout-v0", entry_point="character_rl.env.gym_env:RoundaboutEnv")
