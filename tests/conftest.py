"""Shared fixtures: the shipped default scenario and small scenarios built in temporary folders.

Hypothesis runs without its 200 ms deadline (a loaded 2-core machine can exceed it without any bug); with the
``CI`` environment variable set its examples are also derandomized, so a CI run repeats the last one exactly.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

from character_rl.paths import DEFAULT_SCENARIO

settings.register_profile("character-rl", deadline=None)
settings.register_profile("character-rl-ci", settings.get_profile("character-rl"), derandomize=True, print_blob=True)
_ON_CI = os.environ.get("CI", "").lower() not in ("", "0", "false")
settings.load_profile("character-rl-ci" if _ON_CI else "character-rl")


@pytest.fixture(scope="session")
def default_scenario() -> Path:
    assert (DEFAULT_SCENARIO / "scenario.json").exists(), "the shipped default scenario is missing"
    return DEFAULT_SCENARIO


@pytest.fixture(scope="session")
def roundabout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``character-rl scenario roundabout --lanes 2 --arms 4 --demand 300``, built once per session."""
    from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout

    return build_roundabout(RoundaboutSpec(lanes=2, arms=4, demand_vph=300.0), tmp_path_factory.mktemp("rb") / "rb")

