"""Where the shipped things live: the default scenario and the pretrained policy."""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_DIR = PACKAGE_DIR.parent
DEFAULT_SCENARIO_NAME = "ring_3lane_300m"
DEFAULT_SCENARIO = REPO_DIR / "sumo_nets" / DEFAULT_SCENARIO_NAME
DEFAULT_POLICY = PACKAGE_DIR / "assets" / "policy.pt"


def default_scenario() -> Path:
    """The shipped default ring; built once into the user cache when the package runs outside its repo."""
    if (DEFAULT_SCENARIO / "scenario.json").exists():
        return DEFAULT_SCENARIO
    from character_rl.scenario.ring import RingSpec, build_ring

    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "character-rl" / DEFAULT_SCENARIO_NAME
    if not (cache / "scenario.json").exists():
        build_ring(RingSpec(), cache)
    return cache
